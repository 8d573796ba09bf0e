"""Mesh, point-cloud and camera-scene files (trimesh), written atomically.

* :func:`write_mesh`: ``.ply`` (binary), ``.glb`` or ``.obj`` with per-vertex RGB colours;
* :func:`write_point_cloud`: coloured ``.ply`` point cloud;
* :func:`write_camera_scene`: ``.glb`` scene with one frustum per keyframe (coloured from blue to
  red along time), the trajectory as a polyline, and optionally the mesh or the point cloud.

PLY and OBJ coordinates are written as they are (the VO's world frame, OpenCV axes: y points down),
so that files re-read equal the data. ``.glb`` files are written y-up, as glTF defines (+Y up,
cameras looking down -Z): world points are rotated by
:data:`stvo.geom.mesh_types.GLTF_FROM_WORLD` (180 degrees about x, recorded in ``map.json``), so
glTF viewers show the scene upright; :func:`viewers.geometry_io.load_geometry` rotates back.
Vertex order is preserved (``process=False``: trimesh would otherwise merge vertices).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.utils.atomic import atomic_path
from stvo.geom.camera_glyphs import FRUSTUM_FRACTION, FRUSTUM_DEPTH_FRACTION, default_frustum_depth, frustum_mesh, time_colors  # noqa: F401
from stvo.geom.mesh_types import Mesh, Points, to_gltf_frame

MESH_FORMATS = ("ply", "glb", "obj")
_GREY = np.array([180, 180, 180], np.uint8)  # colour of uncoloured geometry


def _rgba(colors: np.ndarray | None, n: int) -> np.ndarray:
    rgb = np.tile(_GREY, (n, 1)) if colors is None else np.asarray(colors, np.uint8).reshape(n, 3)
    return np.concatenate([rgb, np.full((n, 1), 255, np.uint8)], axis=1)


def _suffix(path: str | os.PathLike, allowed: tuple[str, ...], what: str) -> str:
    ext = Path(path).suffix.lower().lstrip(".")
    if ext not in allowed:
        raise InputError(f"{what}: unsupported file type '.{ext}' for {path} (use one of {', '.join(allowed)})")
    return ext


def to_trimesh(mesh: Mesh, gltf: bool = False):
    """:class:`Mesh` -> ``trimesh.Trimesh`` (vertex colours RGBA, vertex order kept); ``gltf``:
    in glTF's y-up frame."""
    import trimesh

    return trimesh.Trimesh(
        vertices=to_gltf_frame(mesh.vertices) if gltf else mesh.vertices, faces=mesh.faces, vertex_colors=_rgba(mesh.vertex_colors, len(mesh.vertices)), process=False
    )


def write_mesh(path: str | os.PathLike, mesh: Mesh) -> Path:
    """Write a coloured triangle mesh; the format follows the suffix (.ply, .glb, .obj).

    Raises:
        InputError: empty mesh or unknown suffix (nothing is written).
    """
    ext = _suffix(path, MESH_FORMATS, "write_mesh")
    if mesh.is_empty:
        raise InputError(f"write_mesh: the mesh is empty, {path} not written")
    tm = to_trimesh(mesh, gltf=(ext == "glb"))
    with atomic_path(path) as tmp:
        if ext == "obj":
            data = tm.export(file_type="obj", include_color=True, include_texture=False)
            tmp.write_text(data)
        else:
            tmp.write_bytes(tm.export(file_type=ext))
    return Path(path)


def write_point_cloud(path: str | os.PathLike, points: Points) -> Path:
    """Write a coloured point cloud as binary ``.ply``.

    Raises:
        InputError: no points, or a suffix other than .ply.
    """
    import trimesh

    _suffix(path, ("ply",), "write_point_cloud")
    if len(points) == 0:
        raise InputError(f"write_point_cloud: the point cloud is empty, {path} not written")
    pc = trimesh.PointCloud(points.points, colors=_rgba(points.colors, len(points)))
    with atomic_path(path) as tmp:
        tmp.write_bytes(pc.export(file_type="ply"))
    return Path(path)


def write_camera_scene(
    path: str | os.PathLike,
    T_wc: np.ndarray,
    intrinsics: np.ndarray,
    image_size: tuple[int, int],
    frustum_depth: float | None = None,
    mesh: Mesh | None = None,
    points: Points | None = None,
    median_depth: float | None = None,
) -> Path:
    """Write a ``.glb`` scene: camera frustums, the trajectory polyline, optional mesh / points,
    in glTF's y-up frame (see the module docstring).

    Args:
        path: output ``.glb``.
        T_wc: (K, 4, 4) camera-to-world poses; intrinsics: (K, 4) or (4,); image_size: (H, W).
        frustum_depth: pyramid depth in scene units; None: ``FRUSTUM_FRACTION`` of the trajectory
            extent (``FRUSTUM_DEPTH_FRACTION * median_depth`` when the cameras do not move).
        mesh, points: geometry added to the scene (geometry names "mesh", "points").
        median_depth: scene depth used for the default frustum size of a static camera.

    Returns:
        the path. Geometry names: "camera_0000", ..., "trajectory", "mesh", "points".
    """
    import trimesh

    _suffix(path, ("glb",), "write_camera_scene")
    T_wc = np.asarray(T_wc, np.float64).reshape(-1, 4, 4)
    K = len(T_wc)
    if K == 0:
        raise InputError(f"write_camera_scene: no cameras, {path} not written")
    intr = np.broadcast_to(np.asarray(intrinsics, np.float64), (K, 4))
    centres = T_wc[:, :3, 3]
    if frustum_depth is None:
        frustum_depth = default_frustum_depth(centres, median_depth)
    colors = time_colors(K)
    scene = trimesh.Scene()
    for i in range(K):
        v, f = frustum_mesh(T_wc[i], intr[i], image_size, frustum_depth)
        tm = trimesh.Trimesh(to_gltf_frame(v), f, vertex_colors=_rgba(np.tile(colors[i], (5, 1)), 5), process=False)
        scene.add_geometry(tm, geom_name=f"camera_{i:04d}")
    if K >= 2:
        scene.add_geometry(trimesh.load_path(to_gltf_frame(centres)), geom_name="trajectory")
    if mesh is not None and not mesh.is_empty:
        scene.add_geometry(to_trimesh(mesh, gltf=True), geom_name="mesh")
    if points is not None and len(points):
        scene.add_geometry(trimesh.PointCloud(to_gltf_frame(points.points), colors=_rgba(points.colors, len(points))), geom_name="points")
    with atomic_path(path) as tmp:
        tmp.write_bytes(scene.export(file_type="glb"))
    return Path(path)
