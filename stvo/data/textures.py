"""Procedural (and image-folder) textures for the synthetic scenes, with mip-mapped sampling.

Every texture is a square, **periodic** ``(T, T, 3)`` float32 BGR image in [0, 1] (tiles without
seams), so surfaces can be textured by wrapping world-space coordinates. Kinds (:data:`KINDS`):

* ``noise``    - multi-scale noise: random Fourier spectrum with ``1 / f^beta`` amplitudes
  (periodic by construction), mapped through a random colour ramp;
* ``stripes``  - soft stripes along a random integer wave vector;
* ``checkers`` - checkerboard of random cell counts;
* ``blobs``    - random periodic Gaussian blobs of several sizes;
* ``gradient`` - colour gradients (low-frequency colour fields);
* ``image``    - a crop of an image from a folder, mirrored into a periodic tile.

Every kind is modulated by a low-frequency colour gradient and gets a fine noise overlay, so that
every surface has image gradient at all scales (optical flow needs it; see the gradient test).

:class:`TextureAtlas` packs all textures with their mip pyramids into one uint8 image and samples
them trilinearly (two ``cv2.remap`` calls per frame).
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

KINDS = ("noise", "stripes", "checkers", "blobs", "gradient")
DEFAULT_TEXTURE_SIZE = 256  # texels per tile side (power of two for the mip pyramid)
FINE_NOISE_AMPLITUDE = 0.16  # amplitude of the fine noise overlay added to every kind (of [0, 1])
GRADIENT_MODULATION = 0.35  # depth of the low-frequency colour modulation applied to every kind

# Appearance parameters of the procedural kinds (chosen here by eye and by the synthetic-data tests:
# enough gradient at every scale for optical flow, no large flat areas; frequencies are in cycles
# per tile, so textures stay periodic).
RAMP_BRIGHTNESS_SPREAD = (0.45, 1.35)  # ramp colours are scaled by spread-out factors: ramps have contrast
NOISE_BETA_RANGE = (1.0, 1.8)  # "noise": 1/f^beta spectrum slope (1: fine detail .. 1.8: cloudy)
STRIPE_WAVENUMBER_RANGE = (2, 12)  # "stripes": |k| per axis, integer so the stripes tile
STRIPE_AXIS_ALIGNED_PROB = 0.3  # "stripes": chance that one wave-vector component is zeroed (straight stripes)
STRIPE_SHARPNESS_RANGE = (1.5, 6.0)  # "stripes": tanh gain (1.5: near sinusoid .. 6: near square wave)
CHECKER_CELLS_RANGE = (2, 10)  # "checkers": sine periods per axis (2 cells each), integer so they tile
CHECKER_BLUR_SIGMA = 0.8  # "checkers": Gaussian blur (texels) softening the edges against aliasing
CHECKER_BLUR_PAD = 4  # "checkers": wrap padding >= the blur kernel radius (3 for sigma 0.8) keeps the tile periodic
BLOB_SIGMA_RANGE = (0.015, 0.09)  # "blobs": Gaussian sigma as a fraction of the tile side (small .. large blobs)
BLOB_SCALES = 3  # "blobs": number of blob sizes summed
BLOB_COUNT_RANGE = (4, 14)  # "blobs": impulses per size
BLOB_PEAK_RANGE = (0.4, 1.0)  # "blobs": peak brightness of a blob
GRADIENT_BETA = 2.0  # "gradient": steep 1/f^2 spectrum: smooth colour fields ...
GRADIENT_FMAX = 4.0  # ... of at most 4 cycles per tile
GRADIENT_DETAIL_BETA = 1.2  # "gradient": mid-frequency detail multiplied in (smooth fields alone defeat flow) ...
GRADIENT_DETAIL_FMIN = 4.0  # ... above the colour fields' band
GRADIENT_DETAIL_BASE, GRADIENT_DETAIL_DEPTH = 0.6, 0.4  # ... as a factor in [0.6, 1.0]
MODULATION_BETA = 2.0  # every kind: the low-frequency colour modulation is a smooth 1/f^2 field ...
MODULATION_FMAX = 3.0  # ... of at most 3 cycles per tile
FINE_NOISE_BETA = 0.5  # every kind: the fine overlay is nearly white noise ...
FINE_NOISE_FMIN_FRACTION = 1 / 32  # ... above size / 32 cycles per tile (periods under 32 texels)
IMAGE_CROP_RANGE = (0.4, 1.0)  # "image": crop side as a fraction of the image's shorter side


@lru_cache(maxsize=8)
def _radius(size: int) -> np.ndarray:
    """Frequency radius (cycles per tile) of the ``rfft2`` layout ``(size, size // 2 + 1)``."""
    fy = np.fft.fftfreq(size) * size
    fx = np.fft.rfftfreq(size) * size
    return np.hypot(fx[None, :], fy[:, None]).astype(np.float32)


def _fft_noise(rng: np.random.Generator, size: int, beta: float, fmin: float = 1.0,
               fmax: float | None = None) -> np.ndarray:
    """Periodic noise ``(size, size)`` in [0, 1] with power-law amplitude ``f^-beta`` on ``[fmin, fmax]``."""
    r = _radius(size)
    fmax = fmax if fmax is not None else size / 2
    band = (r >= fmin) & (r <= fmax)
    amp = np.zeros_like(r)
    amp[band] = r[band] ** np.float32(-beta)
    phase = rng.random(r.shape, dtype=np.float32) * np.float32(2 * np.pi)
    spec = amp * np.cos(phase) + 1j * (amp * np.sin(phase))
    img = np.fft.irfft2(spec, s=(size, size)).astype(np.float32)
    img -= img.min()
    m = img.max()
    return img / m if m > 0 else img


def _random_colours(rng: np.random.Generator, n: int) -> np.ndarray:
    """``(n, 3)`` random colours, spread in brightness so that ramps have contrast."""
    c = rng.random((n, 3)) * 0.7 + 0.15
    c *= np.linspace(*RAMP_BRIGHTNESS_SPREAD, n)[rng.permutation(n)][:, None]
    return np.clip(c, 0.03, 0.97)


def _ramp(t: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """Map scalar field ``t`` in [0, 1] through a piecewise-linear colour ramp -> ``(..., 3)``."""
    x = np.linspace(0.0, 1.0, len(colours))
    return np.stack([np.interp(t, x, colours[:, c]) for c in range(3)], axis=-1).astype(np.float32)


def _periodic_grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    a = np.arange(size, dtype=np.float32) / size
    return np.meshgrid(a, a)


def make_procedural(kind: str, rng: np.random.Generator, size: int = DEFAULT_TEXTURE_SIZE) -> np.ndarray:
    """One periodic texture of ``kind`` (see :data:`KINDS`) -> ``(size, size, 3)`` float32 in [0, 1]."""
    x, y = _periodic_grid(size)
    if kind == "noise":
        t = _fft_noise(rng, size, beta=rng.uniform(*NOISE_BETA_RANGE))
        base = _ramp(t, _random_colours(rng, 3))
    elif kind == "stripes":
        k = rng.integers(*STRIPE_WAVENUMBER_RANGE, size=2) * rng.choice([-1, 1], size=2)
        if rng.random() < STRIPE_AXIS_ALIGNED_PROB:
            k[rng.integers(2)] = 0
        phase = 2 * np.pi * (k[0] * x + k[1] * y)
        sharp = rng.uniform(*STRIPE_SHARPNESS_RANGE)
        t = 0.5 + 0.5 * np.tanh(sharp * np.sin(phase)) / np.tanh(sharp)
        base = _ramp(t, _random_colours(rng, 2))
    elif kind == "checkers":
        a, b = rng.integers(*CHECKER_CELLS_RANGE, size=2)
        t = (np.sin(2 * np.pi * a * x) * np.sin(2 * np.pi * b * y) > 0).astype(np.float32)
        pad = CHECKER_BLUR_PAD  # periodic blur: pad by wrapping (cv2 has no BORDER_WRAP for columns)
        t = cv2.GaussianBlur(np.pad(t, pad, mode="wrap"), (0, 0), CHECKER_BLUR_SIGMA)[pad:-pad, pad:-pad]
        base = _ramp(t, _random_colours(rng, 2))
    elif kind == "blobs":
        # random impulses convolved (periodically, by FFT) with Gaussians of three sizes
        f = np.fft.fftfreq(size)
        f2 = (f[:, None] ** 2 + f[None, :] ** 2).astype(np.float32)
        t = np.zeros((size, size), np.float32)
        for sigma in rng.uniform(*BLOB_SIGMA_RANGE, BLOB_SCALES) * size:
            imp = np.zeros((size, size), np.float32)
            k = int(rng.integers(*BLOB_COUNT_RANGE))
            imp[rng.integers(0, size, k), rng.integers(0, size, k)] = rng.uniform(*BLOB_PEAK_RANGE, k)
            g = np.exp(-2 * np.pi**2 * sigma**2 * f2)  # Fourier transform of a unit-peak Gaussian / (2 pi s^2)
            t += np.real(np.fft.ifft2(np.fft.fft2(imp) * g)).astype(np.float32) * np.float32(2 * np.pi * sigma**2)
        t = np.clip(t, 0, 1)
        base = _ramp(t, _random_colours(rng, 3))
    elif kind == "gradient":
        chans = [_fft_noise(rng, size, beta=GRADIENT_BETA, fmax=GRADIENT_FMAX) for _ in range(3)]
        base = np.stack(chans, -1) * 0.8 + 0.1  # colour fields in [0.1, 0.9]: never black or saturated
        # colour gradients alone are too smooth for flow: add mid-frequency structure
        detail = _fft_noise(rng, size, beta=GRADIENT_DETAIL_BETA, fmin=GRADIENT_DETAIL_FMIN)
        base *= (GRADIENT_DETAIL_BASE + GRADIENT_DETAIL_DEPTH * detail)[..., None]
    else:
        raise ValueError(f"unknown texture kind {kind!r}; known: {', '.join(KINDS)}")
    return _finish(base, rng, size)


def _finish(base: np.ndarray, rng: np.random.Generator, size: int) -> np.ndarray:
    """Low-frequency colour modulation + fine noise overlay, clipped to [0, 1]."""
    mod = np.stack([_fft_noise(rng, size, beta=MODULATION_BETA, fmax=MODULATION_FMAX) for _ in range(3)], -1)
    out = base * (1.0 - GRADIENT_MODULATION + GRADIENT_MODULATION * 2.0 * mod)
    fine = _fft_noise(rng, size, beta=FINE_NOISE_BETA, fmin=size * FINE_NOISE_FMIN_FRACTION)
    out += FINE_NOISE_AMPLITUDE * (fine[..., None] - 0.5) * 2.0
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def image_texture(image_bgr: np.ndarray, rng: np.random.Generator, size: int = DEFAULT_TEXTURE_SIZE) -> np.ndarray:
    """A periodic tile from a random square crop of ``image_bgr`` (mirrored 2x2, seamless)."""
    img = image_bgr if image_bgr.ndim == 3 else cv2.cvtColor(image_bgr, cv2.COLOR_GRAY2BGR)
    h, w = img.shape[:2]
    side = int(min(h, w) * rng.uniform(*IMAGE_CROP_RANGE))
    y0 = int(rng.integers(0, h - side + 1))
    x0 = int(rng.integers(0, w - side + 1))
    crop = cv2.resize(img[y0:y0 + side, x0:x0 + side, :3], (size // 2, size // 2), interpolation=cv2.INTER_AREA)
    tile = np.concatenate([crop, crop[:, ::-1]], axis=1)
    tile = np.concatenate([tile, tile[::-1]], axis=0)
    base = tile.astype(np.float32) / 255.0
    return _finish(base, rng, size)


ATLAS_PAD = 2  # wrap-around border texels around every tile of the atlas (bilinear needs 1)


class TextureAtlas:
    """Mip-mapped periodic textures packed in one 2D image, sampled trilinearly with ``cv2.remap``.

    Every texture's mip pyramid (levels ``T, T/2, ..., 4``, box-filtered in float) is stored as
    tiles in one uint8 image; each tile has a :data:`ATLAS_PAD` border copied from the opposite side, so that a
    bilinear lookup at wrapped coordinates in ``[0, size)`` is seamless. A lookup is two
    ``cv2.remap`` calls (the two nearest mip levels) and a blend.

    Args:
        textures: list of ``(T, T, 3)`` float32 textures (same power-of-two ``T``).
    """

    def __init__(self, textures: list[np.ndarray]) -> None:
        if not textures:
            raise ValueError("TextureAtlas needs at least one texture")
        T = textures[0].shape[0]
        if T & (T - 1) or T < 16:
            raise ValueError(f"texture size must be a power of two >= 16, got {T}")
        self.size = T
        self.levels = int(np.log2(T)) - 1  # down to 4x4
        n = len(textures)
        cols = int(np.ceil(np.sqrt(n)))
        rows = int(np.ceil(n / cols))
        cell_w = T + 2 * ATLAS_PAD
        cell_h = sum((T >> l) + 2 * ATLAS_PAD for l in range(self.levels))
        atlas = np.zeros((rows * cell_h, cols * cell_w, 3), np.float32)
        # origin of tile (texture, level) interior, flattened as texture * levels + level
        self.origin_x = np.zeros(n * self.levels, np.float32)
        self.origin_y = np.zeros(n * self.levels, np.float32)
        self.mean_colours = np.zeros((n, 3), np.float32)
        for i, tex in enumerate(textures):
            if tex.shape != (T, T, 3):
                raise ValueError(f"texture {i} has shape {tex.shape}, expected {(T, T, 3)}")
            self.mean_colours[i] = tex.reshape(-1, 3).mean(0)
            x0, y = (i % cols) * cell_w, (i // cols) * cell_h
            lev = tex.astype(np.float32)
            for l in range(self.levels):
                s = lev.shape[0]
                atlas[y:y + s + 2 * ATLAS_PAD, x0:x0 + s + 2 * ATLAS_PAD] = np.pad(
                    lev, ((ATLAS_PAD, ATLAS_PAD), (ATLAS_PAD, ATLAS_PAD), (0, 0)), mode="wrap")
                self.origin_x[i * self.levels + l] = x0 + ATLAS_PAD
                self.origin_y[i * self.levels + l] = y + ATLAS_PAD
                y += s + 2 * ATLAS_PAD
                # box-filter halving keeps the tile periodic
                lev = 0.25 * (lev[0::2, 0::2] + lev[1::2, 0::2] + lev[0::2, 1::2] + lev[1::2, 1::2])
        # stored as 8 bits (the rendered images are 8 bits; cv2.remap is ~2x faster on uint8)
        self.image = np.clip(np.rint(atlas * 255.0), 0, 255).astype(np.uint8)

    def _maps(self, tex: np.ndarray, level: np.ndarray, u: np.ndarray, v: np.ndarray):
        """Atlas coordinates of texel coordinates ``u, v`` (level 0) at integer mip ``level``."""
        scale = np.ldexp(np.float32(1.0), -level).astype(np.float32)
        size = np.float32(self.size) * scale
        x = u * scale - np.float32(0.5)
        y = v * scale - np.float32(0.5)
        x -= size * np.floor(x / size)  # wrap into [0, size)
        y -= size * np.floor(y / size)
        k = tex * self.levels + level
        return x + self.origin_x[k], y + self.origin_y[k]

    def sample(self, tex: np.ndarray, u: np.ndarray, v: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Trilinear lookup.

        Args:
            tex: ``(H, W)`` int texture index per sample.
            u, v: ``(H, W)`` texel coordinates at level 0 (any real value; textures wrap).
            footprint: ``(H, W)`` pixel footprint in level-0 texels (chooses the mip level).
        Returns:
            ``(H, W, 3)`` float32 colours.
        """
        lod = np.clip(np.log2(np.maximum(footprint, 1e-6)), 0.0, self.levels - 1.0).astype(np.float32)
        l0 = np.floor(lod).astype(np.int32)
        l1 = np.minimum(l0 + 1, self.levels - 1)
        w = (lod - l0)[..., None]
        tex = tex.astype(np.int32)
        u = u.astype(np.float32, copy=False)
        v = v.astype(np.float32, copy=False)
        c = [cv2.remap(self.image, *self._maps(tex, lev, u, v), cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
             for lev in (l0, l1)]
        w = w * np.float32(1.0 / 255.0)
        return c[0] * (np.float32(1.0 / 255.0) - w) + c[1] * w
