"""The DPT head of Depth Anything V2 (``depth_head.*`` keys of its checkpoints).

Four ViT feature maps (patch tokens of four blocks, ``(B, hw, D)``) are projected to
``out_channels`` by 1x1 convs, brought to 4x, 2x, 1x and 1/2x the patch grid (transposed convs /
a strided conv), mapped to ``features`` channels (``scratch.layerN_rn``) and fused coarse to fine
by four RefineNet-style blocks (residual conv units, bilinear 2x upsampling with
``align_corners=True``). The output convs give one channel at 14x the patch grid (the input
resolution): relative inverse depth, made non-negative by a ReLU.

Names follow Depth Anything V2's ``dpt.py`` / ``util/blocks.py`` so the checkpoints load unchanged.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stvo.net.dinov2 import PATCH_SIZE

HEAD_FEATURES_2 = 32  # Depth Anything V2: head_features_2 = 32 channels before the last 1x1 conv


class ResidualConvUnit(nn.Module):
    """``x + conv2(relu(conv1(relu(x))))`` (3x3 convs with bias; no batch norm in Depth Anything V2)."""

    def __init__(self, features: int):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1, bias=True)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FeatureFusionBlock(nn.Module):
    """Fuse a coarser path with a skip feature, then upsample (``resConfUnit1/2``, ``out_conv``)."""

    def __init__(self, features: int):
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1, bias=True)
        self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None, size: tuple[int, int] | None = None) -> torch.Tensor:
        """``(B, F, h, w)`` (+ skip of the same size) -> ``(B, F, *size)`` (default: 2x)."""
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        else:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class Scratch(nn.Module):
    """The ``scratch`` module: per-level 3x3 convs to ``features``, fusion blocks, output convs."""

    def __init__(self, out_channels: tuple[int, int, int, int], features: int):
        super().__init__()
        for k, c in enumerate(out_channels, start=1):
            setattr(self, f"layer{k}_rn", nn.Conv2d(c, features, 3, padding=1, bias=False))
        for k in range(1, 5):
            setattr(self, f"refinenet{k}", FeatureFusionBlock(features))
        self.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        self.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, HEAD_FEATURES_2, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(HEAD_FEATURES_2, 1, 1),
            nn.ReLU(),
            nn.Identity(),
        )


class DPTHead(nn.Module):
    """Depth Anything V2's DPT head (without the unused class-token readout).

    Args:
        in_channels: ViT embedding size ``D``.
        features: fusion channels (vits 64, vitb 128, vitl 256).
        out_channels: per-level projection channels (vits ``(48, 96, 192, 384)``).
    """

    def __init__(self, in_channels: int, features: int, out_channels: tuple[int, int, int, int]):
        super().__init__()
        c = out_channels
        self.projects = nn.ModuleList([nn.Conv2d(in_channels, oc, 1) for oc in c])
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(c[0], c[0], kernel_size=4, stride=4),  # 4x the patch grid
            nn.ConvTranspose2d(c[1], c[1], kernel_size=2, stride=2),  # 2x
            nn.Identity(),  # 1x
            nn.Conv2d(c[3], c[3], kernel_size=3, stride=2, padding=1),  # 1/2x
        ])
        self.scratch = Scratch(c, features)

    def forward(self, tokens: list[torch.Tensor], patch_h: int, patch_w: int,
                return_pre_relu: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Relative inverse depth from four token maps.

        Args:
            tokens: four ``(B, patch_h * patch_w, D)`` patch-token maps (shallow to deep).
            patch_h, patch_w: the patch grid.
            return_pre_relu: also return the last conv's output before its ReLU.
        Returns:
            ``(B, 1, 14 patch_h, 14 patch_w)`` (and the pre-ReLU map of the same shape).
        """
        s = self.scratch
        levels = []
        for i, t in enumerate(tokens):
            x = t.permute(0, 2, 1).reshape(t.shape[0], t.shape[-1], patch_h, patch_w)
            levels.append(self.resize_layers[i](self.projects[i](x)))
        l1, l2, l3, l4 = (getattr(s, f"layer{k}_rn")(x) for k, x in enumerate(levels, start=1))
        p4 = s.refinenet4(l4, size=l3.shape[2:])
        p3 = s.refinenet3(p4, l3, size=l2.shape[2:])
        p2 = s.refinenet2(p3, l2, size=l1.shape[2:])
        p1 = s.refinenet1(p2, l1)
        out = s.output_conv1(p1)
        out = F.interpolate(out, (patch_h * PATCH_SIZE, patch_w * PATCH_SIZE), mode="bilinear", align_corners=True)
        oc = s.output_conv2
        pre = oc[2](oc[1](oc[0](out)))
        depth = oc[4](oc[3](pre))
        return (depth, pre) if return_pre_relu else depth
