"""Pose helpers for the data layer: quaternions <-> 4x4 matrices, pose association by timestamp.

All poses here are numpy ``(N, 4, 4)`` float64 homogeneous matrices; quaternions are ``qx qy qz qw``
(TUM order, as on disk). scipy's :class:`~scipy.spatial.transform.Rotation` uses the same order.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# THE timestamp association tolerance of the project (seconds): the largest gap between two
# timestamps that are taken to be the same instant, for ground truth to frames, depth to frames,
# estimate to reference (ATE / RPE / KITTI drift, through evo), keyframes to references and VO to
# COLMAP. 0.02 s is the TUM RGB-D benchmark's association tolerance (associate.py,
# max_difference=0.02); EuRoC's 200 Hz ground truth has ~5 ms gaps, and poses of the same frames
# differ only by file rounding, so one value serves every case.
MAX_TIME_DIFF = 0.02


def quat_to_matrix(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """Build homogeneous poses from translations and quaternions.

    Args:
        t: ``(N, 3)`` translations.
        q_xyzw: ``(N, 4)`` quaternions ``qx qy qz qw`` (normalised here).
    Returns:
        ``(N, 4, 4)`` float64.
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(q_xyzw, dtype=np.float64).reshape(-1, 4)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    if len(t):
        T[:, :3, :3] = Rotation.from_quat(q).as_matrix()
        T[:, :3, 3] = t
    return T


def matrix_to_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split homogeneous poses into translations and unit quaternions (``qw >= 0``).

    Args:
        T: ``(N, 4, 4)`` (or ``(N, 3, 4)``) poses.
    Returns:
        ``t (N, 3)``, ``q (N, 4)`` as ``qx qy qz qw`` with a non-negative ``qw``.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.ndim == 2:
        T = T[None]
    if len(T) == 0:
        return np.zeros((0, 3)), np.zeros((0, 4))
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    q = q * np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return T[:, :3, 3].copy(), q


def check_poses(T_wc: np.ndarray, name: str = "T_wc") -> np.ndarray:
    """Return ``T_wc`` as float64 ``(N, 4, 4)``; raise ``ValueError`` on another shape."""
    T_wc = np.asarray(T_wc, dtype=np.float64)
    if T_wc.ndim != 3 or T_wc.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"{name} must have shape (N, 4, 4), got {T_wc.shape}")
    if T_wc.shape[1:] == (3, 4):
        full = np.tile(np.eye(4), (len(T_wc), 1, 1))
        full[:, :3] = T_wc
        T_wc = full
    return T_wc


def associate_poses(
    query_ts: np.ndarray,
    ref_ts: np.ndarray,
    ref_T: np.ndarray,
    max_diff: float = MAX_TIME_DIFF,
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth pose at each query timestamp.

    A query between two reference samples that are both within ``max_diff`` seconds of it gets the
    interpolated pose (linear translation, slerp rotation); otherwise the nearest sample within
    ``max_diff``; otherwise no pose.

    Args:
        query_ts: ``(M,)`` timestamps (seconds) of the frames.
        ref_ts: ``(N,)`` timestamps of the ground-truth samples (any order).
        ref_T: ``(N, 4, 4)`` ground-truth poses.
        max_diff: largest time gap (seconds) to a sample that is used.
    Returns:
        ``T (M, 4, 4)`` (NaN where there is no pose) and ``valid (M,)`` bool.
    """
    q = np.asarray(query_ts, dtype=np.float64)
    out = np.full((len(q), 4, 4), np.nan)
    valid = np.zeros(len(q), dtype=bool)
    ref_ts = np.asarray(ref_ts, dtype=np.float64)
    if len(ref_ts) == 0 or len(q) == 0:
        return out, valid
    order = np.argsort(ref_ts, kind="stable")
    ts, T = ref_ts[order], check_poses(ref_T)[order]
    hi = np.clip(np.searchsorted(ts, q, side="left"), 0, len(ts) - 1)
    lo = np.clip(hi - 1, 0, len(ts) - 1)
    d_lo, d_hi = np.abs(q - ts[lo]), np.abs(ts[hi] - q)
    # interpolation: bracketed by two distinct samples, both close enough
    interp = (ts[lo] <= q) & (q <= ts[hi]) & (hi != lo) & (d_lo <= max_diff) & (d_hi <= max_diff)
    nearest = np.where(d_lo <= d_hi, lo, hi)
    near_ok = np.minimum(d_lo, d_hi) <= max_diff
    sel = near_ok & ~interp
    out[sel] = T[nearest[sel]]
    valid |= sel
    if interp.any():
        i0, i1 = lo[interp], hi[interp]
        a = ((q[interp] - ts[i0]) / (ts[i1] - ts[i0]))[:, None]
        out[interp, :3, 3] = (1 - a) * T[i0, :3, 3] + a * T[i1, :3, 3]
        r0 = Rotation.from_matrix(T[i0, :3, :3])
        r1 = Rotation.from_matrix(T[i1, :3, :3])
        # slerp per pair: relative rotation scaled by a
        rel = (r0.inv() * r1).as_rotvec()
        out[interp, :3, :3] = (r0 * Rotation.from_rotvec(rel * a)).as_matrix()
        out[interp, 3] = [0.0, 0.0, 0.0, 1.0]
        valid |= interp
    return out, valid


def nearest_indices(query: np.ndarray, ref: np.ndarray, max_diff: float = MAX_TIME_DIFF) -> tuple[np.ndarray, np.ndarray]:
    """For each ``query`` timestamp, the index of the nearest ``ref`` timestamp and whether it is close enough.

    Args:
        query: ``(M,)`` timestamps (seconds).
        ref: ``(N,)`` timestamps, any order.
        max_diff: largest accepted gap (seconds).
    Returns:
        ``index (M,)`` int64 into ``ref`` (0 where ``ref`` is empty) and ``ok (M,)`` bool
        (``|ref[index] - query| <= max_diff``). Ties go to the earlier reference time.
    """
    query = np.asarray(query, dtype=np.float64).reshape(-1)
    ref = np.asarray(ref, dtype=np.float64).reshape(-1)
    if len(ref) == 0:
        return np.zeros(len(query), np.int64), np.zeros(len(query), bool)
    order = np.argsort(ref, kind="stable")
    r = ref[order]
    hi = np.clip(np.searchsorted(r, query), 0, len(r) - 1)
    lo = np.clip(hi - 1, 0, len(r) - 1)
    pick = np.where(np.abs(r[lo] - query) <= np.abs(r[hi] - query), lo, hi)
    return order[pick].astype(np.int64), np.abs(r[pick] - query) <= max_diff


__all__ = ["quat_to_matrix", "matrix_to_quat", "check_poses", "associate_poses", "nearest_indices", "MAX_TIME_DIFF"]
