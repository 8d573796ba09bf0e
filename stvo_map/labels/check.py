"""Label depth against a reference depth (a dataset's rendered or sensor depth)."""
from __future__ import annotations

import numpy as np

# A label off by more than this (relative) counts as wrong in :func:`depth_error`: ten times the
# consistency filter's own bound (stvo_map.mvs.config.GEO_MAX_REL_DEPTH = 1 %).
WRONG_REL_ERROR = 0.1


def depth_error(label: np.ndarray, reference: np.ndarray) -> dict:
    """Relative error ``|label - ref| / ref`` over the pixels both have.

    Args:
        label: ``(N, H, W)`` label depth (0 = none).
        reference: ``(N, H, W)`` reference depth (0 or not finite = none).
    Returns:
        ``{"median_rel_error", "p90_rel_error", "wrong_fraction" (> WRONG_REL_ERROR), "kept_fraction"
        (labels over all pixels), "checked_pixels"}``.
    """
    ref_ok = np.isfinite(reference) & (reference > 0)
    both = (label > 0) & ref_ok
    n = int(both.sum())
    out = {"kept_fraction": round(float((label > 0).mean()), 5), "checked_pixels": n}
    if n == 0:
        return out | {"median_rel_error": None, "p90_rel_error": None, "wrong_fraction": None}
    rel = np.abs(label[both] - reference[both]) / reference[both]
    return out | {"median_rel_error": round(float(np.median(rel)), 5),
                  "p90_rel_error": round(float(np.percentile(rel, 90)), 5),
                  "wrong_fraction": round(float((rel > WRONG_REL_ERROR).mean()), 5)}
