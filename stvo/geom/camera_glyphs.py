"""Camera glyphs shared by the map files (``stvo_map.export.mesh``) and the renderers (``viewers``).

A keyframe is drawn as a pyramid (apex at the camera centre, base = the image rectangle at some
depth), coloured by time from blue (first) to red (last); the same sizes and colours are used in
``cameras.glb``, the rendered overviews and the Rerun log, so a user recognises them everywhere.
Poses are camera-to-world ``T_wc``, OpenCV camera axes (x right, y down, z forward).
"""
from __future__ import annotations

import numpy as np

# Default frustum depth as a fraction of the trajectory's bounding-box diagonal (a choice of this
# project: large enough to see the orientation, small enough not to hide the map) ...
FRUSTUM_FRACTION = 0.05
# ... or of the median scene depth when the cameras do not move (one keyframe, pure rotation).
FRUSTUM_DEPTH_FRACTION = 0.1
FIRST_COLOUR = np.array([0.1, 0.3, 1.0])  # blue: the first pose
LAST_COLOUR = np.array([1.0, 0.2, 0.1])  # red: the last pose
# edges of the pyramid of frustum_mesh (apex 0, image corners 1-4)
FRUSTUM_EDGES = np.array([[0, 1], [0, 2], [0, 3], [0, 4], [1, 2], [2, 3], [3, 4], [4, 1]])


def time_colors(n: int) -> np.ndarray:
    """``(n, 3)`` uint8 RGB from blue (first) to red (last), linear in between."""
    a = np.linspace(0.0, 1.0, max(n, 1))[:n, None]
    return np.round(255 * ((1 - a) * FIRST_COLOUR + a * LAST_COLOUR)).astype(np.uint8)


def frustum_mesh(T_wc: np.ndarray, intrinsics: np.ndarray, image_size: tuple[int, int], depth: float) -> tuple[np.ndarray, np.ndarray]:
    """A camera pyramid: apex at the camera centre, base = the image corners at ``depth``.

    Args:
        T_wc: (4, 4) camera-to-world; intrinsics: (4,) fx fy cx cy; image_size: (H, W).

    Returns:
        vertices (5, 3) world, faces (6, 3): 4 sides and the base (2 triangles).
    """
    fx, fy, cx, cy = np.asarray(intrinsics, np.float64).reshape(4)
    H, W = image_size
    # image corners (pixel edges: -0.5 .. W-0.5 in OpenCV centres)
    u = np.array([-0.5, W - 0.5, W - 0.5, -0.5])
    v = np.array([-0.5, -0.5, H - 0.5, H - 0.5])
    corners = np.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, np.full(4, depth)], axis=1)
    local = np.concatenate([np.zeros((1, 3)), corners])
    world = local @ T_wc[:3, :3].T + T_wc[:3, 3]
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1], [1, 3, 2], [1, 4, 3]])
    return world, faces


def default_frustum_depth(centres: np.ndarray, median_depth: float | None = None) -> float:
    """Pyramid depth: ``FRUSTUM_FRACTION`` of the camera centres' ``(K, 3)`` extent, else
    ``FRUSTUM_DEPTH_FRACTION * median_depth`` (cameras that do not move), else 1."""
    c = np.asarray(centres, np.float64).reshape(-1, 3)
    extent = float(np.linalg.norm(c.max(0) - c.min(0))) if len(c) else 0.0
    if extent > 0:
        return FRUSTUM_FRACTION * extent
    if median_depth is not None and median_depth > 0:
        return FRUSTUM_DEPTH_FRACTION * median_depth
    return 1.0
