"""Image-space filters of the depth stage: box and guided filters (cost aggregation) and the
edge-aware depth filter (smoothing within surfaces, flying pixels at depth edges removed).

All work on torch tensors ``(..., H, W)`` and are vectorised (no loops over pixels).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def _box_sum_last(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Sums over ``2 r + 1`` neighbours along the last axis (zero outside), by a running sum."""
    n = x.shape[-1]
    r = min(radius, n - 1)
    c = torch.cumsum(x, dim=-1)
    out = torch.empty_like(c)
    out[..., :n - r] = c[..., r:]  # c[i + r]
    out[..., n - r:] = c[..., -1:]  # window clipped at the end
    out[..., r + 1:] -= c[..., :n - r - 1]  # minus c[i - r - 1]
    return out


def _window_counts(n: int, radius: int, device, dtype) -> torch.Tensor:
    """Pixels inside each clipped window along an axis of length ``n``, ``(n,)``."""
    i = torch.arange(n, device=device)
    return ((i + radius).clamp(max=n - 1) - (i - radius).clamp(min=0) + 1).to(dtype)


def box_mean(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Mean over ``(2 r + 1)^2`` windows, windows clipped at the border (mean of the pixels inside).

    Separable running sums (cost independent of ``r``).

    Args:
        x: (..., H, W) float.
        radius: r >= 0.

    Returns:
        (..., H, W), same dtype.
    """
    if radius <= 0:
        return x
    H, W = x.shape[-2:]
    y = _box_sum_last(x, radius)
    y = _box_sum_last(y.transpose(-1, -2), radius).transpose(-1, -2)
    cnt = _window_counts(H, radius, x.device, x.dtype)[:, None] * _window_counts(W, radius, x.device, x.dtype)[None, :]
    return y / cnt


def guided_filter(guide_mean: torch.Tensor, guide_var: torch.Tensor, guide: torch.Tensor, p: torch.Tensor,
                  radius: int, eps: float) -> torch.Tensor:
    """Grey-guide guided filter (He, Sun, Tang, ECCV 2010) of a stack of slices.

    Args:
        guide_mean, guide_var: (H, W) box mean and variance of the guide (precomputed once).
        guide: (H, W) guide image.
        p: (N, H, W) slices to filter (e.g. cost-volume planes).
        radius, eps: box radius and regularisation.

    Returns:
        (N, H, W) filtered slices.
    """
    if radius <= 0:
        return p
    mean_p = box_mean(p, radius)
    # in place on the box means (fresh tensors): the slices are the sweep's largest arrays
    a = box_mean(p * guide, radius).addcmul_(guide_mean, mean_p, value=-1.0).div_(guide_var + eps)
    b = mean_p.addcmul_(a, guide_mean, value=-1.0)
    return box_mean(a, radius).mul_(guide).add_(box_mean(b, radius))


_OFFSETS = ((0, 1), (1, 0), (1, 1), (1, -1))  # the 4 directions through a pixel (x, y, two diagonals)


def _shift(x: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
    """``x`` shifted so that ``out[y, x] = x[y + dy, x + dx]`` (replicated border)."""
    if x.dtype == torch.bool:
        return _shift(x.float(), dy, dx) > 0.5
    H, W = x.shape[-2:]
    pad = F.pad(x.reshape(-1, 1, H, W), (1, 1, 1, 1), mode="replicate")
    return pad[:, :, 1 + dy:1 + dy + H, 1 + dx:1 + dx + W].reshape(x.shape)


def flying_pixels(inv: torch.Tensor, valid: torch.Tensor, rel_tol: float) -> torch.Tensor:
    """Pixels at depth discontinuities (the "flying pixels" that smear meshes across edges).

    The inverse depth of a plane is affine in the pixel coordinates, so its second difference
    ``inv[p - d] - 2 inv[p] + inv[p + d]`` is 0 on every plane, whatever its slant; a pixel is
    flagged when, in one of the 4 directions, it exceeds ``rel_tol * inv[p]``, or when both its
    neighbours in that direction are flagged (a pixel half-way across a jump).

    Args:
        inv: (H, W) inverse depth; valid: (H, W) bool; rel_tol: relative tolerance.

    Returns:
        (H, W) bool, True at flying pixels (only valid pixels are flagged).
    """
    flag = torch.zeros_like(valid)
    for dy, dx in _OFFSETS:
        a, b = _shift(inv, -dy, -dx), _shift(inv, dy, dx)
        both = _shift(valid, -dy, -dx) & _shift(valid, dy, dx)
        f = both & ((a - 2 * inv + b).abs() > rel_tol * inv)
        # a pixel half-way across a jump has a zero second difference itself, but both of its
        # neighbours in that direction are flagged
        flag |= f | (_shift(f, -dy, -dx) & _shift(f, dy, dx))
    return flag & valid


def edge_aware_smooth(inv: torch.Tensor, weight: torch.Tensor, rel_tol: float) -> torch.Tensor:
    """One pass of a 3 x 3 range-gated weighted mean of inverse depth.

    Neighbours within ``rel_tol`` (relative) of the centre's inverse depth are averaged with
    their ``weight`` (confidence); neighbours across a depth edge are left out, so edges stay
    sharp (the range test of a joint bilateral filter with a box spatial kernel).

    Args:
        inv: (H, W) inverse depth; weight: (H, W) >= 0 (0 = not used).

    Returns:
        (H, W) smoothed inverse depth (unchanged where ``weight`` is 0).
    """
    num = inv * weight
    den = weight.clone()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            n_inv, n_w = _shift(inv, dy, dx), _shift(weight, dy, dx)
            close = (n_inv - inv).abs() <= rel_tol * inv
            w = torch.where(close, n_w, torch.zeros_like(n_w))
            num = num + w * n_inv
            den = den + w
    out = torch.where(den > 0, num / den.clamp_min(1e-12), inv)
    return torch.where(weight > 0, out, inv)
