"""DINOv2 ViT encoder as used by Depth Anything V2 (``pretrained.*`` keys of its checkpoints).

A plain pre-norm Vision Transformer with 14x14 patches, a class token, learned position
embeddings for a 37x37 grid (518 / 14) interpolated bicubically to other grids, and LayerScale on
both residual branches. Module and parameter names follow DINOv2's own code, so the official
Depth Anything V2 state dicts load unchanged (see ``docs/depth_anything.md``).

Shapes: images ``(B, 3, H, W)`` with ``H, W`` multiples of 14; tokens ``(B, 1 + hw, D)`` with
``h = H / 14``, ``w = W / 14``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

PATCH_SIZE = 14  # DINOv2 ViT-*/14
PRETRAIN_IMAGE_SIZE = 518  # DINOv2: position embeddings learned for 518 x 518 (37 x 37 patches)
LAYER_NORM_EPS = 1e-6  # DINOv2: partial(nn.LayerNorm, eps=1e-6)
MLP_RATIO = 4.0  # DINOv2: mlp_ratio=4
# DINOv2 (without registers, as in Depth Anything V2): 0.1 is added to the target grid size before
# computing the bicubic scale factor of the position embeddings ("avoid floating point error").
INTERPOLATE_OFFSET = 0.1


@dataclass(frozen=True)
class ViTConfig:
    """Size of a DINOv2 ViT."""

    embed_dim: int
    depth: int
    num_heads: int


# DINOv2 vit_small / vit_base / vit_large (the ``encoder`` names of Depth Anything V2).
VIT_CONFIGS = {
    "vits": ViTConfig(embed_dim=384, depth=12, num_heads=6),
    "vitb": ViTConfig(embed_dim=768, depth=12, num_heads=12),
    "vitl": ViTConfig(embed_dim=1024, depth=24, num_heads=16),
}


class PatchEmbed(nn.Module):
    """14x14 patches -> tokens: ``(B, 3, H, W) -> (B, hw, D)`` (``proj.*``)."""

    def __init__(self, embed_dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, embed_dim, kernel_size=PATCH_SIZE, stride=PATCH_SIZE)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    """Multi-head self-attention (``qkv.*``, ``proj.*``), scale ``head_dim ** -0.5``."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])  # (B, heads, N, c / heads)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    """``fc1 -> GELU -> fc2``."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    """Per-channel scale ``gamma`` of a residual branch."""

    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))  # DINOv2: init_values=1.0 in Depth Anything V2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Block(nn.Module):
    """Pre-norm transformer block: ``x + ls1(attn(norm1(x)))``, then ``x + ls2(mlp(norm2(x)))``."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.mlp = Mlp(dim, int(dim * MLP_RATIO))
        self.ls2 = LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoVisionTransformer(nn.Module):
    """The DINOv2 ViT (no register tokens), the ``pretrained`` module of Depth Anything V2.

    Args:
        config: :class:`ViTConfig` (see :data:`VIT_CONFIGS`).
    """

    def __init__(self, config: ViTConfig):
        super().__init__()
        d = config.embed_dim
        self.config = config
        grid = PRETRAIN_IMAGE_SIZE // PATCH_SIZE
        self.patch_embed = PatchEmbed(d)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, d))
        self.mask_token = nn.Parameter(torch.zeros(1, d))  # used by DINOv2's training only; kept for the keys
        self.blocks = nn.ModuleList([Block(d, config.num_heads) for _ in range(config.depth)])
        self.norm = nn.LayerNorm(d, eps=LAYER_NORM_EPS)

    def interpolate_pos_encoding(self, n_patches: int, h: int, w: int) -> torch.Tensor:
        """Position embeddings for an ``h x w`` patch grid: ``(1, 1 + h*w, D)``.

        DINOv2's rule: unchanged for the pretraining grid, else a bicubic resize of the 37x37 grid
        with scale factors ``(h + 0.1) / 37``, ``(w + 0.1) / 37`` (given as factors, not as a size,
        which changes the sampling positions slightly), no antialiasing.
        """
        n0 = self.pos_embed.shape[1] - 1
        if n_patches == n0 and h == w:
            return self.pos_embed
        pos = self.pos_embed.float()
        cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
        g = int(math.sqrt(n0))
        d = pos.shape[-1]
        sy = float(h + INTERPOLATE_OFFSET) / math.sqrt(n0)
        sx = float(w + INTERPOLATE_OFFSET) / math.sqrt(n0)
        patch_pos = F.interpolate(patch_pos.reshape(1, g, g, d).permute(0, 3, 1, 2), scale_factor=(sy, sx),
                                  mode="bicubic", antialias=False)
        if tuple(patch_pos.shape[-2:]) != (h, w):  # cannot happen with the 0.1 offset; guard the rule
            raise RuntimeError(f"position embedding resize gave {tuple(patch_pos.shape[-2:])}, expected {(h, w)}")
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, h * w, d)
        return torch.cat([cls_pos, patch_pos], dim=1).to(self.pos_embed.dtype)

    def prepare_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Images ``(B, 3, H, W)`` -> tokens with position embeddings ``(B, 1 + hw, D)``."""
        b, _, H, W = x.shape
        t = self.patch_embed(x)
        t = torch.cat([self.cls_token.expand(b, -1, -1).to(t.dtype), t], dim=1)
        return t + self.interpolate_pos_encoding(t.shape[1] - 1, H // PATCH_SIZE, W // PATCH_SIZE).to(t.dtype)

    def get_intermediate_layers(self, x: torch.Tensor, indices: tuple[int, ...]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Normalised outputs of the blocks ``indices``, as DINOv2's ``get_intermediate_layers(...,
        return_class_token=True, norm=True)``.

        Returns:
            per index ``(patch tokens (B, hw, D), class token (B, D))``, both after the final norm.
        """
        t = self.prepare_tokens(x)
        wanted = set(indices)
        outs = {}
        for i, blk in enumerate(self.blocks[: max(indices) + 1]):
            t = blk(t)
            if i in wanted:
                outs[i] = self.norm(t)
        return [(outs[i][:, 1:], outs[i][:, 0]) for i in indices]
