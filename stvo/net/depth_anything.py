"""Depth Anything V2: monocular relative inverse depth (DINOv2 encoder + DPT head).

A re-implementation that loads the official checkpoints ``depth_anything_v2_vit{s,b,l}.pth`` (the
Depth Anything V2 release, github.com/DepthAnything/Depth-Anything-V2; plain state dicts) with their
key names unchanged, and reproduces the official preprocessing (``image2tensor``) and
``infer_image``. Nothing is downloaded: the user passes the weights file.

Output: relative inverse depth (affine-invariant disparity: ``a / depth + b`` with unknown
``a > 0``, ``b``), non-negative, at the image resolution. Uses in this project: the SAM's external
depth (:func:`sam_disp_from_inverse_depth`) and the maps' monocular prior
(``stvo_map.fusion.depth_prior``). Facts (preprocessing, key names, sizes): ``docs/depth_anything.md``.

Example:
    >>> est = DepthAnything.from_checkpoint("depth_anything_v2_vits.pth", encoder="vits", device="cpu",
    ...                                     input_size=392)
    >>> inv_depth = est.infer(images_bgr)  # (N, H, W) float32
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stvo.errors import InputError
from stvo.net.dinov2 import PATCH_SIZE, PRETRAIN_IMAGE_SIZE, VIT_CONFIGS, DinoVisionTransformer
from stvo.net.dpt_head import DPTHead

ENCODERS = tuple(VIT_CONFIGS)  # "vits", "vitb", "vitl"
# Depth Anything V2 model_configs: DPT features and per-level channels of each encoder.
HEAD_CONFIGS = {
    "vits": (64, (48, 96, 192, 384)),
    "vitb": (128, (96, 192, 384, 768)),
    "vitl": (256, (256, 512, 1024, 1024)),
}
# Depth Anything V2 intermediate_layer_idx: the ViT blocks whose tokens feed the DPT head.
LAYER_INDICES = {"vits": (2, 5, 8, 11), "vitb": (2, 5, 8, 11), "vitl": (4, 11, 17, 23)}
WEIGHTS_FILES = {e: f"depth_anything_v2_{e}.pth" for e in ENCODERS}  # official release file names
WEIGHTS_SOURCE = "the Depth Anything V2 release (github.com/DepthAnything/Depth-Anything-V2)"
ENCODER_NAMES = {"vits": "ViT-S (Small)", "vitb": "ViT-B (Base)", "vitl": "ViT-L (Large)"}

DEFAULT_INPUT_SIZE = PRETRAIN_IMAGE_SIZE  # Depth Anything V2 infer_image default: 518
IMAGENET_MEAN = (0.485, 0.456, 0.406)  # Depth Anything V2 NormalizeImage (RGB, after / 255)
IMAGENET_STD = (0.229, 0.224, 0.225)
PIXEL_MAX = 255.0
# Images per forward pass: bounds memory (the DPT head's full-resolution 64-channel maps dominate;
# see scripts/bench_dav2.py for measured peaks per input size).
DEFAULT_BATCH = 4


# ----------------------------------------------------------------------------------------------
# preprocessing (Depth Anything V2 image2tensor)
# ----------------------------------------------------------------------------------------------
def _multiple_of(x: float, multiple: int, min_val: int) -> int:
    """Depth Anything V2 ``Resize.constrain_to_multiple_of`` (round to the nearest multiple, half to
    even as numpy; the next multiple up when that falls below ``min_val``)."""
    y = int(np.round(x / multiple) * multiple)
    if y < min_val:
        y = int(math.ceil(x / multiple) * multiple)
    return y


def input_shape(image_hw: tuple[int, int], input_size: int = DEFAULT_INPUT_SIZE) -> tuple[int, int]:
    """Network input ``(h, w)`` for an image of ``image_hw``: one scale ``max(size / H, size / W)``
    ("lower_bound": the shorter side becomes ``input_size``), each side a multiple of 14."""
    H, W = image_hw
    s = max(input_size / H, input_size / W)
    return _multiple_of(s * H, PATCH_SIZE, input_size), _multiple_of(s * W, PATCH_SIZE, input_size)


def preprocess(image_bgr: np.ndarray, input_size: int = DEFAULT_INPUT_SIZE) -> np.ndarray:
    """One BGR uint8 image ``(H, W, 3)`` -> the model input ``(3, h, w)`` float32.

    As Depth Anything V2: BGR -> RGB, / 255 (float64), bicubic resize (``cv2.INTER_CUBIC``) to
    :func:`input_shape`, ImageNet mean / std, float32.
    """
    if image_bgr.ndim == 2:
        image_bgr = cv2.cvtColor(image_bgr, cv2.COLOR_GRAY2BGR)
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
        raise InputError(f"Depth Anything V2 needs (H, W, 3) BGR images, got shape {image_bgr.shape}")
    rgb = cv2.cvtColor(np.ascontiguousarray(image_bgr), cv2.COLOR_BGR2RGB) / PIXEL_MAX
    h, w = input_shape(rgb.shape[:2], input_size)
    rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_CUBIC)
    rgb = (rgb - np.asarray(IMAGENET_MEAN)) / np.asarray(IMAGENET_STD)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1)).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# the model
# ----------------------------------------------------------------------------------------------
class DepthAnythingV2(nn.Module):
    """Depth Anything V2 (``pretrained.*`` = DINOv2, ``depth_head.*`` = DPT head).

    Args:
        encoder: ``"vits"``, ``"vitb"`` or ``"vitl"``.
    """

    def __init__(self, encoder: str = "vits"):
        super().__init__()
        if encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, got '{encoder}'")
        self.encoder = encoder
        vit = VIT_CONFIGS[encoder]
        features, out_channels = HEAD_CONFIGS[encoder]
        self.layer_indices = LAYER_INDICES[encoder]
        self.pretrained = DinoVisionTransformer(vit)
        self.depth_head = DPTHead(vit.embed_dim, features, out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised images ``(B, 3, h, w)`` (multiples of 14) -> relative inverse depth ``(B, h, w)``."""
        ph, pw = x.shape[-2] // PATCH_SIZE, x.shape[-1] // PATCH_SIZE
        feats = self.pretrained.get_intermediate_layers(x, self.layer_indices)
        depth = self.depth_head([f[0] for f in feats], ph, pw)
        return F.relu(depth).squeeze(1)


# ----------------------------------------------------------------------------------------------
# weights
# ----------------------------------------------------------------------------------------------
def encoder_of_state_dict(sd: dict) -> str | None:
    """Which encoder a Depth Anything V2 state dict belongs to (by its embedding size and depth),
    or None when it is not one."""
    pos = sd.get("pretrained.pos_embed")
    if not isinstance(pos, torch.Tensor) or pos.dim() != 3:
        return None
    depth = len({k.split(".")[2] for k in sd if k.startswith("pretrained.blocks.")})
    for name, cfg in VIT_CONFIGS.items():
        if pos.shape[-1] == cfg.embed_dim and depth == cfg.depth:
            return name
    return None


def _expected(encoder: str) -> str:
    return f"expected the official {WEIGHTS_FILES[encoder]} ({ENCODER_NAMES[encoder]}) from {WEIGHTS_SOURCE}"


def read_state_dict(path: str | os.PathLike, encoder: str = "vits") -> dict[str, torch.Tensor]:
    """Read and check an official Depth Anything V2 checkpoint.

    Raises:
        InputError: missing file, not a state dict, another model size than ``encoder``, or keys /
            shapes that differ from the official ones; the message names the file expected.
    """
    if encoder not in ENCODERS:
        raise InputError(f"unknown Depth Anything V2 encoder '{encoder}' (choose from {', '.join(ENCODERS)})")
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(f"Depth Anything V2 weights not found: {path} ({_expected(encoder)}; nothing is downloaded)")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # not a torch file, or a pickle of something else than tensors
        raise InputError(f"{path} is not a PyTorch state dict ({type(e).__name__}); {_expected(encoder)}") from None
    if not isinstance(sd, dict) or not sd or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise InputError(f"{path} is not a state dict of tensors; {_expected(encoder)}")
    found = encoder_of_state_dict(sd)
    if found is None:
        raise InputError(f"{path} is not a Depth Anything V2 checkpoint (no DINOv2 'pretrained.*' weights); "
                         f"{_expected(encoder)}")
    if found != encoder:
        raise InputError(f"{path} is a Depth Anything V2 {ENCODER_NAMES[found]} checkpoint but --depth-encoder is "
                         f"{encoder}: {_expected(encoder)}, or pass --depth-encoder {found}")
    ref = DepthAnythingV2(encoder).state_dict()
    missing = sorted(set(ref) - set(sd))
    unexpected = sorted(set(sd) - set(ref))
    wrong = sorted(k for k in set(ref) & set(sd) if tuple(ref[k].shape) != tuple(sd[k].shape))
    if missing or unexpected or wrong:
        parts = [f"{n} {name} (e.g. {keys[0]})" for name, keys, n in
                 (("missing", missing, len(missing)), ("unexpected", unexpected, len(unexpected)),
                  ("with another shape", wrong, len(wrong))) if keys]
        raise InputError(f"{path} does not match the Depth Anything V2 {encoder} layout: keys " + ", ".join(parts)
                         + f"; {_expected(encoder)}")
    return sd


# ----------------------------------------------------------------------------------------------
# inference
# ----------------------------------------------------------------------------------------------
@dataclass
class DepthAnythingConfig:
    """Inference settings."""

    encoder: str = "vits"  # paper default: Depth Anything V2 Small
    input_size: int = DEFAULT_INPUT_SIZE  # shorter side of the network input (Depth Anything V2: 518)
    batch_size: int = DEFAULT_BATCH  # images per forward pass (memory bound)


class DepthAnything:
    """A loaded Depth Anything V2 model that maps BGR images to relative inverse depth.

    Args:
        model: :class:`DepthAnythingV2` with weights.
        device: torch device.
        config: :class:`DepthAnythingConfig`.
    """

    def __init__(self, model: DepthAnythingV2, device: torch.device | str = "cpu",
                 config: DepthAnythingConfig | None = None):
        self.config = config or DepthAnythingConfig(encoder=model.encoder)
        if self.config.input_size < PATCH_SIZE:
            raise InputError(f"Depth Anything V2 input size must be at least {PATCH_SIZE}, got {self.config.input_size}")
        if self.config.batch_size < 1:
            raise InputError(f"Depth Anything V2 batch size must be >= 1, got {self.config.batch_size}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, encoder: str = "vits", device: torch.device | str = "cpu",
                        input_size: int = DEFAULT_INPUT_SIZE, batch_size: int = DEFAULT_BATCH) -> "DepthAnything":
        """Load an official checkpoint (checked by :func:`read_state_dict`)."""
        sd = read_state_dict(path, encoder)
        model = DepthAnythingV2(encoder)
        model.load_state_dict(sd, strict=True)
        return cls(model, device, DepthAnythingConfig(encoder, input_size, batch_size))

    @torch.no_grad()
    def infer(self, images_bgr, progress: bool = False) -> np.ndarray:
        """Relative inverse depth of images of one size, as Depth Anything V2 ``infer_image``.

        Args:
            images_bgr: ``(N, H, W, 3)`` uint8 BGR (array or sequence of arrays).
            progress: tqdm bar over chunks.
        Returns:
            ``(N, H, W)`` float32, non-negative; the network output bilinearly resized
            (``align_corners=True``) to the image size.
        """
        from tqdm import tqdm

        n = len(images_bgr)
        if n == 0:
            return np.zeros((0, 0, 0), np.float32)
        H, W = images_bgr[0].shape[:2]
        out = np.empty((n, H, W), np.float32)
        b = self.config.batch_size
        for s in tqdm(range(0, n, b), desc="Depth Anything V2", unit="chunk", disable=not progress, leave=False):
            chunk = images_bgr[s:s + b]
            if any(im.shape[:2] != (H, W) for im in chunk):
                raise InputError("Depth Anything V2: all images of one call must have the same size")
            x = torch.from_numpy(np.stack([preprocess(im, self.config.input_size) for im in chunk])).to(self.device)
            d = self.model(x)
            d = F.interpolate(d[:, None], (H, W), mode="bilinear", align_corners=True)[:, 0]
            out[s:s + len(chunk)] = d.float().cpu().numpy()
        return out


def sam_disp_from_inverse_depth(inv_depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Relative inverse depth at image resolution -> the SAM's per-frame input at feature resolution.

    Area average down to ``size`` (as :func:`stvo.net.sam.depth_to_sam_disp` does for the inverse
    of metric depth), then division by the per-frame mean (:meth:`SpatialActivation.normalise`,
    which the SAM applies itself; stored normalised so that frames are comparable).

    Args:
        inv_depth: ``(N, H, W)`` non-negative relative inverse depth.
        size: ``(h, w)`` feature-map size.
    Returns:
        ``(N, h, w)``.
    """
    from stvo.net.sam import SpatialActivation

    d = torch.nan_to_num(inv_depth.float(), nan=0.0, posinf=0.0, neginf=0.0).clamp(min=0.0)
    return SpatialActivation.normalise(F.adaptive_avg_pool2d(d.unsqueeze(1), size).squeeze(1))
