"""Analytic test scene for the BA tests: a room (5 planes) with two boxes, ray cast in numpy.

Independent of the data package on purpose: the exact depth maps come from closed-form ray /
plane and ray / box (slab) intersections. World axes are OpenCV-like (y down, z forward).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# axis-aligned planes (axis, coordinate): floor, ceiling, back wall, left wall, right wall
ROOM_PLANES = [(1, 1.2), (1, -1.5), (2, 6.0), (0, -3.0), (0, 3.0)]
# boxes (min corner, max corner)
BOXES = [
    (np.array([-1.3, 0.0, 3.1]), np.array([-0.3, 1.2, 3.9])),
    (np.array([0.6, -0.8, 4.1]), np.array([1.4, 1.2, 4.9])),
]


def ray_cast_depth(T_wc: np.ndarray, K: np.ndarray, h: int, w: int) -> np.ndarray:
    """z-depth ``(h, w)`` of the scene seen by a camera ``T_wc (4, 4)`` with ``K = [fx, fy, cx, cy]``."""
    fx, fy, cx, cy = K
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    d_c = np.stack([(xs - cx) / fx, (ys - cy) / fy, np.ones_like(xs)], -1)  # z = 1: t is z-depth
    d_w = d_c @ T_wc[:3, :3].T
    o = T_wc[:3, 3]
    best = np.full((h, w), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, c in ROOM_PLANES:
            t = (c - o[axis]) / d_w[..., axis]
            best = np.where((t > 1e-6) & (t < best), t, best)
        for lo, hi in BOXES:
            t1 = (lo - o) / d_w
            t2 = (hi - o) / d_w
            tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
            tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
            hit = (tmax >= tmin) & (tmin > 1e-6)
            best = np.where(hit & (tmin < best), tmin, best)
    return best


def camera_rig(n: int, baseline: float = 0.25, seed: int = 0) -> np.ndarray:
    """``(n, 4, 4)`` camera-to-world poses moving sideways by ``baseline`` with small rotations."""
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        T[k, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.03, 3) + [0, 0.04 * k, 0]).as_matrix()
        T[k, :3, 3] = [baseline * k - 0.5, 0.1 * np.sin(k), 0.05 * k]
    return T
