"""Keyframe depth accuracy against ground truth: AbsRel and delta < 1.25 after a median scale.

Monocular depth has an arbitrary scale, so each depth map is first multiplied by
``median(gt) / median(est)`` over the pixels compared (the usual monocular-depth protocol, Eigen et
al. 2014 / Zhou et al. 2017), then

* AbsRel = mean ``|est - gt| / gt``;
* delta < 1.25 = fraction of pixels with ``max(est / gt, gt / est) < 1.25``.
"""
from __future__ import annotations

import numpy as np

DELTA_THRESHOLD = 1.25  # Eigen et al. 2014


def depth_errors(est: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> dict:
    """AbsRel and delta < 1.25 of one depth map after a median scale.

    Args:
        est: (H, W) estimated depth (<= 0: none); gt: (H, W) ground truth (<= 0 / non-finite: none).
        mask: (H, W) bool, extra pixel selection (e.g. confident pixels).

    Returns:
        ``{"abs_rel", "delta1", "scale", "pixels"}``; NaN metrics when no pixel is compared.
    """
    est = np.asarray(est, np.float64)
    gt = np.asarray(gt, np.float64)
    ok = np.isfinite(est) & (est > 0) & np.isfinite(gt) & (gt > 0)
    if mask is not None:
        ok &= mask
    n = int(ok.sum())
    if n == 0:
        return {"abs_rel": float("nan"), "delta1": float("nan"), "scale": float("nan"), "pixels": 0}
    e, g = est[ok], gt[ok]
    s = np.median(g) / np.median(e)
    e = e * s
    ratio = np.maximum(e / g, g / e)
    return {"abs_rel": float(np.mean(np.abs(e - g) / g)), "delta1": float(np.mean(ratio < DELTA_THRESHOLD)),
            "scale": float(s), "pixels": n}
