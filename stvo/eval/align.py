"""Least-squares alignment of two point sets (Umeyama 1991), through evo's implementation.

Finds the similarity (or rigid) transform minimising ``sum_i || dst_i - (s R src_i + t) ||^2``.
Used to align an estimated trajectory to ground truth (Sim(3) for monocular VO, whose scale is
arbitrary; SE(3) for metric methods) and to bring a VO map into the ground-truth frame. The
solver is evo's ``evo.core.geometry.umeyama_alignment`` (the one ``evo_ape --align`` and
:func:`stvo.eval.ate.ate` use), so trajectory metrics and map alignment share one implementation;
this module adds input checks with one-line :class:`~stvo.errors.InputError` messages and the
helpers that apply a similarity to points and to camera-to-world poses.

Reference: S. Umeyama, "Least-squares estimation of transformation parameters between two point
patterns", IEEE TPAMI 13(4), 1991 (eqs. 34-43).

Example:
    >>> s, R, t = umeyama(est_positions, gt_positions, with_scale=True)
    >>> aligned = apply_sim3(s, R, t, est_positions)
"""
from __future__ import annotations

import numpy as np

from stvo.errors import InputError

# Minimum number of correspondences: 3 non-collinear points fix a rotation.
MIN_POINTS = 3
# Relative threshold on the source variance below which the points are considered coincident
# (a degenerate, e.g. static, trajectory): the scale would be 0/0.
_DEGENERATE_VAR = 1e-12


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity transform with ``dst ≈ s R src + t``.

    Args:
        src: (N, 3) source points (e.g. estimated camera centres).
        dst: (N, 3) destination points (e.g. ground-truth camera centres), same order.
        with_scale: estimate the scale (Sim(3)); otherwise ``s = 1`` (SE(3)).

    Returns:
        ``(s, R, t)``: scale (float), rotation (3, 3) with det +1, translation (3,).

    Raises:
        InputError: mismatched shapes, fewer than 3 points, non-finite values, or all source
            points coincident.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise InputError(f"umeyama: expected two (N, 3) arrays of equal shape, got {src.shape} and {dst.shape}")
    n = src.shape[0]
    if n < MIN_POINTS:
        raise InputError(f"umeyama: need at least {MIN_POINTS} correspondences, got {n}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise InputError("umeyama: points contain NaN or inf")

    xs = src - src.mean(axis=0)
    var_src = float((xs**2).sum() / n)  # Umeyama eq. 36 (sigma_x^2)
    scale_ref = max(float((src**2).sum() / n), 1.0)
    if var_src <= _DEGENERATE_VAR * scale_ref:
        raise InputError("umeyama: the source points all coincide (degenerate, e.g. a static trajectory)")
    from evo.core.geometry import GeometryException, umeyama_alignment

    try:
        R, t, s = umeyama_alignment(src.T, dst.T, with_scale=with_scale)  # evo takes (3, N) arrays
    except GeometryException as e:  # rank-deficient cross-covariance (e.g. collinear points)
        raise InputError(f"umeyama: {e}") from None
    return (float(s) if with_scale else 1.0), np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)


def sim3_matrix(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 matrix ``[[s R, t], [0, 1]]`` of a similarity transform."""
    M = np.eye(4)
    M[:3, :3] = s * np.asarray(R, dtype=np.float64)
    M[:3, 3] = np.asarray(t, dtype=np.float64)
    return M


def apply_sim3(s: float, R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Transform points ``(N, 3) -> (N, 3)``: ``s R p + t``."""
    return s * np.asarray(points, dtype=np.float64) @ np.asarray(R).T + np.asarray(t)


def transform_poses(s: float, R: np.ndarray, t: np.ndarray, T_wc: np.ndarray) -> np.ndarray:
    """Apply a similarity to camera-to-world poses ``(N, 4, 4)``.

    Camera centres map as points (``s R c + t``); orientations are rotated by ``R``; the result is
    again a rigid camera-to-world pose in the destination frame (the scale acts on positions only).
    """
    T_wc = np.asarray(T_wc, dtype=np.float64)
    out = T_wc.copy()
    out[..., :3, :3] = np.asarray(R) @ T_wc[..., :3, :3]
    out[..., :3, 3] = apply_sim3(s, R, t, T_wc[..., :3, 3].reshape(-1, 3)).reshape(T_wc[..., :3, 3].shape)
    return out


def split_sim3(S: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """``[[s R, t], [0, 1]]`` (4, 4) -> ``(s, R (3, 3), t (3,))`` (inverse of :func:`sim3_matrix`)."""
    S = np.asarray(S, dtype=np.float64)
    s = float(np.cbrt(np.linalg.det(S[:3, :3])))
    return s, S[:3, :3] / s, S[:3, 3].copy()


def scale_poses(T_wc: np.ndarray, s: float) -> np.ndarray:
    """Poses ``(N, 4, 4)`` with camera positions multiplied by ``s`` (the similarity ``(s, I, 0)``)."""
    return transform_poses(s, np.eye(3), np.zeros(3), T_wc)


def transform_poses_by(S: np.ndarray, T_wc: np.ndarray) -> np.ndarray:
    """:func:`transform_poses` with the similarity given as a (4, 4) matrix ``[[s R, t], [0, 1]]``."""
    return transform_poses(*split_sim3(S), T_wc)
