"""Relative pose error (RPE), computed with evo: the drift over a fixed step.

For each pair of associated poses ``(i, i + delta)`` the relative motion of the estimate is
compared with that of the reference (TUM RGB-D benchmark, Sturm et al. 2012, eq. 3:
``E_i = (Q_i^-1 Q_{i+delta})^-1 (P_i^-1 P_{i+delta})``); the translation part (units of the
reference) and the rotation angle (degrees) of ``E_i`` are summarised. ``delta`` is counted in
frames or, with ``delta_unit="m"``, in metres travelled (evo picks the pairs). The estimate is
first aligned like for the ATE (Sim(3) for monocular VO: the scale matters for the translation
part), as ``evo_rpe --align --correct_scale --delta D --delta_unit f|m``.

Example:
    >>> r = rpe(t_est, T_wc_est, t_gt, T_wc_gt, delta=1)
    >>> print(f"RPE {r.trans_rmse:.4f} m, {r.rot_rmse_deg:.3f} deg per frame")
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stvo.data.poses import MAX_TIME_DIFF
from stvo.errors import InputError
from stvo.eval.pairs import align_pair, associated_pair, statistics

# evo's names of the delta units: frames, metres (evo_rpe --delta_unit f|m)
DELTA_UNITS = {"frames": "frames", "f": "frames", "m": "meters", "meters": "meters"}
# evo_rpe's default relative tolerance on a metre delta (--delta_tol 0.1)
DEFAULT_DELTA_TOL = 0.1


@dataclass
class RpeResult:
    """RPE statistics.

    Attributes:
        trans_rmse, trans_mean, trans_median, trans_max: translation part of ``E_i`` (reference units).
        rot_rmse_deg, rot_mean_deg, rot_median_deg, rot_max_deg: rotation angle of ``E_i`` (degrees).
        n_pairs: number of pose pairs.
        delta, delta_unit: the step.
        scale: scale of the alignment (1 unless ``align="sim3"``).
    """

    trans_rmse: float
    trans_mean: float
    trans_median: float
    trans_max: float
    rot_rmse_deg: float
    rot_mean_deg: float
    rot_median_deg: float
    rot_max_deg: float
    n_pairs: int
    delta: float
    delta_unit: str
    scale: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def rpe(
    est_timestamps: np.ndarray,
    est_T_wc: np.ndarray,
    ref_timestamps: np.ndarray,
    ref_T_wc: np.ndarray,
    delta: float = 1,
    delta_unit: str = "frames",
    align: str = "sim3",
    max_diff: float = MAX_TIME_DIFF,
    all_pairs: bool = False,
    delta_tol: float = DEFAULT_DELTA_TOL,
) -> RpeResult:
    """Relative pose error of an estimate against a reference (translation and rotation).

    Args:
        est_timestamps, est_T_wc: (N,) and (N, 4, 4) camera-to-world poses of the estimate.
        ref_timestamps, ref_T_wc: (M,) and (M, 4, 4) of the reference.
        delta: step between the two poses of a pair.
        delta_unit: ``"frames"`` (associated poses) or ``"m"`` (path length of the reference).
        align: ``"sim3"`` (monocular), ``"se3"`` or ``"none"``.
        max_diff: timestamp association tolerance (s).
        all_pairs: every pair ``(i, i + delta)`` instead of consecutive, non-overlapping ones (evo_rpe --all_pairs).
        delta_tol: relative tolerance of a metre step (evo_rpe --delta_tol).

    Raises:
        InputError: bad inputs, too few poses, or no pair at this ``delta``.
    """
    from evo.core import metrics
    from evo.core.units import Unit

    if delta_unit not in DELTA_UNITS:
        raise InputError(f"rpe: delta_unit must be one of {sorted(DELTA_UNITS)}, got {delta_unit!r}")
    if not delta > 0:
        raise InputError(f"rpe: delta must be positive, got {delta}")
    unit = Unit.frames if DELTA_UNITS[delta_unit] == "frames" else Unit.meters
    traj_ref, traj_est = associated_pair(est_timestamps, est_T_wc, ref_timestamps, ref_T_wc, max_diff, "rpe")
    traj_est, _, scale = align_pair(traj_est, traj_ref, align, "rpe")
    stats = {}
    n_pairs = 0
    for key, relation in (("trans", metrics.PoseRelation.translation_part),
                          ("rot", metrics.PoseRelation.rotation_angle_deg)):
        m = metrics.RPE(relation, delta=delta, delta_unit=unit, rel_delta_tol=delta_tol, all_pairs=all_pairs)
        try:
            m.process_data((traj_ref, traj_est))
        except Exception as e:  # evo FilterException: no pair at this delta
            raise InputError(f"rpe: {e}") from None
        stats[key] = statistics(m)
        n_pairs = len(m.error)
    t, r = stats["trans"], stats["rot"]
    return RpeResult(
        trans_rmse=t["rmse"], trans_mean=t["mean"], trans_median=t["median"], trans_max=t["max"],
        rot_rmse_deg=r["rmse"], rot_mean_deg=r["mean"], rot_median_deg=r["median"], rot_max_deg=r["max"],
        n_pairs=int(n_pairs), delta=float(delta), delta_unit=DELTA_UNITS[delta_unit], scale=scale,
    )
