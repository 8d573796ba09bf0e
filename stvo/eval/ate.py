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

from dataclasses import dataclass, field

import numpy as np

from stvo.data.poses import MAX_TIME_DIFF
from stvo.eval.pairs import ALIGN_MODES, MIN_MATCHED, align_pair, associated_pair, statistics

__all__ = ["AteResult", "ate", "ALIGN_MODES", "MIN_MATCHED"]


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


def ate(
    est_timestamps: np.ndarray,
    est_T_wc: np.ndarray,
    ref_timestamps: np.ndarray,
    ref_T_wc: np.ndarray,
    align: str = "sim3",
    max_diff: float = MAX_TIME_DIFF,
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
    from evo.core import metrics

    traj_ref, traj_est = associated_pair(est_timestamps, est_T_wc, ref_timestamps, ref_T_wc, max_diff, "ate")
    traj_est, alignment, scale = align_pair(traj_est, traj_ref, align, "ate")
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    return AteResult(
        **statistics(ape),
        n_matched=int(traj_est.num_poses),
        scale=scale,
        alignment=alignment,
        errors=np.asarray(ape.error, dtype=np.float64).copy(),
        timestamps=np.asarray(traj_ref.timestamps, dtype=np.float64).copy(),
    )
