"""KITTI odometry metrics: translation drift (%) and rotation drift (deg / 100 m) over 100..800 m segments.

The KITTI odometry benchmark (Geiger et al. 2012, devkit ``evaluate_odometry.cpp``) scores a
trajectory by the relative pose error over path segments of fixed length:

* segment starts every :data:`KITTI_STEP_FRAMES` = 10 frames of the reference;
* for each length ``L`` in :data:`KITTI_LENGTHS_M` = 100, 200, ..., 800 m, the segment ends at the
  first frame whose reference path distance from the start EXCEEDS ``L`` (no segment when the
  trajectory is shorter);
* error pose ``E = (P_a^-1 P_b)^-1 (Q_a^-1 Q_b)`` (estimate ``P``, reference ``Q``); translation
  error ``|t(E)| / L``, rotation error ``angle(E) / L``, with ``angle = acos(clip((tr R - 1) / 2))``;
* the scores are the means over all segments: ``t_err`` in percent, ``r_err`` in degrees per 100 m.

Association, alignment and the reference's path distances go through evo (as for the ATE,
:mod:`stvo.eval.pairs`): monocular estimates are Sim(3)-aligned first (their scale is arbitrary;
a rotation/translation alone leaves relative poses unchanged, the scale does not), metric ones
need no alignment (``align="se3"`` gives the same numbers as ``"none"``).

Example:
    >>> d = kitti_drift(t_est, T_wc_est, t_gt, T_wc_gt, align="sim3")
    >>> print(f"t_err {d.t_err_pct:.2f} %, r_err {d.r_err_deg_per_100m:.2f} deg/100 m")
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stvo.data.poses import MAX_TIME_DIFF
from stvo.errors import InputError
from stvo.eval.pairs import align_pair, associated_pair

# KITTI devkit (evaluate_odometry.cpp): segment lengths in metres and the start-frame step
KITTI_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
KITTI_STEP_FRAMES = 10


@dataclass
class KittiDrift:
    """KITTI odometry scores (``None`` when the trajectory has no segment of any length).

    Attributes:
        t_err_pct: mean translation error per metre, in percent.
        r_err_deg_per_100m: mean rotation error per metre, in degrees per 100 m.
        n_segments: number of segments.
        per_length: ``{L: {"t_err_pct", "r_err_deg_per_100m", "n_segments"}}`` for the lengths that have segments.
        path_length: reference path length over the associated poses (m).
        scale: alignment scale (1 unless ``align="sim3"``).
    """

    t_err_pct: float | None
    r_err_deg_per_100m: float | None
    n_segments: int
    per_length: dict = field(default_factory=dict)
    path_length: float = 0.0
    scale: float = 1.0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _relative(T: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``T[a]^-1 T[b]`` for index arrays ``a, b (K,)`` of poses ``T (N, 4, 4)`` -> (K, 4, 4)."""
    Ta, Tb = T[a], T[b]
    R_at = np.swapaxes(Ta[:, :3, :3], 1, 2)
    out = np.tile(np.eye(4), (len(a), 1, 1))
    out[:, :3, :3] = R_at @ Tb[:, :3, :3]
    out[:, :3, 3] = np.einsum("kij,kj->ki", R_at, Tb[:, :3, 3] - Ta[:, :3, 3])
    return out


def segment_errors(est_T: np.ndarray, ref_T: np.ndarray, distances: np.ndarray,
                   lengths=KITTI_LENGTHS_M, step: int = KITTI_STEP_FRAMES) -> dict:
    """Per-segment errors of associated poses, by the KITTI devkit's rule.

    Args:
        est_T, ref_T: (N, 4, 4) camera-to-world poses of the same instants.
        distances: (N,) accumulated reference path length (m), non-decreasing.
        lengths: segment lengths (m).
        step: start-frame step.
    Returns:
        ``{L: (t_err (K,), r_err (K,))}`` per metre (translation fraction, radians per metre).
    """
    n = len(distances)
    firsts = np.arange(0, n, step)
    out = {}
    for L in lengths:
        last = np.searchsorted(distances, distances[firsts] + L, side="right")  # first with dist > start + L
        ok = last < n
        a, b = firsts[ok], last[ok]
        if len(a) == 0:
            continue
        d_est = _relative(est_T, a, b)
        d_ref = _relative(ref_T, a, b)
        inv_est = np.linalg.inv(d_est)
        E = inv_est @ d_ref
        cos = np.clip((np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
        out[float(L)] = (np.linalg.norm(E[:, :3, 3], axis=1) / L, np.arccos(cos) / L)
    return out


def kitti_drift(
    est_timestamps: np.ndarray,
    est_T_wc: np.ndarray,
    ref_timestamps: np.ndarray,
    ref_T_wc: np.ndarray,
    align: str = "sim3",
    max_diff: float = MAX_TIME_DIFF,
    lengths=KITTI_LENGTHS_M,
    step: int = KITTI_STEP_FRAMES,
) -> KittiDrift:
    """KITTI odometry translation / rotation drift of an estimate against a reference.

    Args:
        est_timestamps, est_T_wc: (N,) and (N, 4, 4) camera-to-world poses of the estimate.
        ref_timestamps, ref_T_wc: (M,) and (M, 4, 4) of the reference (ground truth).
        align: ``"sim3"`` (monocular), ``"se3"`` or ``"none"``.
        max_diff: timestamp association tolerance (s).
        lengths: segment lengths in metres (KITTI: 100..800).
        step: start-frame step, counted in associated poses (KITTI: 10 frames; pass
            ``10 // stride`` for a strided estimate to keep KITTI's segment starts).
    Raises:
        InputError: bad inputs or too few associated poses.
    """
    if step < 1:
        raise InputError(f"kitti_drift: step must be >= 1, got {step}")
    traj_ref, traj_est = associated_pair(est_timestamps, est_T_wc, ref_timestamps, ref_T_wc, max_diff, "kitti_drift")
    traj_est, _, scale = align_pair(traj_est, traj_ref, align, "kitti_drift")
    dist = np.asarray(traj_ref.distances, dtype=np.float64)  # evo: accumulated path length
    segs = segment_errors(np.asarray(traj_est.poses_se3), np.asarray(traj_ref.poses_se3), dist, lengths, step)
    per_length = {L: {"t_err_pct": 100.0 * float(t.mean()), "r_err_deg_per_100m": float(np.degrees(r.mean())) * 100.0,
                      "n_segments": int(len(t))} for L, (t, r) in segs.items()}
    if not segs:
        return KittiDrift(None, None, 0, {}, float(dist[-1]), scale)
    t_all = np.concatenate([t for t, _ in segs.values()])
    r_all = np.concatenate([r for _, r in segs.values()])
    return KittiDrift(
        t_err_pct=100.0 * float(t_all.mean()),
        r_err_deg_per_100m=float(np.degrees(r_all.mean())) * 100.0,
        n_segments=int(len(t_all)),
        per_length=per_length,
        path_length=float(dist[-1]),
        scale=scale,
    )
