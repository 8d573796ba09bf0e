"""nerfstudio ``transforms.json`` (+ images, optional depth maps and initial point cloud).

nerfstudio's data conventions (https://docs.nerf.studio/quickstart/data_conventions.html):

* camera axes are OpenGL/Blender: +X right, +Y up, +Z back (the camera looks along -Z). OpenCV's
  are +X right, +Y down, +Z forward, so ``T_wc_gl = T_wc_cv @ diag(1, -1, -1, 1)``
  (the camera's y and z columns flip; the position is unchanged);
* ``transform_matrix`` is camera-to-world;
* the world's up vector is +Z. The VO world is the OpenCV frame of the first keyframe (y down,
  z forward), so by default the world is rotated by ``OPENCV_TO_Z_UP`` (x, y, z) -> (x, z, -y),
  recorded as ``applied_transform`` (as nerfstudio's own converters do);
* pixel coordinates: a ray for pixel (0, 0) goes through its centre, which nerfstudio places at
  (0.5, 0.5) (``pixel_offset = 0.5`` in its ray generation; COLMAP-converted data keep COLMAP's
  principal point), so ``cx = cx_opencv + 0.5``, ``cy = cy_opencv + 0.5``.

Layout::

    OUT/transforms.json  OUT/images/000012.png ...  [OUT/depths/000012.png (uint16 mm)]  [OUT/points.ply]
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.vo.keyframe_set import KeyframeSet
from stvo.utils.atomic import atomic_dir
from stvo_map.export.colmap import image_names
from stvo_map.export.mesh import write_point_cloud
from stvo_map.fusion.tsdf import keyframe_depths
from stvo.geom.mesh_types import Points

# OpenCV camera axes -> OpenGL camera axes (flip y and z), right-multiplied onto T_wc.
OPENCV_TO_OPENGL_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])
# World rotation from an OpenCV-like world (y down, z forward) to nerfstudio's z-up world.
OPENCV_TO_Z_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])
# nerfstudio pixel centres are OpenCV's + 0.5.
NERFSTUDIO_PIXEL_OFFSET = 0.5
# Depth PNGs: uint16 in 1/DEPTH_UNIT_SCALE units (nerfstudio's depth_unit_scale_factor default is
# 1e-3, i.e. millimetres).
DEPTH_UNIT_SCALE = 1000.0


def opencv_to_nerfstudio(T_wc: np.ndarray, world: np.ndarray | None = OPENCV_TO_Z_UP) -> np.ndarray:
    """Camera-to-world poses with OpenCV camera axes -> nerfstudio ``transform_matrix``.

    Args:
        T_wc: (..., 4, 4) camera-to-world, OpenCV camera axes.
        world: (4, 4) transform applied to the world frame first (None = identity).

    Returns:
        (..., 4, 4) ``world @ T_wc @ diag(1, -1, -1, 1)``.
    """
    T = np.asarray(T_wc, np.float64)
    W = np.eye(4) if world is None else np.asarray(world, np.float64)
    return W @ T @ OPENCV_TO_OPENGL_CAMERA


def nerfstudio_to_opencv(transform_matrix: np.ndarray, world: np.ndarray | None = OPENCV_TO_Z_UP) -> np.ndarray:
    """Inverse of :func:`opencv_to_nerfstudio`."""
    M = np.asarray(transform_matrix, np.float64)
    W = np.eye(4) if world is None else np.asarray(world, np.float64)
    return np.linalg.inv(W) @ M @ OPENCV_TO_OPENGL_CAMERA


def transforms_dict(kfs: KeyframeSet, names: list[str], world: np.ndarray | None = OPENCV_TO_Z_UP, depth_names=None) -> dict:
    """The ``transforms.json`` content (shared intrinsics at the top when all keyframes agree)."""
    H, W = kfs.image_size
    frames = []
    M = opencv_to_nerfstudio(kfs.T_wc, world)
    shared = bool(np.allclose(kfs.intrinsics, kfs.intrinsics[0]))

    def intr(k):
        fx, fy, cx, cy = (float(x) for x in kfs.intrinsics[k])
        return {"fl_x": fx, "fl_y": fy, "cx": cx + NERFSTUDIO_PIXEL_OFFSET, "cy": cy + NERFSTUDIO_PIXEL_OFFSET}

    for k, name in enumerate(names):
        fr = {"file_path": f"images/{name}", "transform_matrix": M[k].tolist()}
        if depth_names is not None:
            fr["depth_file_path"] = f"depths/{depth_names[k]}"
        if not shared:
            fr.update(intr(k))
        frames.append(fr)
    out = {"camera_model": "OPENCV", "w": int(W), "h": int(H)}
    if shared:
        out.update(intr(0))
    out.update({"k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0})
    if world is not None:
        out["applied_transform"] = np.asarray(world, np.float64)[:3, :4].tolist()
    out["frames"] = frames
    return out


def write_nerfstudio(
    out_dir: str | os.PathLike,
    kfs: KeyframeSet,
    points: Points | None = None,
    write_depth: bool = False,
    z_up: bool = True,
) -> Path:
    """Write a nerfstudio dataset folder atomically.

    Args:
        out_dir: output folder (replaced as a whole).
        kfs: keyframes (images, poses, intrinsics; depths when ``write_depth``).
        points: optional initial point cloud (world frame of ``kfs``), written as ``points.ply``
            (transformed like the cameras) and referenced as ``ply_file_path``.
        write_depth: also write ``depths/*.png`` (uint16 millimetres; metric only if ``kfs`` is).
        z_up: rotate the world to nerfstudio's z-up convention (``applied_transform``).

    Returns:
        the path of ``transforms.json``.
    """
    import cv2

    if len(kfs) == 0:
        raise InputError("nerfstudio export: the keyframe set is empty")
    world = OPENCV_TO_Z_UP if z_up else None
    names = image_names(kfs)
    depth_names = [Path(n).stem + ".png" for n in names] if write_depth else None
    content = transforms_dict(kfs, names, world, depth_names)
    out_dir = Path(out_dir)
    with atomic_dir(out_dir) as tmp:
        (tmp / "images").mkdir()
        for name, img in zip(names, kfs.images):
            if not cv2.imwrite(str(tmp / "images" / name), img):
                raise InputError(f"nerfstudio export: cannot write image {name}")
        if write_depth:
            (tmp / "depths").mkdir()
            depths, valid = keyframe_depths(kfs)
            for name, d, m in zip(depth_names, depths, valid):
                mm = np.where(m, np.clip(np.round(d * DEPTH_UNIT_SCALE), 0, 65535), 0).astype(np.uint16)
                cv2.imwrite(str(tmp / "depths" / name), mm)
        if points is not None and len(points):
            W = np.eye(4) if world is None else world
            moved = Points(points.points @ W[:3, :3].T + W[:3, 3], points.colors)
            write_point_cloud(tmp / "points.ply", moved)
            content["ply_file_path"] = "points.ply"
        (tmp / "transforms.json").write_text(json.dumps(content, indent=2))
    return out_dir / "transforms.json"
