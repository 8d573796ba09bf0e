"""Filling the pixels without image evidence (textureless, occluded, inconsistent).

Two sources, in this order:

1. interpolation of the confident MVS inverse depth from around the pixel: normalised convolution
   (Knutsson & Westin, CVPR 1993) ``sum(c * inv) / sum(c)`` over windows of radius 2, 4, 8, ...
   (a push-pull pyramid, Gortler et al. 1996), taking at each pixel the smallest window in which at
   least ``FILL_MIN_SUPPORT`` of the pixels are confident. Inverse depth is affine on planes, so a
   textureless wall bounded by confident edges is interpolated close to its plane. The filled
   confidence is the normalised-convolution output certainty (the mean confidence in that window)
   times ``r0 / r``: support from farther away counts less;
2. the BA depth as prior where no window has support: ``d_ba`` times the median ratio of the MVS
   to the BA depth over the confident pixels (monocular BA depth and MVS depth share the VO's
   scale only roughly), confidence 0.
"""
from __future__ import annotations

import torch

from stvo_map.mvs.filters import box_mean

# Radii of the normalised-convolution windows, doubling (push-pull levels).
FILL_RADII = (2, 4, 8, 16, 32)
# A window supports a fill when at least this share of its pixels is confident (a tenth: e.g. a
# one-pixel-wide confident edge across a 5 x 5 window is a fifth).
FILL_MIN_SUPPORT = 0.1


def fill_depth(depth: torch.Tensor, confidence: torch.Tensor, prior: torch.Tensor,
               radii: tuple[int, ...] = FILL_RADII, min_support: float = FILL_MIN_SUPPORT) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth and confidence with the zero-confidence pixels filled.

    Args:
        depth: (H, W) MVS depth (used where ``confidence > 0``).
        confidence: (H, W) in [0, 1].
        prior: (H, W) prior depth (BA), <= 0 where unknown.

    Returns:
        depth (H, W) (0 where nothing is known) and confidence (H, W): the input's where it was
        positive, the interpolation's certainty where interpolated, 0 where the prior was used.
    """
    conf = confidence.clamp_min(0.0)
    have = (conf > 0) & (depth > 0)
    w = torch.where(have, conf, torch.zeros_like(conf))
    inv = torch.where(have, 1.0 / depth.clamp_min(1e-12), torch.zeros_like(depth))
    out_inv = torch.zeros_like(depth)
    out_conf = torch.zeros_like(depth)
    todo = ~have
    occupied = have.to(depth.dtype)
    for r in radii:
        if not bool(todo.any()):
            break
        support = box_mean(occupied, r)
        num = box_mean(w * inv, r)
        den = box_mean(w, r)
        use = todo & (support >= min_support) & (den > 0)
        out_inv = torch.where(use, num / den.clamp_min(1e-12), out_inv)
        out_conf = torch.where(use, den * (radii[0] / r), out_conf)
        todo = todo & ~use
    filled = torch.where(out_inv > 0, 1.0 / out_inv.clamp_min(1e-12), torch.zeros_like(out_inv))
    both = have & (prior > 0)
    if bool(both.any()):
        ratio = torch.median(depth[both] / prior[both])
    else:
        ratio = torch.ones((), dtype=depth.dtype, device=depth.device)
    from_prior = todo & (prior > 0)
    filled = torch.where(from_prior, prior * ratio, filled)
    depth_out = torch.where(have, depth, filled)
    conf_out = torch.where(have, conf, out_conf)
    return depth_out, conf_out
