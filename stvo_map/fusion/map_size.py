"""The resolution of multi-view stereo and fusion: its own pixel budget, below the VO's.

``stvo-map fuse --mvs-size`` (and ``all``): the keyframes (images, inverse depth, confidence,
intrinsics) are resized to at most :data:`MVS_PIXEL_BUDGET` pixels before the plane sweep, the
consistency filter and the TSDF, with the aspect ratio kept and each side a multiple of 8
(:class:`stvo.data.preprocess.AutoResize`); keyframes within the budget keep their size.

Why 320x240: the MVS settings were chosen for keyframes of that size (stvo_map.mvs.config: 7 x 7
ZNCC windows, "320x240 keyframes are half of [COLMAP's full-resolution window] or less"; the
TartanAir and synthetic measurements of docs/experiments.md are at 320x240), and the TSDF's voxel follows
the median depth, not the pixel count, so more pixels per keyframe add time and memory (a full
1080x1920 phone frame is 27 times as many pixels: 19-28 s of plane sweep per keyframe and 7 GB
resident memory in fusion, measured) without a finer surface.

Resampling: images by area averaging (``cv2.INTER_AREA``), inverse depth and confidence by the
nearest sample (``cv2.INTER_NEAREST_EXACT``: no depth is averaged across an occlusion edge into a
flying pixel), intrinsics exactly as cv2.resize maps pixels (``cx -> s (cx + 0.5) - 0.5``).
"""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from stvo.data.preprocess import AUTO_RESIZE, NATIVE_RESIZE, AutoResize
from stvo.errors import InputError
from stvo.geom.projective import FEATURE_DOWNSAMPLE, scale_intrinsics
from stvo.vo.keyframe_set import KeyframeSet

# Pixel budget of MVS and fusion: 320 x 240, the keyframe size the MVS settings were chosen for
# (module docstring).
MVS_PIXEL_BUDGET = 320 * 240
# Smallest budget accepted: 4 x 4 cells of the 1/8 feature grid a side (as --resize's floor, 32 px).
MIN_MVS_PIXELS = 32 * 32


def parse_mvs_size(text) -> int | None:
    """``--mvs-size``: ``"auto"`` -> :data:`MVS_PIXEL_BUDGET`, ``"WxH"`` -> the budget ``W * H``
    (the keyframes' aspect ratio is kept), ``"N"`` -> ``N`` pixels, ``"native"`` -> None (the
    keyframes' own size); raises :class:`InputError` otherwise."""
    t = AUTO_RESIZE if text is None else str(text).strip().lower()
    if t == AUTO_RESIZE:
        return MVS_PIXEL_BUDGET
    if t == NATIVE_RESIZE:
        return None
    try:
        n = int(np.prod([int(v) for v in t.split("x")])) if "x" in t else int(t)
    except ValueError:
        raise InputError(f"--mvs-size must be auto, native, WxH or a pixel count, got {text!r}") from None
    if n < MIN_MVS_PIXELS or ("x" in t and len(t.split("x")) != 2):
        raise InputError(f"--mvs-size: {text!r} is too small or malformed (at least {MIN_MVS_PIXELS} pixels)")
    return n


def map_size(image_hw: tuple[int, int], budget: int | None) -> tuple[int, int] | None:
    """``(W, H)`` for keyframes of ``image_hw = (H, W)`` under ``budget`` pixels, or None to keep them."""
    if budget is None:
        return None
    H, W = image_hw
    return AutoResize(int(budget)).size_for((W, H))


def resize_keyframes(kfs: KeyframeSet, size_wh: tuple[int, int]) -> KeyframeSet:
    """A copy of ``kfs`` at ``size_wh = (W, H)`` (each a multiple of 8): images ``(K, H, W, 3)``,
    ``disps_up`` / ``confidence`` ``(K, H, W)``, ``disps`` ``(K, H/8, W/8)``, intrinsics scaled
    (module docstring); poses, timestamps and indices as they are."""
    w, h = int(size_wh[0]), int(size_wh[1])
    H0, W0 = kfs.image_size
    f = FEATURE_DOWNSAMPLE

    def each(a: np.ndarray, wh: tuple[int, int], interp: int) -> np.ndarray:
        return np.stack([cv2.resize(x, wh, interpolation=interp) for x in a])

    nearest = cv2.INTER_NEAREST_EXACT
    K = np.stack([scale_intrinsics(k, w / W0, h / H0) for k in kfs.intrinsics]).astype(np.float64)
    return replace(kfs, images=each(kfs.images, (w, h), cv2.INTER_AREA), disps_up=each(kfs.disps_up, (w, h), nearest),
                   confidence=each(kfs.confidence, (w, h), nearest), intrinsics=K,
                   disps=each(kfs.disps, (max(1, w // f), max(1, h // f)), nearest))
