"""Numpy pinhole-camera helpers, one implementation for the mapping library and the viewers
(the torch versions for the VO and BA are in :mod:`stvo.geom.projective`).

Intrinsics are ``(fx, fy, cx, cy)`` with OpenCV pixel centres (the centre of pixel ``(0, 0)`` is at
``(0.0, 0.0)``); poses are camera-to-world ``T_wc`` (OpenCV camera axes: x right, y down, z forward).
"""
from __future__ import annotations

import numpy as np


def camera_matrix(intrinsics: np.ndarray) -> np.ndarray:
    """``(fx, fy, cx, cy)`` (further entries, e.g. distortion, are ignored) -> 3x3 ``K`` (OpenCV pixel centres)."""
    fx, fy, cx, cy = (float(v) for v in np.asarray(intrinsics).reshape(-1)[:4])
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def invert_poses(T: np.ndarray) -> np.ndarray:
    """Invert rigid transforms ``(..., 4, 4)`` (``T_wc`` <-> ``T_cw``) in closed form."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixel coordinates ``u (H, W)``, ``v (H, W)`` as float64 (OpenCV centres)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return u, v


def backproject(depth: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Camera-frame points of every pixel.

    Args:
        depth: (H, W) z-depth.
        intrinsics: (4,) fx fy cx cy.

    Returns:
        (H, W, 3) points ``[(u - cx) z / fx, (v - cy) z / fy, z]``.
    """
    z = np.asarray(depth, dtype=np.float64)
    u, v = pixel_grid(*z.shape)
    return backproject_pixels(u, v, z, intrinsics)


def backproject_pixels(u: np.ndarray, v: np.ndarray, z: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Camera-frame points of given pixels: ``u, v, z`` (...) and ``intrinsics`` (4,) fx fy cx cy ->
    (..., 3) ``[(u - cx) z / fx, (v - cy) z / fy, z]``."""
    fx, fy, cx, cy = np.asarray(intrinsics, dtype=np.float64).reshape(4)
    z = np.asarray(z, dtype=np.float64)
    return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=-1)


def transform_points(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points ``(..., 3)``."""
    T = np.asarray(T, dtype=np.float64)
    return X @ T[:3, :3].T + T[:3, 3]


def project(X_cam: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project camera-frame points ``(..., 3)`` -> ``u (...)``, ``v (...)``, ``z (...)``.

    Points with ``z <= 0`` get ``u = v = nan``.
    """
    fx, fy, cx, cy = np.asarray(intrinsics, dtype=np.float64).reshape(4)
    z = X_cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = np.where(z > 0, z, np.nan)
        u = fx * X_cam[..., 0] / zs + cx
        v = fy * X_cam[..., 1] / zs + cy
    return u, v, z
