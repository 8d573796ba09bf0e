"""Filling the pixels without image evidence (textureless, occluded, inconsistent).

Two sources, in this order:

1. interpolation of the confident MVS inverse depth from around the pixel by first-order
   normalised convolution (Westin, Knutsson & Kikinis 1994; Knutsson & Westin, CVPR 1993 for the
   zeroth order): in a window around the pixel, the confidence-weighted least-squares plane
   ``inv = a + g_u u + g_v v`` through the confident pixels, evaluated at the pixel. Inverse depth
   is affine in the pixel coordinates on every 3D plane, so a textureless wall, floor or ceiling
   bounded by confident pixels (its edges, a few texture patches) is extrapolated along its own
   slant, where a weighted mean (zeroth order) would flatten it to the mean depth of its
   neighbours. The moments are box sums (cost independent of the window). Windows of radius 2, 4,
   8, ... (a push-pull pyramid, Gortler et al. 1996) are tried in turn, taking at each pixel the
   smallest window in which at least ``FILL_MIN_SUPPORT`` of the pixels are confident and whose
   confident pixels determine a plane (spread in both directions: the smallest spread of their
   positions at least ``FILL_MIN_SPREAD`` window radii). Where no window determines a plane (the
   confident pixels lie on a line), the weighted mean of the smallest supporting window is used.
   The filled confidence is the window's mean confidence (the normalised-convolution output
   certainty) times ``r0 / r``: support from farther away counts less;
2. the BA depth as prior where no window has support (last resort): ``d_ba`` times the median
   ratio of the MVS to the BA depth over the confident pixels (monocular BA depth and MVS depth
   share the VO's scale only roughly), confidence 0.
"""
from __future__ import annotations

import torch

from stvo_map.mvs.filters import box_mean

# Radii of the normalised-convolution windows, doubling (push-pull levels) up to 256, the side of
# a 320 x 240 keyframe (a window can reach the confident pixels at the far end of the image).
FILL_RADII = (2, 4, 8, 16, 32, 64, 128, 256)
# A window supports a fill when at least this share of its pixels is confident: a twentieth, one
# confident line crossing a 21 x 21 window (r = 10, the middle of the radii).
FILL_MIN_SUPPORT = 0.05
# The plane fit needs confident pixels spread in both image directions: the standard deviation of
# their positions along the thinnest direction at least this many window radii (a tenth; a window
# full of confident pixels has r / sqrt(3) = 0.58 r). Below it: the weighted mean (zeroth order).
FILL_MIN_SPREAD = 0.1


def fill_depth(depth: torch.Tensor, confidence: torch.Tensor, prior: torch.Tensor,
               radii: tuple[int, ...] = FILL_RADII, min_support: float = FILL_MIN_SUPPORT,
               min_spread: float = FILL_MIN_SPREAD) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth and confidence with the zero-confidence pixels filled.

    Args:
        depth: (H, W) MVS depth (used where ``confidence > 0``).
        confidence: (H, W) in [0, 1].
        prior: (H, W) prior depth (BA), <= 0 where unknown.
        radii, min_support, min_spread: see the module constants.

    Returns:
        depth (H, W) (0 where nothing is known) and confidence (H, W): the input's where it was
        positive, the interpolation's certainty where interpolated, 0 where the prior was used.
    """
    dt = torch.float64  # second moments of pixel coordinates (up to 1e5) in the plane fit
    H, W = depth.shape
    dev = depth.device
    conf = confidence.to(dt).clamp_min(0.0)
    have = (conf > 0) & (depth > 0)
    w = torch.where(have, conf, torch.zeros_like(conf))
    inv = torch.where(have, 1.0 / depth.to(dt).clamp_min(1e-12), torch.zeros_like(conf))
    v, u = torch.meshgrid(torch.arange(H, dtype=dt, device=dev), torch.arange(W, dtype=dt, device=dev), indexing="ij")
    out_inv = torch.zeros_like(conf)
    out_conf = torch.zeros_like(conf)
    mean_inv = torch.zeros_like(conf)  # zeroth-order fallback
    mean_conf = torch.zeros_like(conf)
    todo = ~have
    occupied = have.to(dt)
    # the weighted products whose window means are the moments of the fit, stacked: one box filter
    prods = torch.stack([occupied, w, w * u, w * v, w * u * u, w * u * v, w * v * v, w * inv, w * inv * u, w * inv * v])
    for r in radii:
        if not bool(todo.any()):
            break
        support, S, Su, Sv, Suu, Suv, Svv, Si, Siu, Siv = box_mean(prods, r)
        Sc = S.clamp_min(1e-12)
        mu, mv, mi = Su / Sc, Sv / Sc, Si / Sc
        cuu, cuv, cvv = Suu / Sc - mu * mu, Suv / Sc - mu * mv, Svv / Sc - mv * mv  # position covariance
        ciu, civ = Siu / Sc - mi * mu, Siv / Sc - mi * mv
        det = cuu * cvv - cuv * cuv
        tr = cuu + cvv
        lam_min = 0.5 * (tr - torch.sqrt((tr * tr - 4.0 * det).clamp_min(0.0)))
        plane = lam_min >= (min_spread * r) ** 2
        det_s = torch.where(plane, det, torch.ones_like(det))
        g_u = (cvv * ciu - cuv * civ) / det_s
        g_v = (cuu * civ - cuv * ciu) / det_s
        ok = todo & (support >= min_support) & (S > 0)
        # the plane where the window determines one, else the first supporting window's weighted mean
        # (kept as a fallback while larger windows are tried for a plane)
        mean_new = ok & (mean_inv == 0) & (mi > 0)
        mean_inv = torch.where(mean_new, mi, mean_inv)
        mean_conf = torch.where(mean_new, S * (radii[0] / r), mean_conf)
        val = mi + g_u * (u - mu) + g_v * (v - mv)
        use = ok & plane & (val > 0)
        out_inv = torch.where(use, val, out_inv)
        out_conf = torch.where(use, S * (radii[0] / r), out_conf)
        todo = todo & ~use
    use_mean = todo & (mean_inv > 0)
    out_inv = torch.where(use_mean, mean_inv, out_inv)
    out_conf = torch.where(use_mean, mean_conf, out_conf)
    todo = todo & ~use_mean
    filled = torch.where(out_inv > 0, 1.0 / out_inv.clamp_min(1e-12), torch.zeros_like(out_inv))
    prior = prior.to(dt)
    both = have & (prior > 0)
    if bool(both.any()):
        ratio = torch.median(depth.to(dt)[both] / prior[both])
    else:
        ratio = torch.ones((), dtype=dt, device=dev)
    from_prior = todo & (prior > 0)
    filled = torch.where(from_prior, prior * ratio, filled)
    depth_out = torch.where(have, depth.to(dt), filled).to(depth.dtype)
    conf_out = torch.where(have, conf, out_conf).to(confidence.dtype)
    return depth_out, conf_out
