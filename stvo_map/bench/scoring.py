"""Scores of one trajectory against ground truth, as the benchmark tables report them.

ATE (Sim(3)-aligned for monocular methods, :mod:`stvo.eval.ate`), RPE per frame
(:mod:`stvo.eval.rpe`), and on KITTI the odometry drift (:mod:`stvo.eval.kitti_odometry`), plus the
fraction of the sequence's ground-truth frames that the trajectory poses: under
:data:`~stvo_map.bench.protocols.MIN_POSED_FRACTION` the sequence counts as failed ("-").
"""
from __future__ import annotations

import numpy as np

from stvo.errors import STVOError
from stvo.eval.ate import ate
from stvo.eval.kitti_odometry import KITTI_STEP_FRAMES, kitti_drift
from stvo.eval.pairs import align_mode
from stvo.eval.rpe import rpe
from stvo_map.bench.protocols import MIN_POSED_FRACTION, Protocol

# the table metrics: key in a score dict -> (table title, unit)
METRICS = {
    "ate": ("ATE", "m"),
    "rpe_trans": ("RPE translation per frame", "m"),
    "rpe_rot_deg": ("RPE rotation per frame", "deg"),
    "t_err_pct": ("KITTI translation drift", "%"),
    "r_err_deg_per_100m": ("KITTI rotation drift", "deg/100 m"),
}


def score_trajectory(est_t: np.ndarray, est_T_wc: np.ndarray, gt: tuple[np.ndarray, np.ndarray],
                     proto: Protocol, stride: int) -> dict:
    """Metrics of an estimate ``(t (N,), T_wc (N, 4, 4))`` against ``gt = (t (M,), T_wc (M, 4, 4))``.

    Returns:
        ``{"status": "ok" | "failed", "error", "posed_fraction", "n_matched", "ate", "ate_scale",
        "rpe_trans", "rpe_rot_deg", "t_err_pct", "r_err_deg_per_100m"}`` (``None`` where a metric
        cannot be computed, e.g. KITTI drift on a trajectory shorter than 100 m).
    """
    out = {"status": "ok", "error": None, "posed_fraction": 0.0, "n_matched": 0,
           **{k: None for k in METRICS}, "ate_scale": None}
    align = align_mode(proto.scale_known)
    finite = np.isfinite(est_T_wc).all(axis=(1, 2))
    est_t, est_T_wc = np.asarray(est_t)[finite], np.asarray(est_T_wc)[finite]
    try:
        a = ate(est_t, est_T_wc, gt[0], gt[1], align=align)
    except STVOError as e:
        out.update(status="failed", error=str(e))
        return out
    out.update(ate=a.rmse, ate_scale=a.scale, n_matched=a.n_matched, posed_fraction=a.n_matched / max(len(gt[0]), 1))
    if out["posed_fraction"] < MIN_POSED_FRACTION:
        out.update(status="failed", error=f"only {a.n_matched} of {len(gt[0])} ground-truth frames posed "
                                         f"({100 * out['posed_fraction']:.0f}% < {100 * MIN_POSED_FRACTION:.0f}%)")
    try:
        r = rpe(est_t, est_T_wc, gt[0], gt[1], delta=1, delta_unit="frames", align=align)
        out.update(rpe_trans=r.trans_rmse, rpe_rot_deg=r.rot_rmse_deg)
    except STVOError:
        pass
    if proto.kitti_metrics:
        try:
            # KITTI's segment starts every 10 raw frames: every 10 / stride poses of a strided run
            d = kitti_drift(est_t, est_T_wc, gt[0], gt[1], align=align,
                            step=max(1, int(round(KITTI_STEP_FRAMES / stride))))
            out.update(t_err_pct=d.t_err_pct, r_err_deg_per_100m=d.r_err_deg_per_100m,
                       kitti_segments=d.n_segments, path_length=d.path_length)
        except STVOError:
            pass
    return out
