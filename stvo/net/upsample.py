"""Convex 8x upsampling (RAFT / DROID).

Each full-resolution pixel is a convex combination of the 3x3 coarse neighbours of its coarse
pixel; the weights are a softmax over the 9 neighbours of the network's ``upmask`` (576 = 9 x 8 x 8
channels, neighbour-major, then sub-row, then sub-column). Coarse values outside the map count as 0
(zero padding, as in DROID).

Example:
    >>> disp = torch.rand(3, 8, 12)
    >>> upsample_disp(disp, torch.zeros(3, 576, 8, 12)).shape
    torch.Size([3, 64, 96])
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from stvo.net.update import UPSAMPLE_FACTOR

NEIGHBOURS = 9  # 3x3 coarse neighbours


def convex_upsample(data: torch.Tensor, mask: torch.Tensor, factor: int = UPSAMPLE_FACTOR) -> torch.Tensor:
    """Convex upsampling of a multi-channel coarse map.

    Args:
        data: ``(B, C, h, w)`` coarse values.
        mask: ``(B, 9 * factor^2, h, w)`` upsampling logits.
        factor: upsampling factor.
    Returns:
        ``(B, C, factor*h, factor*w)``.
    """
    b, c, h, w = data.shape
    if mask.shape != (b, NEIGHBOURS * factor * factor, h, w):
        raise ValueError(f"mask must be {(b, NEIGHBOURS * factor * factor, h, w)}, got {tuple(mask.shape)}")
    weights = torch.softmax(mask.view(b, 1, NEIGHBOURS, factor, factor, h, w), dim=2)
    patches = F.unfold(data, kernel_size=3, padding=1).view(b, c, NEIGHBOURS, 1, 1, h, w)
    up = (weights * patches).sum(dim=2)  # (b, c, fy, fx, h, w)
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, c, factor * h, factor * w)


def upsample_disp(disps: torch.Tensor, mask: torch.Tensor, factor: int = UPSAMPLE_FACTOR) -> torch.Tensor:
    """Convex upsampling of inverse depths.

    Args:
        disps: ``(N, h, w)`` coarse inverse depths.
        mask: ``(N, 576, h, w)`` upsampling logits (``upmask`` of the update step).
    Returns:
        ``(N, 8h, 8w)``.
    """
    return convex_upsample(disps.unsqueeze(1), mask, factor).squeeze(1)
