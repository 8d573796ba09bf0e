"""Feature and context encoders (DROID-SLAM's ``BasicEncoder``), output at 1/8 resolution.

Parameter names follow DROID (``conv1``, ``layer1.0.conv1``, ``layer2.0.downsample.0``, ``conv2``)
so that ``droid.pth`` loads without renaming. Only instance norm (no affine parameters) and "no
norm" are needed by DROID-VO: the feature net ``fnet`` uses instance norm, the context net ``cnet``
none.

Example:
    >>> enc = BasicEncoder(output_dim=128, norm="instance")
    >>> enc(torch.zeros(2, 3, 64, 96)).shape
    torch.Size([2, 128, 8, 12])
"""
from __future__ import annotations

import torch
from torch import nn

STEM_DIM = 32  # DROID: conv7x7 stride 2, 3 -> 32
LAYER_DIMS = (32, 64, 128)  # DROID: residual stages at 1/2, 1/4, 1/8 resolution
LAYER_STRIDES = (1, 2, 2)
STEM_KERNEL = 7


def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "instance":
        return nn.InstanceNorm2d(channels)  # affine=False, no running stats: no parameters (DROID)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm '{kind}' (expected 'instance' or 'none')")


class ResidualBlock(nn.Module):
    """Two 3x3 conv + norm + relu, with a 1x1 conv + norm shortcut when the stride is not 1.

    ``out = relu(x + y)``.

    Args:
        in_planes: input channels.
        planes: output channels.
        norm: ``"instance"`` or ``"none"``.
        stride: stride of the first convolution (1 or 2).
    """

    def __init__(self, in_planes: int, planes: int, norm: str = "instance", stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, kernel_size=3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, padding=1)
        self.relu = nn.ReLU(inplace=True)
        self.norm1 = _norm(norm, planes)
        self.norm2 = _norm(norm, planes)
        self.downsample: nn.Module | None = None
        if stride != 1:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_planes, planes, kernel_size=1, stride=stride), _norm(norm, planes)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, C_in, H, W) -> (B, C_out, H / stride, W / stride)``."""
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


class BasicEncoder(nn.Module):
    """DROID's image encoder: stem, 3 residual stages (2 blocks each), 1x1 output conv.

    Args:
        output_dim: channels of the output (128 for ``fnet``, 256 for ``cnet``).
        norm: ``"instance"`` (``fnet``) or ``"none"`` (``cnet``).
    """

    def __init__(self, output_dim: int = 128, norm: str = "instance") -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, STEM_DIM, kernel_size=STEM_KERNEL, stride=2, padding=STEM_KERNEL // 2)
        self.norm1 = _norm(norm, STEM_DIM)
        self.relu1 = nn.ReLU(inplace=True)
        in_planes = STEM_DIM
        layers = []
        for dim, stride in zip(LAYER_DIMS, LAYER_STRIDES):
            layers.append(nn.Sequential(ResidualBlock(in_planes, dim, norm, stride), ResidualBlock(dim, dim, norm, 1)))
            in_planes = dim
        self.layer1, self.layer2, self.layer3 = layers
        self.conv2 = nn.Conv2d(in_planes, output_dim, kernel_size=1)
        self._init_weights()

    def _init_weights(self) -> None:
        # DROID / RAFT: Kaiming-normal (fan_out, relu) convolution weights, zero biases.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Encode images.

        Args:
            x: ``(B, 3, H, W)`` normalised images, or ``(B, N, 3, H, W)``.
        Returns:
            ``(B, C, H/8, W/8)`` (or ``(B, N, C, H/8, W/8)``).
        """
        lead = x.shape[:-3]
        x = x.reshape(-1, *x.shape[-3:])
        x = self.relu1(self.norm1(self.conv1(x)))
        x = self.layer3(self.layer2(self.layer1(x)))
        x = self.conv2(x)
        return x.reshape(*lead, *x.shape[-3:])
