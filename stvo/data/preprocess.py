"""Preprocessing shared by every reader: undistortion, resize, crop to a multiple of 8, exact intrinsics.

Order of operations (each optional):

1. **Undistort** (when the camera has non-zero distortion and ``undistort=True``) with
   ``cv2.initUndistortRectifyMap(K, dist, None, K, ...)`` + ``cv2.remap``: the output keeps the
   same camera matrix ``K`` (as DROID's demo does with ``cv2.undistort(image, K, dist)``), so the
   intrinsics do not change while the pixels do. Depth maps are remapped with nearest neighbour.
2. **Resize** to ``(W, H)`` or to a target pixel area (DROID's rule: ``h1 = int(h0 * sqrt(area /
   (h0 w0)))``, same for ``w1``) with ``cv2.INTER_AREA``; the intrinsics follow cv2.resize's pixel
   mapping exactly: ``fx -> sx fx``, ``cx -> sx (cx + 0.5) - 0.5`` (OpenCV pixel centres).
   **Auto** (:class:`AutoResize`, ``--resize auto``): a frame above a pixel budget (default
   :data:`DROID_PIXEL_BUDGET`) is resized to the largest size under the budget with the same
   aspect ratio and each side a multiple of ``crop_multiple`` (so nothing is cropped); a frame at
   or under the budget keeps its size (never upscaled). The two sides' scales differ by less than
   one ``crop_multiple`` step; the intrinsics follow each side's scale exactly.
3. **Crop** the bottom / right remainder so that H and W are multiples of ``crop_multiple``
   (DROID: ``image[:h1 - h1 % 8, :w1 - w1 % 8]``); the crop keeps the top-left corner, so the
   intrinsics do not change.

Grayscale input is promoted to 3 channels (:func:`to_bgr`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from stvo.errors import InputError
from stvo.geom.pinhole import camera_matrix
from stvo.geom.projective import scale_intrinsics  # exact for cv2.resize: cx -> s (cx + 0.5) - 0.5

DEFAULT_CROP_MULTIPLE = 8  # DROID: feature maps at 1/8 resolution need H, W divisible by 8
# DROID-SLAM's working size: its demo.py resizes every input to about 384 x 512 = 196,608 pixels
# (``h1 = int(h0 * sqrt(384 * 512 / (h0 * w0)))``), the size its flow thresholds were set for.
DROID_PIXEL_BUDGET = 384 * 512
# Spelling of the automatic working size on the command line and in run.json ("auto -> WxH").
AUTO_RESIZE = "auto"
NATIVE_RESIZE = "native"


@dataclass(frozen=True)
class AutoResize:
    """The automatic working size: at most ``budget`` pixels, the aspect ratio kept, each side a
    multiple of ``multiple``; frames within the budget keep their size (module docstring)."""

    budget: int = DROID_PIXEL_BUDGET
    multiple: int = DEFAULT_CROP_MULTIPLE

    def size_for(self, size_wh: tuple[int, int]) -> tuple[int, int] | None:
        """``(W, H)`` to resize a ``size_wh`` frame to, or None to keep it (within the budget)."""
        w0, h0 = int(size_wh[0]), int(size_wh[1])
        if w0 * h0 <= self.budget:
            return None
        f = math.sqrt(self.budget / (w0 * h0))
        m = max(int(self.multiple), 1)
        return max(m, int(w0 * f) // m * m), max(m, int(h0 * f) // m * m)


def describe_resize(resize, native_wh: tuple[int, int], working_wh: tuple[int, int]) -> str:
    """The ``run.json`` / terminal spelling of a resize that :func:`parse_resize` reads back to the
    same frames: ``"auto -> 584x328"``, ``"auto -> native 640x480"``, ``"native"`` or as given."""
    if isinstance(resize, AutoResize):
        w, h = working_wh
        resized = resize.size_for(native_wh)
        return f"{AUTO_RESIZE} -> {w}x{h}" if resized is not None else f"{AUTO_RESIZE} -> {NATIVE_RESIZE} {w}x{h}"
    if resize is None:
        return NATIVE_RESIZE
    return f"{resize[0]}x{resize[1]}" if isinstance(resize, tuple) else str(resize)


@dataclass
class PreprocessConfig:
    """What to do to every frame.

    Attributes:
        resize: ``None`` (keep), ``(W, H)`` target size, an ``int`` target area in pixels (DROID
            uses 384 * 512; the aspect ratio is kept), or :class:`AutoResize` (a pixel budget).
        crop_multiple: crop H and W down to multiples of this (1 or 0 disables).
        undistort: undistort when the camera has distortion coefficients.
    """

    resize: tuple[int, int] | int | None = None
    crop_multiple: int = DEFAULT_CROP_MULTIPLE
    undistort: bool = True


def to_bgr(image: np.ndarray) -> np.ndarray:
    """Promote grayscale ``(H, W)`` / ``(H, W, 1)`` to ``(H, W, 3)`` and drop alpha; returns uint8."""
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.ndim == 3 and image.shape[2] == 1:
        image = cv2.cvtColor(image[..., 0], cv2.COLOR_GRAY2BGR)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if image.dtype != np.uint8:
        if image.dtype == np.uint16:
            image = (image >> 8).astype(np.uint8)
        else:
            image = np.clip(image, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(image)


def target_size(size_wh: tuple[int, int], resize: tuple[int, int] | int | None) -> tuple[int, int]:
    """Size ``(W, H)`` after the resize step (before cropping)."""
    w0, h0 = size_wh
    if isinstance(resize, AutoResize):
        resize = resize.size_for(size_wh)
    if resize is None:
        return w0, h0
    if isinstance(resize, (int, np.integer)):
        if resize <= 0:
            raise InputError(f"resize area must be positive, got {resize}")
        f = math.sqrt(float(resize) / (h0 * w0))
        return max(1, int(w0 * f)), max(1, int(h0 * f))
    w1, h1 = (int(v) for v in resize)
    if w1 <= 0 or h1 <= 0:
        raise InputError(f"resize size must be positive, got {resize}")
    return w1, h1


class Preprocessor:
    """Undistort / resize / crop frames of one camera, with the matching intrinsics.

    Args:
        size_wh: native image size ``(W, H)``.
        intrinsics: native ``(4,)`` ``fx fy cx cy``.
        distortion: ``(k,)`` OpenCV radtan coefficients ``k1 k2 p1 p2 [k3]`` (empty or zeros: none).
        config: :class:`PreprocessConfig`.

    Attributes:
        intrinsics: ``(4,)`` intrinsics of the output frames.
        out_size: output ``(W, H)``.
        undistorts: whether the undistortion step runs.
    """

    def __init__(self, size_wh: tuple[int, int], intrinsics: np.ndarray, distortion: np.ndarray | None,
                 config: PreprocessConfig | None = None) -> None:
        self.config = config or PreprocessConfig()
        self.in_size = (int(size_wh[0]), int(size_wh[1]))
        self.native_intrinsics = np.asarray(intrinsics, dtype=np.float64).reshape(4)
        self.distortion = np.zeros(0) if distortion is None else np.asarray(distortion, dtype=np.float64).reshape(-1)
        self.undistorts = bool(self.config.undistort and self.distortion.size and np.any(self.distortion != 0))
        self._maps = None
        if self.undistorts:
            K = camera_matrix(self.native_intrinsics)
            self._maps = cv2.initUndistortRectifyMap(K, self.distortion, None, K, self.in_size, cv2.CV_32FC1)
        self.resized_size = target_size(self.in_size, self.config.resize)
        w1, h1 = self.resized_size
        self.scale = (w1 / self.in_size[0], h1 / self.in_size[1])
        m = int(self.config.crop_multiple or 1)
        self.out_size = (w1 - w1 % m, h1 - h1 % m) if m > 1 else (w1, h1)
        if self.out_size[0] <= 0 or self.out_size[1] <= 0:
            raise InputError(f"image of {w1}x{h1} pixels is too small to crop to a multiple of {m}")
        self.intrinsics = np.asarray(scale_intrinsics(self.native_intrinsics, *self.scale), np.float64)

    def _check(self, a: np.ndarray, what: str) -> None:
        if (a.shape[1], a.shape[0]) != self.in_size:
            raise InputError(
                f"{what} has size {a.shape[1]}x{a.shape[0]}, expected {self.in_size[0]}x{self.in_size[1]} "
                "(all frames of a sequence must have the same size)"
            )

    def image(self, image: np.ndarray) -> np.ndarray:
        """``(H0, W0[, C])`` native image -> ``(H, W, 3)`` uint8 BGR output image."""
        image = to_bgr(image)
        self._check(image, "image")
        if self._maps is not None:
            image = cv2.remap(image, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        if self.resized_size != self.in_size:
            image = cv2.resize(image, self.resized_size, interpolation=cv2.INTER_AREA)
        w, h = self.out_size
        return np.ascontiguousarray(image[:h, :w])

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """``(H0, W0)`` metric depth -> ``(H, W)`` float32, nearest-neighbour resampled (0 = invalid)."""
        depth = np.asarray(depth, dtype=np.float32)
        if depth.ndim == 3:
            depth = depth[..., 0]
        self._check(depth, "depth map")
        if self._maps is not None:
            depth = cv2.remap(depth, self._maps[0], self._maps[1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        if self.resized_size != self.in_size:
            depth = cv2.resize(depth, self.resized_size, interpolation=cv2.INTER_NEAREST_EXACT)
        w, h = self.out_size
        return np.ascontiguousarray(depth[:h, :w])


def parse_resize(text) -> tuple[int, int] | int | None:
    """The project's one resize parser (command line and ``run.json``).

    ``"WxH"`` or ``[W, H]`` -> ``(W, H)``, ``"N"`` or ``N`` -> area ``N``, ``None`` / empty /
    ``"native"`` -> None, ``"auto"`` -> :class:`AutoResize` (DROID's pixel budget); what
    :func:`describe_resize` wrote reads back as the size it chose: ``"auto -> WxH"`` -> ``(W, H)``,
    ``"auto -> native WxH"`` -> None.

    Raises:
        InputError: anything else (non-positive sizes included).
    """
    if text is None or str(text).strip() == "":
        return None
    if isinstance(text, (list, tuple)) and len(text) == 2:
        text = f"{text[0]}x{text[1]}"
    if isinstance(text, AutoResize):
        return text
    t = str(text).strip().lower()
    if t == AUTO_RESIZE:
        return AutoResize()
    if t.startswith(AUTO_RESIZE) and "->" in t:  # run.json's record of an automatic size
        t = t.split("->", 1)[1].strip()
    if t.startswith(NATIVE_RESIZE):
        return None
    try:
        if "x" in t:
            w, h = (int(v) for v in t.split("x"))
            return target_size((w, h), (w, h))
        return int(t) if int(t) > 0 else target_size((1, 1), int(t))
    except ValueError:
        raise InputError(f"resize must be 'WxH' (e.g. 512x384), a pixel area (e.g. 196608), 'auto' or 'native', "
                         f"got {text!r}")
