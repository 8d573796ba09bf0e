"""A monocular depth prior for the maps: fill low-confidence pixels of multi-view / BA depth.

A monocular network (Depth Anything V2) predicts *relative inverse depth*: ``p = a / z + b`` with
unknown ``a > 0`` and ``b`` per image. Per keyframe:

1. the confident pixels (valid depth, ``confidence >= min_confidence``) give ``1 / z``;
2. scale and shift are fitted robustly, ``1 / z ≈ s p + t`` (:func:`fit_scale_shift`): an L1
   start by iteratively reweighted least squares, then Tukey's biweight with the scale from the
   median absolute deviation, so that wrong multi-view depths and wrong prior pixels (20 % and more)
   do not bias the fit;
3. every pixel without confident depth gets ``z = 1 / (s p + t)`` where that is positive
   (:func:`fill_depth`); other pixels keep their depth.

What "confident" means is the caller's: in ``fuse`` (:func:`stvo_map.fusion.tsdf.fuse_keyframes`) it
is the multi-view consistency of the keyframe depth (pixels that pass the consistency filter;
the matchers' confidences are not on one scale: the network's are sigmoid weights, DIS's are
products of texture and robust weights, median ~1e-4 on TartanAir), or, without the filter, the
keyframe confidence against ``min_confidence``.

The input is three ``(H, W)`` arrays (depth, confidence, prior inverse depth), so any depth source
with a confidence plugs in (the BA depth of ``stvo-map run`` today, multi-view stereo depth later).
The filled depth then goes through the same multi-view consistency filter as the rest, so prior
pixels that the neighbouring keyframes contradict are still dropped.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stvo.errors import InputError

# Confident depth: BA confidence is a sigmoid weight in [0, 1] (DROID's update operator, averaged
# over a keyframe's edges); 0.5 is the sigmoid's midpoint, where a weight says "more likely right".
MIN_CONFIDENCE = 0.5
# Tukey biweight constant (95 % efficiency under Gaussian noise; Holland & Welsch 1977).
TUKEY_C = 4.685
# MAD -> standard deviation for Gaussian residuals (1 / Phi^-1(3/4)).
MAD_TO_SIGMA = 1.4826
L1_ITERS = 20  # IRLS iterations of the L1 start (converges in ~10 on 20 % outliers)
TUKEY_ITERS = 10  # IRLS iterations of the biweight refinement
# The fit needs this many confident pixels (two unknowns; fewer than ~0.1 % of a 240x320 image
# says the keyframe has no trustworthy depth to anchor the prior).
MIN_FIT_PIXELS = 64
# Pixels used for the fit at most (a deterministic stride over the confident ones): plenty for two
# unknowns and keeps the fit O(1) per keyframe at any resolution.
MAX_FIT_PIXELS = 20000
IRLS_EPS = 1e-12  # floor of |residual| in the L1 weights (exact fits)


@dataclass
class DepthPriorConfig:
    """Settings of the prior fill (see the module docstring)."""

    min_confidence: float = MIN_CONFIDENCE  # depth with confidence >= this is kept and anchors the fit
    min_fit_pixels: int = MIN_FIT_PIXELS
    max_fit_pixels: int = MAX_FIT_PIXELS


@dataclass
class AffineFit:
    """``1 / z ≈ scale * prior + shift``; ``inliers``: fraction of fit pixels with non-zero biweight;
    ``sigma``: robust residual scale (inverse-depth units); ``n``: pixels used."""

    scale: float
    shift: float
    inliers: float
    sigma: float
    n: int


@dataclass
class PriorFill:
    """Output of :func:`fill_depth`.

    Attributes:
        depth: (H, W) depth, 0 where still unknown.
        valid: (H, W) bool, depth known (original or prior).
        from_prior: (H, W) bool, pixels filled from the prior.
        fit: the affine fit, or None when the keyframe had too few confident pixels (no fill).
    """

    depth: np.ndarray
    valid: np.ndarray
    from_prior: np.ndarray
    fit: AffineFit | None = None
    stats: dict = field(default_factory=dict)


def _weighted_line(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """Weighted least squares ``y ≈ s x + t``."""
    sw = w.sum()
    if sw <= 0:
        raise ValueError("no weight")
    mx, my = (w * x).sum() / sw, (w * y).sum() / sw
    dx = x - mx
    var = (w * dx * dx).sum()
    if var <= 0:
        return 0.0, float(my)
    s = float((w * dx * (y - my)).sum() / var)
    return s, float(my - s * mx)


def fit_scale_shift(prior: np.ndarray, target: np.ndarray) -> AffineFit:
    """Robust ``target ≈ scale * prior + shift`` over paired samples.

    L1 regression by IRLS (weights ``1 / |r|``; breakdown well above 20 % for outliers in the
    target), then Tukey's biweight with ``sigma = 1.4826 MAD`` re-estimated each iteration.

    Args:
        prior: (N,) prior inverse depth; target: (N,) inverse depth to match.
    Returns:
        :class:`AffineFit`.
    """
    x = np.asarray(prior, dtype=np.float64).ravel()
    y = np.asarray(target, dtype=np.float64).ravel()
    if x.shape != y.shape or x.size < 2:
        raise ValueError(f"fit_scale_shift needs two equal-length arrays of >= 2 samples, got {x.shape}, {y.shape}")
    # normalise for conditioning (the fit is affine-equivariant)
    xm, xs = np.median(x), max(float(np.std(x)), 1e-12)
    ym, ys = np.median(y), max(float(np.std(y)), 1e-12)
    xn, yn = (x - xm) / xs, (y - ym) / ys
    w = np.ones_like(xn)
    s, t = _weighted_line(xn, yn, w)
    for _ in range(L1_ITERS):
        r = np.abs(yn - (s * xn + t))
        s, t = _weighted_line(xn, yn, 1.0 / np.maximum(r, IRLS_EPS))
    sigma = 0.0
    for _ in range(TUKEY_ITERS):
        r = yn - (s * xn + t)
        sigma = MAD_TO_SIGMA * float(np.median(np.abs(r)))
        if sigma <= IRLS_EPS:  # (almost) exact fit for more than half of the samples
            break
        u = r / (TUKEY_C * sigma)
        w = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        if w.sum() <= 0:
            break
        s, t = _weighted_line(xn, yn, w)
    r = yn - (s * xn + t)
    sigma = MAD_TO_SIGMA * float(np.median(np.abs(r)))
    inl = float(np.mean(np.abs(r) < TUKEY_C * sigma)) if sigma > 0 else 1.0
    # back to the original units: y = ym + ys * (s (x - xm) / xs + t)
    scale = ys * s / xs
    shift = ym + ys * t - scale * xm
    return AffineFit(scale=float(scale), shift=float(shift), inliers=inl, sigma=float(sigma * ys), n=int(x.size))


def fill_depth(depth: np.ndarray, confidence: np.ndarray, prior_inv_depth: np.ndarray,
               config: DepthPriorConfig | None = None) -> PriorFill:
    """Keep confident depth, fill the rest from the fitted prior.

    Args:
        depth: (H, W) depth (0, negative or non-finite = unknown).
        confidence: (H, W) in [0, 1].
        prior_inv_depth: (H, W) relative inverse depth of the prior (affine-invariant).
        config: :class:`DepthPriorConfig`.
    Returns:
        :class:`PriorFill`; when fewer than ``min_fit_pixels`` are confident, nothing is filled
        (the depth is returned as it is and ``fit`` is None).
    """
    cfg = config or DepthPriorConfig()
    depth = np.asarray(depth, dtype=np.float64)
    conf = np.asarray(confidence)
    prior = np.asarray(prior_inv_depth, dtype=np.float64)
    if depth.shape != conf.shape or depth.shape != prior.shape or depth.ndim != 2:
        raise InputError(f"depth prior: depth {depth.shape}, confidence {conf.shape} and prior {prior.shape} "
                         "must be (H, W) arrays of one size")
    known = np.isfinite(depth) & (depth > 0)
    prior_ok = np.isfinite(prior)
    confident = known & (conf >= cfg.min_confidence) & prior_ok
    out = np.where(known, depth, 0.0)
    n_conf = int(confident.sum())
    stats = {"confident": n_conf, "filled": 0}
    if n_conf < max(cfg.min_fit_pixels, 2):  # nothing to anchor the prior: the depth as it is
        return PriorFill(out, known.copy(), np.zeros_like(known), None, stats)
    idx = np.flatnonzero(confident)
    step = max(1, -(-idx.size // cfg.max_fit_pixels))  # ceil: at most max_fit_pixels samples
    idx = idx[::step]
    fit = fit_scale_shift(prior.ravel()[idx], 1.0 / depth.ravel()[idx])
    inv = fit.scale * prior + fit.shift
    # low-confidence (or unknown) depth is replaced where the fitted prior gives a positive depth;
    # elsewhere the depth stays as it was (the consistency filter decides)
    fill = ~confident & prior_ok & np.isfinite(inv) & (inv > 0) & (fit.scale > 0)
    out[fill] = 1.0 / inv[fill]
    stats["filled"] = int(fill.sum())
    return PriorFill(out, known | fill, fill, fit, stats)


def apply_prior(depths: np.ndarray, valid: np.ndarray, confidence: np.ndarray, prior_inv_depth: np.ndarray,
                config: DepthPriorConfig | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """:func:`fill_depth` for every keyframe of a set.

    Args:
        depths: (K, H, W) depth; valid: (K, H, W) bool; confidence: (K, H, W);
        prior_inv_depth: (K, H, W) prior relative inverse depth.
    Returns:
        filled depths (K, H, W), valid (K, H, W), and statistics: ``pixels_from_prior``, per
        keyframe ``fits`` (scale, shift, inlier fraction; None without a fit) and ``_from_prior``
        (the (K, H, W) mask of prior pixels).
    """
    prior_inv_depth = np.asarray(prior_inv_depth)
    if prior_inv_depth.shape != depths.shape:
        raise InputError(f"depth prior: {prior_inv_depth.shape} prior maps for {depths.shape} keyframe depths")
    out_d = np.zeros_like(depths)
    out_v = np.zeros_like(valid)
    from_prior = np.zeros_like(valid)
    fits = []
    for k in range(depths.shape[0]):  # per keyframe: each has its own scale and shift
        r = fill_depth(np.where(valid[k], depths[k], 0.0), confidence[k], prior_inv_depth[k], config)
        out_d[k], out_v[k], from_prior[k] = r.depth, r.valid, r.from_prior
        fits.append(None if r.fit is None else {"scale": r.fit.scale, "shift": r.fit.shift,
                                                "inliers": r.fit.inliers, "n": r.fit.n})
    stats = {"pixels_from_prior": int(from_prior.sum()), "fits": fits, "_from_prior": from_prior}
    return out_d, out_v, stats


def depth_prior_info(model) -> dict | None:
    """What goes into ``run.json`` / ``map.json`` about the prior."""
    if model is None:
        return None
    return {"model": "depth_anything_v2", "encoder": model.config.encoder, "input_size": model.config.input_size,
            "device": str(model.device)}
