"""Estimate / reference trajectory pairs for the metrics: checks, evo conversion, association, alignment.

Every metric of :mod:`stvo.eval` (ATE, RPE, KITTI drift) takes the same inputs (timestamps and
camera-to-world ``(N, 4, 4)`` poses of an estimate and of a reference) and goes through the same
three steps, all done by evo (``evo.core``), as its command-line tools do:

1. **associate** by timestamp (``evo.core.sync.associate_trajectories``, nearest time within
   :data:`stvo.data.poses.MAX_TIME_DIFF`; ``evo_ape --t_max_diff``);
2. **align** the estimate to the reference (``PoseTrajectory3D.align``, Umeyama): ``"sim3"`` with
   scale for monocular VO (its scale is arbitrary), ``"se3"`` when the scale is known (stereo,
   RGB-D, metric-scaled runs), or ``"none"`` (``evo_ape -as`` / ``-a`` / no flag);
3. the metric itself, on the aligned pair.

evo keeps quaternions as ``qw qx qy qz``; poses cross the boundary here as 4x4 matrices
(``poses_se3=``), so no quaternion order can be mixed up.
"""
from __future__ import annotations

import copy
import logging

import numpy as np

from stvo.data.poses import MAX_TIME_DIFF
from stvo.errors import InputError

ALIGN_MODES = ("sim3", "se3", "none")
# Fewest associated poses that can be aligned: 3 non-collinear positions fix a Sim(3).
MIN_MATCHED = 3


def align_mode(scale_known: bool) -> str:
    """The protocol's alignment: ``"se3"`` when the estimate's scale is metric, else ``"sim3"`` (monocular)."""
    return "se3" if scale_known else "sim3"


def check_poses(name: str, timestamps: np.ndarray, T_wc: np.ndarray, what: str = "eval") -> tuple[np.ndarray, np.ndarray]:
    """``timestamps (N,)`` and ``T_wc (N, 4, 4)`` as float64, or :class:`InputError` naming the problem."""
    timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    T_wc = np.asarray(T_wc, dtype=np.float64)
    if T_wc.ndim != 3 or T_wc.shape[1:] != (4, 4):
        raise InputError(f"{what}: {name} poses must be (N, 4, 4) camera-to-world matrices, got {T_wc.shape}")
    if T_wc.shape[0] != timestamps.shape[0]:
        raise InputError(f"{what}: {name} has {timestamps.shape[0]} timestamps but {T_wc.shape[0]} poses")
    if not np.isfinite(T_wc).all() or not np.isfinite(timestamps).all():
        raise InputError(f"{what}: {name} poses or timestamps contain NaN or inf")
    return timestamps, T_wc


def to_evo(timestamps: np.ndarray, T_wc: np.ndarray):
    """``(N,)`` timestamps + ``(N, 4, 4)`` ``T_wc`` -> ``evo.core.trajectory.PoseTrajectory3D``.

    Rotations are re-orthonormalised first (evo checks SE(3) validity; text files carry ~1e-7 rounding).
    """
    from evo.core.trajectory import PoseTrajectory3D

    T = np.array(T_wc, dtype=np.float64, copy=True)
    U, _, Vt = np.linalg.svd(T[:, :3, :3])
    D = np.ones((T.shape[0], 3))
    D[:, 2] = np.sign(np.linalg.det(U @ Vt))
    T[:, :3, :3] = (U * D[:, None, :]) @ Vt
    return PoseTrajectory3D(poses_se3=list(T), timestamps=np.asarray(timestamps, dtype=np.float64))


def associated_pair(est_timestamps, est_T_wc, ref_timestamps, ref_T_wc, max_diff: float = MAX_TIME_DIFF,
                    what: str = "eval"):
    """Check, convert and associate: ``(traj_ref, traj_est)`` evo trajectories of equal length.

    Raises:
        InputError: bad shapes / values, or fewer than :data:`MIN_MATCHED` associated poses.
    """
    from evo.core import sync

    est_timestamps, est_T_wc = check_poses("estimate", est_timestamps, est_T_wc, what)
    ref_timestamps, ref_T_wc = check_poses("reference", ref_timestamps, ref_T_wc, what)
    logging.getLogger("evo").setLevel(logging.WARNING)
    try:
        traj_ref, traj_est = sync.associate_trajectories(to_evo(ref_timestamps, ref_T_wc),
                                                         to_evo(est_timestamps, est_T_wc), max_diff=max_diff)
    except sync.SyncException as e:
        raise InputError(f"{what}: {e}") from None
    if traj_est.num_poses < MIN_MATCHED:
        raise InputError(f"{what}: only {traj_est.num_poses} poses matched within {max_diff} s; "
                         f"need at least {MIN_MATCHED}")
    return traj_ref, traj_est


def align_pair(traj_est, traj_ref, align: str, what: str = "eval"):
    """Align (a copy of) ``traj_est`` to ``traj_ref`` with evo's Umeyama.

    Returns:
        ``(aligned traj_est, alignment (4, 4) [[s R, t], [0, 1]], scale)``.
    Raises:
        InputError: unknown ``align`` or a degenerate (e.g. static) trajectory.
    """
    if align not in ALIGN_MODES:
        raise InputError(f"{what}: align must be one of {ALIGN_MODES}, got {align!r}")
    alignment = np.eye(4)
    if align == "none":
        return traj_est, alignment, 1.0
    traj_est = copy.deepcopy(traj_est)
    try:
        r_a, t_a, s = traj_est.align(traj_ref, correct_scale=(align == "sim3"))
    except Exception as e:  # evo GeometryException: degenerate (e.g. static) trajectory
        raise InputError(f"{what}: alignment failed ({e})") from None
    scale = float(s) if align == "sim3" else 1.0
    alignment[:3, :3] = scale * np.asarray(r_a)
    alignment[:3, 3] = np.asarray(t_a)
    return traj_est, alignment, scale


def statistics(metric) -> dict:
    """``rmse, mean, median, max`` of an evo metric that has processed its data."""
    from evo.core.metrics import StatisticsType as S

    return {k: float(metric.get_statistic(getattr(S, k))) for k in ("rmse", "mean", "median", "max")}
