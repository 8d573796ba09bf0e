"""Absolute trajectory error (ATE) of camera positions, computed with evo.

The estimate is associated with the reference by timestamp (nearest time within ``max_diff``),
aligned (Umeyama Sim(3) for monocular VO, SE(3), or not at all) and the translation part of the
absolute pose error is summarised (RMSE, mean, median, max), as ``evo_ape --align --correct_scale``.

evo keeps quaternions as ``qw qx qy qz``; here poses cross the boundary as 4x4 matrices
(``poses_se3=``), so no quaternion order can be mixed up.

Example:
    >>> res = ate(t_est, T_wc_est, t_gt, T_wc_gt, align="sim3")
    >>> print(f"ATE {res.rmse:.3f} m over {res.n_matched} poses, scale {res.scale:.3f}")
"""
from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, field

import numpy as np

from stvo.errors import InputError

ALIGN_MODES = ("sim3", "se3", "none")
DEFAULT_MAX_DIFF = 0.01  # seconds; evo's default association tolerance (evo_ape --t_max_diff)
# Fewest associated poses that can be aligned: 3 non-collinear positions fix a Sim(3).
MIN_MATCHED = 3


@dataclass
class AteResult:
    """ATE statistics (units of the reference trajectory, e.g. metres).

    Attributes:
        rmse, mean, median, max: statistics of the per-pose position errors after alignment.
        n_matched: number of associated poses.
        scale: scale of the alignment (1 unless ``align="sim3"``).
        alignment: (4, 4) ``[[s R, t], [0, 1]]`` mapping estimated positions to the reference frame.
        errors: (n_matched,) per-pose position errors.
        timestamps: (n_matched,) reference timestamps of the associated poses.
    """

    rmse: float
    mean: float
    median: float
    max: float
    n_matched: int
    scale: float
    alignment: np.ndarray
    errors: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    timestamps: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))

    def as_dict(self) -> dict:
        """JSON-friendly summary (no per-pose arrays)."""
        return {
            "rmse": self.rmse,
            "mean": self.mean,
            "median": self.median,
            "max": self.max,
            "n_matched": self.n_matched,
            "scale": self.scale,
            "alignment": self.alignment.tolist(),
        }


def _check_poses(name: str, timestamps: np.ndarray, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    T_wc = np.asarray(T_wc, dtype=np.float64)
    if T_wc.ndim != 3 or T_wc.shape[1:] != (4, 4):
        raise InputError(f"ate: {name} poses must be (N, 4, 4) camera-to-world matrices, got {T_wc.shape}")
    if T_wc.shape[0] != timestamps.shape[0]:
        raise InputError(f"ate: {name} has {timestamps.shape[0]} timestamps but {T_wc.shape[0]} poses")
    if not np.isfinite(T_wc).all() or not np.isfinite(timestamps).all():
        raise InputError(f"ate: {name} poses or timestamps contain NaN or inf")
    return timestamps, T_wc


def _to_evo(timestamps: np.ndarray, T_wc: np.ndarray):
    from evo.core.trajectory import PoseTrajectory3D

    # re-orthonormalise rotations (evo checks SE(3) validity; files carry ~1e-7 rounding)
    T = T_wc.copy()
    U, _, Vt = np.linalg.svd(T[:, :3, :3])
    D = np.ones((T.shape[0], 3))
    D[:, 2] = np.sign(np.linalg.det(U @ Vt))
    T[:, :3, :3] = (U * D[:, None, :]) @ Vt
    return PoseTrajectory3D(poses_se3=list(T), timestamps=timestamps)


def ate(
    est_timestamps: np.ndarray,
    est_T_wc: np.ndarray,
    ref_timestamps: np.ndarray,
    ref_T_wc: np.ndarray,
    align: str = "sim3",
    max_diff: float = DEFAULT_MAX_DIFF,
) -> AteResult:
    """Absolute trajectory error of estimated camera positions against a reference.

    Args:
        est_timestamps: (N,) timestamps of the estimate.
        est_T_wc: (N, 4, 4) estimated camera-to-world poses.
        ref_timestamps: (M,) timestamps of the reference (ground truth).
        ref_T_wc: (M, 4, 4) reference camera-to-world poses.
        align: ``"sim3"`` (Umeyama with scale, for monocular), ``"se3"`` or ``"none"``.
        max_diff: largest timestamp difference (s) for associating two poses.

    Returns:
        :class:`AteResult`.

    Raises:
        InputError: bad shapes, unknown ``align``, or fewer than 3 associated poses.
    """
    from evo.core import metrics, sync

    if align not in ALIGN_MODES:
        raise InputError(f"ate: align must be one of {ALIGN_MODES}, got {align!r}")
    est_timestamps, est_T_wc = _check_poses("estimate", est_timestamps, est_T_wc)
    ref_timestamps, ref_T_wc = _check_poses("reference", ref_timestamps, ref_T_wc)

    traj_est = _to_evo(est_timestamps, est_T_wc)
    traj_ref = _to_evo(ref_timestamps, ref_T_wc)
    logging.getLogger("evo").setLevel(logging.WARNING)
    try:
        traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est, max_diff=max_diff)
    except sync.SyncException as e:
        raise InputError(f"ate: {e}") from None
    n = traj_est.num_poses
    if n < MIN_MATCHED:
        raise InputError(f"ate: only {n} poses matched within {max_diff} s; need at least {MIN_MATCHED}")

    alignment = np.eye(4)
    scale = 1.0
    if align != "none":
        traj_est = copy.deepcopy(traj_est)
        try:
            r_a, t_a, s = traj_est.align(traj_ref, correct_scale=(align == "sim3"))
        except Exception as e:  # evo GeometryException: degenerate (e.g. static) trajectory
            raise InputError(f"ate: alignment failed ({e})") from None
        scale = float(s) if align == "sim3" else 1.0
        alignment[:3, :3] = scale * np.asarray(r_a)
        alignment[:3, 3] = np.asarray(t_a)

    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    stat = metrics.StatisticsType
    return AteResult(
        rmse=float(ape.get_statistic(stat.rmse)),
        mean=float(ape.get_statistic(stat.mean)),
        median=float(ape.get_statistic(stat.median)),
        max=float(ape.get_statistic(stat.max)),
        n_matched=int(n),
        scale=scale,
        alignment=alignment,
        errors=np.asarray(ape.error, dtype=np.float64).copy(),
        timestamps=np.asarray(traj_ref.timestamps, dtype=np.float64).copy(),
    )
