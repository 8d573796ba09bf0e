"""Input checks of both frontends: the camera intrinsics and each frame's image (size, type)."""
from __future__ import annotations

import numpy as np

from stvo.errors import InputError
from stvo.geom.projective import FEATURE_DOWNSAMPLE


def check_intrinsics(K) -> np.ndarray:
    """``K`` as a (4,) float64 ``fx fy cx cy``; raises :class:`InputError` unless finite with fx, fy > 0."""
    K = np.asarray(K, dtype=np.float64).reshape(-1)
    if K.shape != (4,) or not np.isfinite(K).all() or K[0] <= 0 or K[1] <= 0:
        raise InputError(f"intrinsics must be 4 finite numbers fx fy cx cy with fx, fy > 0, got {K.tolist()}")
    return K


def check_frame(image: np.ndarray, size: tuple[int, int] | None, index: int) -> tuple[np.ndarray, tuple[int, int]]:
    """Check frame ``index``: (H, W, 3) uint8, H and W multiples of 8 and >= 32, the size of the
    earlier frames (``size`` = ``(H, W)`` or None for the first). Returns the contiguous image and
    ``(H, W)``; raises :class:`InputError`."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(f"frames must be (H, W, 3) uint8 BGR images, got {image.shape} {image.dtype}")
    H, W = image.shape[:2]
    f = FEATURE_DOWNSAMPLE
    if H % f or W % f or H < 4 * f or W < 4 * f:
        raise InputError(f"frame size {W}x{H}: width and height must be multiples of {f} and >= {4 * f} "
                         "(crop or resize the input)")
    if size is not None and size != (H, W):
        raise InputError(f"frame {index} is {W}x{H}, earlier frames were {size[1]}x{size[0]}")
    return np.ascontiguousarray(image), (H, W)
