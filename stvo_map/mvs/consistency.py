"""Multi-view geometric consistency of keyframe depth maps (MVSNet / COLMAP's geometric filter).

A pixel ``p`` of keyframe ``i`` with depth ``d_i`` is back-projected, projected into source view
``j`` at ``p_j``, where ``j``'s depth ``d_j`` (nearest pixel: no mixing across edges) is
back-projected and projected back into ``i`` at ``p'`` with depth ``d'``. View ``j`` confirms ``p``
when the forward-backward reprojection error ``|p - p'|`` and the relative depth difference
``|d' - d_i| / d_i`` are both small. A depth map corrupted in a region is rejected there because the
other views' depths do not come back to it.
"""
from __future__ import annotations

import numpy as np
import torch


def _K(intr: torch.Tensor) -> torch.Tensor:
    fx, fy, cx, cy = intr
    z, o = torch.zeros((), dtype=intr.dtype, device=intr.device), torch.ones((), dtype=intr.dtype, device=intr.device)
    return torch.stack([torch.stack([fx, z, cx]), torch.stack([z, fy, cy]), torch.stack([z, z, o])])


def consistent_views(depth_i: torch.Tensor, valid_i: torch.Tensor, depth_src: torch.Tensor, valid_src: torch.Tensor,
                     intr_i: np.ndarray, intr_src: np.ndarray, T_src_ref: np.ndarray,
                     max_reproj_px: float, max_rel_depth: float) -> torch.Tensor:
    """Number of source views confirming each pixel of keyframe ``i``.

    Args:
        depth_i: (H, W) depth of ``i``; valid_i: (H, W) bool.
        depth_src: (V, H, W) depths of the source views; valid_src: (V, H, W) bool.
        intr_i: (4,); intr_src: (V, 4) fx fy cx cy.
        T_src_ref: (V, 4, 4) camera ``i`` -> camera ``j``.
        max_reproj_px, max_rel_depth: thresholds of the test.

    Returns:
        (H, W) int32 counts (0 where ``valid_i`` is False).
    """
    dev = depth_i.device
    H, W = depth_i.shape
    V = depth_src.shape[0]
    dt = torch.float64
    v_, u_ = torch.meshgrid(torch.arange(H, device=dev, dtype=dt), torch.arange(W, device=dev, dtype=dt), indexing="ij")
    pix = torch.stack([u_, v_, torch.ones_like(u_)]).reshape(3, -1)  # (3, P)
    Ki = _K(torch.as_tensor(intr_i, dtype=dt, device=dev))
    Ki_inv = torch.linalg.inv(Ki)
    Xi = (Ki_inv @ pix) * depth_i.reshape(1, -1).to(dt)  # (3, P) camera i
    count = torch.zeros(H * W, dtype=torch.int32, device=dev)
    for v in range(V):
        T = torch.as_tensor(T_src_ref[v], dtype=dt, device=dev)
        Kj = _K(torch.as_tensor(intr_src[v], dtype=dt, device=dev))
        Xj = T[:3, :3] @ Xi + T[:3, 3:4]
        zj = Xj[2]
        pj = Kj @ Xj
        uj = pj[0] / torch.where(zj > 0, zj, torch.ones_like(zj))
        vj = pj[1] / torch.where(zj > 0, zj, torch.ones_like(zj))
        ru, rv = torch.round(uj), torch.round(vj)
        inside = (zj > 0) & (ru >= 0) & (ru <= W - 1) & (rv >= 0) & (rv <= H - 1)
        iu = torch.where(inside, ru, torch.zeros_like(ru)).long()
        iv = torch.where(inside, rv, torch.zeros_like(rv)).long()
        dj = depth_src[v][iv, iu].to(dt)
        ok = inside & valid_src[v][iv, iu] & (dj > 0)
        # back-project j's depth at the (sub-pixel) projection and bring it back into i
        Xj_back = (torch.linalg.inv(Kj) @ torch.stack([uj, vj, torch.ones_like(uj)])) * dj
        Ti = torch.linalg.inv(T)
        Xi_back = Ti[:3, :3] @ Xj_back + Ti[:3, 3:4]
        zb = Xi_back[2]
        pb = Ki @ Xi_back
        zbs = torch.where(zb > 0, zb, torch.ones_like(zb))
        err = torch.hypot(pb[0] / zbs - pix[0], pb[1] / zbs - pix[1])
        rel = (zb - Xi[2]).abs() / Xi[2].clamp_min(1e-12)
        count += (ok & (zb > 0) & (err < max_reproj_px) & (rel < max_rel_depth)).int()
    return torch.where(valid_i.reshape(-1), count, torch.zeros_like(count)).reshape(H, W)
