"""How precisely a keyframe's source views fix its inverse depth, per pixel.

Matching fixes a pixel's projection into a source view ``j`` to about ``MATCH_SIGMA_PX`` pixels.
Along the plane warp ``x_j ~ A + w b`` (``w`` the inverse depth, ``A = K_j R K_i^-1 p``,
``b = K_j t``; :func:`stvo_map.mvs.sweep._warp_params`) the projection moves by

    dp_j / dw = (b_xy A_z - A_xy b_z) / (A_z + w b_z)^2      pixels per unit of inverse depth,

so view ``j`` fixes ``w`` to ``MATCH_SIGMA_PX / |dp_j / dw|``; the best view (the largest parallax
rate) bounds the estimate. Near the epipole of a forward baseline the rate goes to 0 and the
uncertainty grows without bound: that is where forward-moving cameras (driving) see no depth.
In depth, ``sigma_z = z^2 sigma_w`` (first order). Fusion's consistency filter admits this much
disagreement between keyframes (:func:`stvo_map.fusion.tsdf.consistency_counts`).
"""
from __future__ import annotations

import numpy as np
import torch

from stvo_map.mvs.sweep import _warp_params

# Matching precision of the plane sweep's projection into a source view, in pixels: half of
# MVSNet's / COLMAP's 1-pixel forward-backward reprojection test (GEO_MAX_REPROJ_PX), which
# allows each of the two projections half a pixel.
MATCH_SIGMA_PX = 0.5
# Parallax rates below this (pixels per unit of inverse depth) count as none (float guard).
MIN_RATE = 1e-9


def parallax_rate(A: torch.Tensor, b: torch.Tensor, inv: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Image motion per unit of inverse depth in every source view.

    Args:
        A: (V, 3, P) and b: (V, 3), the warp ``x_j ~ A + w b`` of the P = H*W reference pixels.
        inv: (P,) inverse depth of each pixel.

    Returns:
        (V, P) pixels per unit of inverse depth; 0 where the point is behind a source camera or
        projects outside its image.
    """
    x = A + b[:, :, None] * inv.reshape(1, 1, -1)  # (V, 3, P)
    z = x[:, 2]
    zs = torch.where(z > 1e-12, z, torch.ones_like(z))
    du = (b[:, 0:1] * A[:, 2] - A[:, 0] * b[:, 2:3]) / zs**2
    dv = (b[:, 1:2] * A[:, 2] - A[:, 1] * b[:, 2:3]) / zs**2
    u, v = x[:, 0] / zs, x[:, 1] / zs
    seen = (z > 1e-12) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    return torch.where(seen, torch.hypot(du, dv), torch.zeros_like(du))


def inverse_depth_sigma(depth: torch.Tensor, intr_ref: np.ndarray, intr_src: np.ndarray, T_src_ref: np.ndarray,
                        match_sigma_px: float = MATCH_SIGMA_PX) -> torch.Tensor:
    """Standard deviation of the inverse depth that the source views give each pixel.

    Args:
        depth: (H, W) z-depth of the reference keyframe (0: none).
        intr_ref: (4,) fx fy cx cy; intr_src: (V, 4).
        T_src_ref: (V, 4, 4) reference camera -> source camera.
        match_sigma_px: matching precision in pixels.

    Returns:
        (H, W) float32 ``match_sigma_px / max_j |dp_j / dw|`` in inverse-depth units; ``inf`` where
        no source view sees the pixel with parallax, 0 where ``depth`` is 0.
    """
    H, W = depth.shape
    has = depth > 0
    inv = torch.where(has, 1.0 / depth.clamp_min(1e-12), torch.zeros_like(depth)).reshape(-1).float()
    A, b = _warp_params(H, W, intr_ref, intr_src, T_src_ref, depth.device)
    rate = parallax_rate(A, b, inv, H, W).amax(0).reshape(H, W)
    sigma = torch.where(rate > MIN_RATE, match_sigma_px / rate.clamp_min(MIN_RATE), torch.full_like(rate, float("inf")))
    return torch.where(has, sigma, torch.zeros_like(sigma)).float()
