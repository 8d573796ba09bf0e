"""Spatial Activation Module (SAM, paper section "Spatial Activation Module").

A Spatial Attention Matrix ``A = softmax(q k^T / sqrt(D_in))`` over the ``hw`` tokens of each
*frame* at 1/8 resolution is computed from that frame's depth, once per frame (never per edge), and
applied to the context feature and the motion feature of every edge leaving the frame:

    C_S  = C + alpha_c * A C          F_ST = F_motion + alpha_f * A F_motion

with learned scalars ``alpha_c``, ``alpha_f`` initialised to 0, so that an STVO model loaded from
DROID weights starts exactly as DROID-VO.

Query / key (project decision, docs/stvo_design.md): the paper's literal ``q = D W_q``,
``k = D W_k`` with ``W in R^{1 x D_in}`` on a scalar depth makes ``q k^T = s d_i d_j`` (rank one:
every pixel attends to the extreme depths). The default ``mode="embedding"`` instead maps
``[normalised inverse depth, x, y]`` through two 3x3 convs and 1x1 projections to ``q, k``, so
pixels attend to pixels of similar depth nearby. ``mode="literal"`` keeps the paper's formula
for the ablation. The inverse depth is normalised by its per-frame mean (monocular scale is
arbitrary).

Depth source: the BA inverse depth (default) or an external per-frame inverse depth; the caller
passes whichever it uses (see :func:`depth_to_sam_disp` for metric depth maps).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

SAM_MODES = ("embedding", "literal")
DISP_MEAN_EPS = 1e-6  # guards the per-frame mean of the inverse depth (an all-zero map)
MIN_DEPTH_M = 1e-3  # metric depths below this (metres) are treated as invalid in depth_to_sam_disp


@dataclass
class SAMConfig:
    """Spatial Activation Module settings."""

    mode: str = "embedding"  # "embedding" (project default) or "literal" (paper formula, rank one)
    embed_dim: int = 32  # channels of the depth-embedding convs
    qk_dim: int = 32  # D_in: query / key channels
    # Memory bound of the attention matrices held at once (logits + softmax, float): frames are
    # processed in chunks of this size (a memory loop over frames, never over edges). 256 MB holds
    # all frames of a 240x320 window and ~3 frames at 384x512 (3072 tokens, 38 MB per matrix).
    max_attention_mb: float = 256.0


class SpatialActivation(nn.Module):
    """The SAM (``sam.*`` parameters).

    Args:
        config: :class:`SAMConfig`.
    """

    def __init__(self, config: SAMConfig | None = None) -> None:
        super().__init__()
        self.config = config or SAMConfig()
        if self.config.mode not in SAM_MODES:
            raise ValueError(f"SAM mode must be one of {SAM_MODES}, got '{self.config.mode}'")
        d, q = self.config.embed_dim, self.config.qk_dim
        if self.config.mode == "embedding":
            self.embed = nn.Sequential(
                nn.Conv2d(3, d, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(d, d, 3, padding=1), nn.ReLU(inplace=True)
            )
            self.to_q = nn.Conv2d(d, q, 1)
            self.to_k = nn.Conv2d(d, q, 1)
        else:
            self.w_q = nn.Parameter(torch.randn(1, q) / math.sqrt(q))
            self.w_k = nn.Parameter(torch.randn(1, q) / math.sqrt(q))
        self.alpha_c = nn.Parameter(torch.zeros(()))  # paper: learned scalar; 0 -> DROID at init
        self.alpha_f = nn.Parameter(torch.zeros(()))

    @staticmethod
    def normalise(disps: torch.Tensor) -> torch.Tensor:
        """Inverse depth divided by its per-frame mean, ``(U, h, w) -> (U, h, w)``."""
        mean = disps.mean(dim=(1, 2), keepdim=True).clamp(min=DISP_MEAN_EPS)
        return disps / mean

    def attention(self, disps: torch.Tensor) -> torch.Tensor:
        """Spatial Attention Matrix of each frame.

        Args:
            disps: ``(U, h, w)`` inverse depths of the ``U`` frames.
        Returns:
            ``(U, hw, hw)``; row ``i`` (query pixel ``i = y*w + x``) sums to 1 over the keys.
        """
        u, h, w = disps.shape
        d = self.normalise(disps)
        if self.config.mode == "literal":
            t = d.reshape(u, h * w, 1)
            logits = (t * self.w_q) @ (t * self.w_k).transpose(1, 2)  # q k^T = d_i d_j (W_q . W_k)
        else:
            ys = torch.linspace(-1.0, 1.0, h, device=d.device, dtype=d.dtype)
            xs = torch.linspace(-1.0, 1.0, w, device=d.device, dtype=d.dtype)
            gy, gx = torch.meshgrid(ys, xs, indexing="ij")
            x = torch.stack([d, gx.expand(u, h, w), gy.expand(u, h, w)], dim=1)
            f = self.embed(x)
            q = self.to_q(f).flatten(2).transpose(1, 2)  # (U, hw, D)
            k = self.to_k(f).flatten(2)  # (U, D, hw)
            logits = (q @ k) / math.sqrt(self.config.qk_dim)
        return torch.softmax(logits, dim=-1)

    @staticmethod
    def aggregate(attn: torch.Tensor, x: torch.Tensor, group: torch.Tensor, rank: torch.Tensor, max_rank: int) -> torch.Tensor:
        """``A_{group[e]} x_e`` for every edge, one batched matmul per call (no loop over edges).

        Edges are packed per source frame into a zero-padded ``(U, max_rank, C, hw)`` block.

        Args:
            attn: ``(U, hw, hw)`` attention of the source frames.
            x: ``(E, C, h, w)`` per-edge features.
            group: ``(E,)`` source index of each edge in ``[0, U)``.
            rank: ``(E,)`` position of the edge among the edges of its source (distinct per source).
            max_rank: number of slots per source (``> rank.max()``).
        Returns:
            ``(E, C, h, w)``.
        """
        e, c, h, w = x.shape
        u = attn.shape[0]
        packed = x.new_zeros(u, max_rank, c, h * w)
        packed = packed.index_put((group, rank), x.reshape(e, c, h * w))
        out = packed.reshape(u, max_rank * c, h * w) @ attn.transpose(1, 2)  # (A X^T)^T per frame
        return out.reshape(u, max_rank, c, h * w)[group, rank].reshape(e, c, h, w)

    def activate_context(self, attn: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        """``C_S = C + alpha_c A C`` for per-frame contexts ``ctx (U, C, h, w)`` -> ``(U, C, h, w)``."""
        u, c, h, w = ctx.shape
        ac = (ctx.reshape(u, c, h * w) @ attn.transpose(1, 2)).reshape(u, c, h, w)
        return ctx + self.alpha_c * ac

    def frames_per_chunk(self, hw: int, itemsize: int = 4) -> int:
        """How many ``hw x hw`` attention matrices fit the ``max_attention_mb`` budget (>= 1)."""
        per_frame = 2 * hw * hw * itemsize  # logits and softmax
        return max(1, int(self.config.max_attention_mb * 2**20 // per_frame))

    def forward(self, disps: torch.Tensor, ctx: torch.Tensor, feat: torch.Tensor, group: torch.Tensor,
                rank: torch.Tensor, counts: torch.Tensor):
        """Activate the context and motion features of all edges.

        Edges must be sorted by source (``group`` non-decreasing), as ``STVONet.update`` does.

        Args:
            disps: ``(U, h, w)`` inverse depth of the source frames.
            ctx: ``(U, C, h, w)`` context of the source frames.
            feat: ``(E, C', h, w)`` motion features.
            group: ``(E,)`` source index of each edge; rank: ``(E,)`` position within its source.
            counts: ``(U,)`` edges per source.
        Returns:
            ``C_S (U, C, h, w)``, ``F_ST (E, C', h, w)``.
        """
        u = disps.shape[0]
        hw = disps.shape[1] * disps.shape[2]
        step = self.frames_per_chunk(hw, feat.element_size())
        if step >= u:  # the usual case: one batched pass over all frames
            attn = self.attention(disps)
            return self.activate_context(attn, ctx), self.activate_motion(attn, feat, group, rank, int(counts.max()))
        ends = torch.cumsum(counts, 0).tolist()
        ctx_out, feat_out = [], []
        for u0 in range(0, u, step):  # memory chunks over frames
            u1 = min(u, u0 + step)
            e0, e1 = (ends[u0 - 1] if u0 else 0), ends[u1 - 1]
            attn = self.attention(disps[u0:u1])
            ctx_out.append(self.activate_context(attn, ctx[u0:u1]))
            feat_out.append(self.activate_motion(attn, feat[e0:e1], group[e0:e1] - u0, rank[e0:e1], int(counts[u0:u1].max())))
        return torch.cat(ctx_out), torch.cat(feat_out)

    def activate_motion(self, attn: torch.Tensor, feat: torch.Tensor, group: torch.Tensor, rank: torch.Tensor,
                        max_rank: int) -> torch.Tensor:
        """``F_ST = F + alpha_f A F`` for per-edge motion features ``feat (E, C, h, w)``."""
        return feat + self.alpha_f * self.aggregate(attn, feat, group, rank, max_rank)


def depth_to_sam_disp(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """External metric depth maps to SAM inverse depth at feature resolution.

    Invalid depths (``<= MIN_DEPTH_M``, NaN, inf) count as inverse depth 0; the inverse depth is
    area-averaged down to ``size`` (the SAM normalises scale per frame, so metric or relative depth
    both work).

    Args:
        depth: ``(N, H, W)`` depth in metres (or any positive relative depth).
        size: ``(h, w)`` feature-map size.
    Returns:
        ``(N, h, w)`` inverse depth.
    """
    ok = torch.isfinite(depth) & (depth > MIN_DEPTH_M)
    disp = torch.where(ok, 1.0 / torch.where(ok, depth, torch.ones_like(depth)), torch.zeros_like(depth))
    return F.adaptive_avg_pool2d(disp.unsqueeze(1), size).squeeze(1)
