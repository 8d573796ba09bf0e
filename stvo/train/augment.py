"""DROID's training augmentation on a clip: colour jitter, random grayscale, random scale + crop.

All randomness comes from the ``numpy.random.Generator`` passed in (one per training step), so a
step's clip is a pure function of the run's seed and the step number.

* Colour (per clip, the same for every frame, as torchvision's ``ColorJitter`` on the stacked
  clip): brightness, contrast and saturation factors in ``[1 - j, 1 + j]``, hue shift in
  ``[-h, h]`` of a turn (DROID: ``j = 0.25``, ``h = 0.4 / pi``), applied in a random order; then
  grayscale with probability 0.1.
* Geometry: rescale by ``s = s_min * 2 ** U(0, scale_aug)`` where ``s_min`` is the smallest
  scale that covers the crop, then a random crop; intrinsics follow exactly
  (:func:`stvo.geom.projective.scale_intrinsics`, ``cx -> s (cx + 0.5) - 0.5``), depth is resized
  with nearest-neighbour sampling (no mixed depths at edges).
"""
from __future__ import annotations

import cv2
import numpy as np

from stvo.geom.projective import crop_intrinsics, scale_intrinsics

LUMA = np.array([0.114, 0.587, 0.299], dtype=np.float32)  # ITU-R 601 grey weights in BGR order


def _gray(x: np.ndarray) -> np.ndarray:
    return (x @ LUMA)[..., None]


def _hue_shift(x: np.ndarray, turn: float) -> np.ndarray:
    """Rotate the chroma of BGR ``x`` by ``turn`` of a full turn (YIQ rotation about the grey axis)."""
    rgb = x[..., ::-1]
    m = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], np.float32)
    yiq = rgb @ m.T
    a = 2.0 * np.pi * turn
    c, s = np.cos(a), np.sin(a)
    i, q = yiq[..., 1].copy(), yiq[..., 2].copy()
    yiq[..., 1], yiq[..., 2] = c * i - s * q, s * i + c * q
    out = yiq @ np.linalg.inv(m).T.astype(np.float32)
    return np.ascontiguousarray(out[..., ::-1])


def color_jitter(images: np.ndarray, rng: np.random.Generator, jitter: float, hue: float,
                 grayscale_prob: float) -> np.ndarray:
    """Colour-jitter a clip ``(N, H, W, 3)`` uint8 BGR -> float32 BGR 0..255."""
    x = images.astype(np.float32)
    ops = rng.permutation(4)
    b, c, s = (rng.uniform(1 - jitter, 1 + jitter) for _ in range(3))
    h = rng.uniform(-hue, hue)
    for op in ops:
        if op == 0:
            x = x * b
        elif op == 1:
            x = (x - _gray(x).mean()) * c + _gray(x).mean()
        elif op == 2:
            g = _gray(x)
            x = (x - g) * s + g
        elif hue > 0:
            x = _hue_shift(x, h)
        x = np.clip(x, 0.0, 255.0)
    if rng.random() < grayscale_prob:
        x = np.repeat(_gray(x), 3, axis=-1)
    return x


def scale_crop(images: np.ndarray, depths: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int],
               rng: np.random.Generator, scale_aug: float):
    """Random rescale then crop to ``size = (H, W)``.

    Args:
        images: ``(N, H0, W0, 3)`` float32.
        depths: ``(N, H0, W0)`` float32 (0 invalid).
        intrinsics: ``(4,)`` at ``(H0, W0)``.
    Returns:
        ``(images (N, H, W, 3), depths (N, H, W), intrinsics (4,))``.
    """
    H, W = size
    h0, w0 = images.shape[1:3]
    s = max(H / h0, W / w0) * 2.0 ** rng.uniform(0.0, scale_aug)
    h1, w1 = max(H, int(round(h0 * s))), max(W, int(round(w0 * s)))
    sx, sy = w1 / w0, h1 / h0
    K = scale_intrinsics(np.asarray(intrinsics, np.float64), sx, sy)
    y0 = int(rng.integers(0, h1 - H + 1))
    x0 = int(rng.integers(0, w1 - W + 1))
    imgs = np.stack([cv2.resize(im, (w1, h1), interpolation=cv2.INTER_LINEAR)[y0:y0 + H, x0:x0 + W] for im in images])
    deps = np.stack([cv2.resize(d, (w1, h1), interpolation=cv2.INTER_NEAREST)[y0:y0 + H, x0:x0 + W] for d in depths])
    return imgs, deps, crop_intrinsics(K, x0, y0)
