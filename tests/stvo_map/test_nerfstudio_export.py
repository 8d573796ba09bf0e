"""nerfstudio transforms.json: OpenGL camera axes, z-up world, +0.5 pixel centres."""
from __future__ import annotations

import json

import numpy as np
import trimesh

from stvo.vo.keyframe_set import KeyframeSet
from stvo.geom.mesh_types import Points
from stvo.geom.pinhole import invert_poses, project, transform_points
from stvo_map.export.nerfstudio import (
    OPENCV_TO_Z_UP,
    nerfstudio_to_opencv,
    opencv_to_nerfstudio,
    write_nerfstudio,
)

# A known pose: camera at (1, 2, 3) looking along world +x, image "down" = world -z.
# OpenCV camera axes in world: x (right) = -y_w, y (down) = -z_w, z (forward) = +x_w.
C = np.array([1.0, 2.0, 3.0])
T_KNOWN = np.eye(4)
T_KNOWN[:3, :3] = np.column_stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]])
T_KNOWN[:3, 3] = C


def test_known_pose_has_opengl_camera_axes():
    M = opencv_to_nerfstudio(T_KNOWN, world=None)
    # nerfstudio / OpenGL: +x right, +y up, +z back (looks along -z)
    np.testing.assert_allclose(M[:3, 0], [0, -1, 0])  # right: unchanged
    np.testing.assert_allclose(M[:3, 1], [0, 0, 1])  # up = world +z
    np.testing.assert_allclose(M[:3, 2], [-1, 0, 0])  # back = opposite of the viewing direction +x
    np.testing.assert_allclose(M[:3, 3], C)
    np.testing.assert_allclose(nerfstudio_to_opencv(M, world=None), T_KNOWN, atol=1e-12)

    # with the default z-up world: the first camera of a VO run (identity pose, looking along
    # OpenCV-world +z, y down) looks along world +y with up = world +z
    M0 = opencv_to_nerfstudio(np.eye(4))
    np.testing.assert_allclose(M0[:3, 1], [0, 0, 1])
    np.testing.assert_allclose(-M0[:3, 2], [0, 1, 0])
    np.testing.assert_allclose(nerfstudio_to_opencv(M0), np.eye(4), atol=1e-12)


def _nerfstudio_project(X_world, M, fl, c):
    """Pixel of a world point as nerfstudio's pinhole rays define it (pixel (i, j) centre at +0.5)."""
    p = invert_poses(M) @ np.append(X_world, 1.0)  # OpenGL camera coordinates, p_z < 0 in front
    x = fl[0] * p[0] / -p[2] + c[0] - 0.5
    y = -fl[1] * p[1] / -p[2] + c[1] - 0.5
    return np.array([x, y])


def test_transforms_json_projects_like_opencv(tmp_path):
    rng = np.random.default_rng(0)
    H, W = 24, 32
    K = np.array([30.0, 28.0, 15.5, 11.5])
    T = np.stack([T_KNOWN, np.eye(4)])
    kfs = KeyframeSet(
        timestamps=[0.0, 1.0], frame_index=[3, 7], T_wc=T, intrinsics=np.tile(K, (2, 1)),
        disps=np.full((2, 3, 4), 0.5, np.float32), disps_up=np.full((2, H, W), 0.5, np.float32),
        confidence=np.ones((2, H, W), np.float32), images=rng.integers(0, 256, (2, H, W, 3)).astype(np.uint8),
    )
    pts = Points(rng.normal(size=(50, 3)) + [0.0, 0.0, 5.0], rng.integers(0, 256, (50, 3)))
    path = write_nerfstudio(tmp_path / "ns", kfs, points=pts, write_depth=True)
    meta = json.loads(path.read_text())
    assert meta["camera_model"] == "OPENCV" and (meta["w"], meta["h"]) == (W, H)
    assert (meta["cx"], meta["cy"]) == (K[2] + 0.5, K[3] + 0.5)
    np.testing.assert_allclose(np.asarray(meta["applied_transform"]), OPENCV_TO_Z_UP[:3])
    assert [f["file_path"] for f in meta["frames"]] == ["images/000003.png", "images/000007.png"]
    for f in meta["frames"]:
        assert (tmp_path / "ns" / f["file_path"]).is_file() and (tmp_path / "ns" / f["depth_file_path"]).is_file()
    # a world point in front of camera 0 lands on the same pixel under both conventions
    X = C + np.array([4.0, -0.3, 0.2])  # 4 m ahead (+x), a bit right and up
    u, v, z = project(transform_points(invert_poses(T_KNOWN), X[None]), K)
    M = np.asarray(meta["frames"][0]["transform_matrix"])
    X_ns = OPENCV_TO_Z_UP[:3, :3] @ X  # the world was rotated to z-up
    np.testing.assert_allclose(_nerfstudio_project(X_ns, M, (meta["fl_x"], meta["fl_y"]), (meta["cx"], meta["cy"])), [u[0], v[0]], atol=1e-9)
    # the initial point cloud is in the same (rotated) world as the cameras
    ply = trimesh.load(tmp_path / "ns" / meta["ply_file_path"], process=False)
    np.testing.assert_allclose(ply.vertices, pts.points @ OPENCV_TO_Z_UP[:3, :3].T, atol=1e-5)
    # depth PNG in millimetres: inverse depth 0.5 -> 2 m
    import cv2

    d = cv2.imread(str(tmp_path / "ns" / meta["frames"][0]["depth_file_path"]), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and np.all(d == 2000)
