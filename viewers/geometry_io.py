"""Read map files for the viewers: a coloured mesh or point cloud from ``.ply`` / ``.glb`` / ``.obj``.

Vertex order is kept (``process=False``). A ``.ply`` without faces is a point cloud; a ``.glb``
scene is flattened into one mesh (all its triangle geometries, in world coordinates).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.geom.mesh_types import Mesh, Points, from_gltf_frame

GEOMETRY_SUFFIXES = (".ply", ".glb", ".obj")


def _colors(visual, n: int) -> np.ndarray | None:
    """(n, 3) uint8 RGB vertex colours of a trimesh visual, or None when it has none."""
    try:
        kind = getattr(visual, "kind", None)
        if kind == "vertex" or kind == "face" or kind == "texture":
            c = np.asarray(visual.to_color().vertex_colors if kind == "texture" else visual.vertex_colors)
            if c.shape[0] == n and c.ndim == 2 and c.shape[1] >= 3:
                return c[:, :3].astype(np.uint8)
    except Exception:  # noqa: BLE001 - an unusual visual: treat as uncoloured
        return None
    return None


def load_geometry(path: str | os.PathLike) -> Mesh | Points:
    """Load a mesh (faces present) or a point cloud from ``path``.

    Args:
        path: ``.ply``, ``.glb`` or ``.obj``. A ``.glb`` is y-up by glTF's definition: its
            coordinates are rotated into the VO's OpenCV world (y down), as ``stvo-map fuse`` wrote them.
    Returns:
        :class:`stvo.geom.mesh_types.Mesh` (vertex colours or None) or
        :class:`stvo.geom.mesh_types.Points` (colours or None).
    Raises:
        InputError: missing file, unsupported suffix, unreadable or empty geometry.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise InputError(f"map file not found: {path}")
    if path.suffix.lower() not in GEOMETRY_SUFFIXES:
        raise InputError(f"{path}: unsupported map file type '{path.suffix}' (use {', '.join(GEOMETRY_SUFFIXES)})")
    try:
        obj = trimesh.load(str(path), process=False)
    except Exception as e:  # noqa: BLE001 - trimesh raises many types for corrupt files
        raise InputError(f"{path}: cannot read map file ({type(e).__name__}: {e})") from None
    if isinstance(obj, trimesh.Scene):
        meshes = [g for g in obj.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        clouds = [g for g in obj.dump() if isinstance(g, trimesh.PointCloud) and len(g.vertices)]
        if meshes:
            obj = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
        elif clouds:
            obj = clouds[0]
        else:
            raise InputError(f"{path}: the file holds no triangles or points")
    if isinstance(obj, trimesh.Trimesh) and len(obj.faces):
        geom = Mesh(obj.vertices, obj.faces, _colors(obj.visual, len(obj.vertices)))
    elif isinstance(obj, (trimesh.PointCloud, trimesh.Trimesh)):
        v = np.asarray(obj.vertices)
        cols = getattr(obj, "colors", None) if isinstance(obj, trimesh.PointCloud) else None
        if cols is None and isinstance(obj, trimesh.Trimesh):
            cols = _colors(obj.visual, len(v))
        cols = None if cols is None or len(cols) != len(v) else np.asarray(cols)[:, :3]
        geom = Points(v, cols)
    else:
        raise InputError(f"{path}: not a mesh or point cloud ({type(obj).__name__})")
    if path.suffix.lower() == ".glb":
        if isinstance(geom, Mesh):
            geom.vertices = from_gltf_frame(geom.vertices)
        else:
            geom.points = from_gltf_frame(geom.points)
    n = len(geom.vertices) if isinstance(geom, Mesh) else len(geom)
    if n == 0:
        raise InputError(f"{path}: the geometry is empty")
    coords = geom.vertices if isinstance(geom, Mesh) else geom.points
    if not np.all(np.isfinite(coords)):
        raise InputError(f"{path}: the geometry has non-finite coordinates")
    return geom
