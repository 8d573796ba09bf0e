"""Colour images of optical flow (Middlebury colour wheel) and of inverse depth.

Flow colour coding: Baker, Scharstein, Lewis, Roth, Black, Szeliski, "A Database and Evaluation
Methodology for Optical Flow", IJCV 2011 (the Middlebury ``colorcode.cpp``). The hue is the flow
direction on a 55-colour wheel (red -> yellow -> green -> cyan -> blue -> magenta), the saturation
its magnitude relative to the largest one: zero flow is white, the largest flow the fully
saturated wheel colour; flows beyond the normalisation radius are the wheel colour darkened
(x 0.75); unknown flow (non-finite, or larger than ``UNKNOWN_FLOW``) is black. With image
coordinates (y down) a flow to the right is red, down yellow-orange, left cyan, up blue-violet.

Inverse depth: a matplotlib colour map over robust percentiles; invalid pixels black.

Example:
    >>> write_png("flow.png", flow_to_color(flow))                      # flow (H, W, 2) [du, dv]
    >>> write_png("depth_0003.png", inverse_depth_to_color(kfs.disps_up[3]))
"""
from __future__ import annotations

import numpy as np

from stvo.errors import InputError

# Middlebury colorcode.cpp: number of hues between the six primary / secondary colours
WHEEL_SEGMENTS = (("RY", 15), ("YG", 6), ("GC", 4), ("CB", 11), ("BM", 13), ("MR", 6))
UNKNOWN_FLOW = 1e9  # Middlebury UNKNOWN_FLOW_THRESH: components above this are "unknown"
OUT_OF_RANGE_DARKEN = 0.75  # Middlebury: flows beyond the normalisation radius are darkened
FLOW_EPS = 1e-12  # avoids dividing by a zero maximum (all-zero flow -> white)
DEPTH_CMAP = "turbo"  # near (large inverse depth) red, far blue; invalid pixels stay black
DEPTH_PERCENTILES = (2.0, 98.0)  # robust range of the inverse-depth colour map
INVALID_RGB = (0, 0, 0)


def make_colorwheel() -> np.ndarray:
    """``(55, 3)`` float64 RGB in [0, 255]: the Middlebury colour wheel (``colorcode.cpp``)."""
    rows = []
    for name, n in WHEEL_SEGMENTS:
        ramp = np.floor(255.0 * np.arange(n) / n)
        full, zero, down = np.full(n, 255.0), np.zeros(n), 255.0 - ramp
        rgb = {
            "RY": (full, ramp, zero),  # red -> yellow
            "YG": (down, full, zero),  # yellow -> green
            "GC": (zero, full, ramp),  # green -> cyan
            "CB": (zero, down, full),  # cyan -> blue
            "BM": (ramp, zero, full),  # blue -> magenta
            "MR": (full, zero, down),  # magenta -> red
        }[name]
        rows.append(np.stack(rgb, 1))
    return np.concatenate(rows)


def flow_to_color(flow: np.ndarray, max_flow: float | None = None) -> np.ndarray:
    """Middlebury colour coding of a flow field.

    Args:
        flow: (H, W, 2) ``[du, dv]`` in pixels (image axes: x right, y down).
        max_flow: normalisation radius in pixels; None: the largest known flow magnitude.
    Returns:
        (H, W, 3) uint8 RGB.
    Raises:
        InputError: wrong shape or a non-positive ``max_flow``.
    """
    f = np.asarray(flow, np.float64)
    if f.ndim != 3 or f.shape[2] != 2:
        raise InputError(f"flow_to_color: expected flow of shape (H, W, 2), got {f.shape}")
    u, v = f[..., 0], f[..., 1]
    known = np.isfinite(u) & np.isfinite(v) & (np.abs(u) <= UNKNOWN_FLOW) & (np.abs(v) <= UNKNOWN_FLOW)
    u = np.where(known, u, 0.0)
    v = np.where(known, v, 0.0)
    rad = np.hypot(u, v)
    if max_flow is None:
        max_flow = float(rad[known].max()) if known.any() else 0.0
    elif not max_flow > 0:
        raise InputError(f"flow_to_color: max_flow must be positive, got {max_flow}")
    scale = 1.0 / max(max_flow, FLOW_EPS)
    u, v, rad = u * scale, v * scale, rad * scale
    wheel = make_colorwheel() / 255.0
    n = len(wheel)
    a = np.arctan2(-v, -u) / np.pi  # in [-1, 1]
    fk = (a + 1.0) / 2.0 * (n - 1)
    k0 = np.floor(fk).astype(np.int64)
    k1 = (k0 + 1) % n
    w = (fk - k0)[..., None]
    col = (1.0 - w) * wheel[k0] + w * wheel[k1]
    inside = (rad <= 1.0)[..., None]
    col = np.where(inside, 1.0 - rad[..., None] * (1.0 - col), col * OUT_OF_RANGE_DARKEN)
    out = np.floor(255.0 * col).astype(np.uint8)  # colorcode.cpp truncates: (int)(255 * col)
    out[~known] = INVALID_RGB
    return out


def colorwheel_image(size: int = 151) -> np.ndarray:
    """``(size, size, 3)`` uint8 RGB legend: the colour of the flow from the centre to each pixel
    (radius ``size // 2`` = the normalisation radius; outside the disc: white)."""
    c = (size - 1) / 2.0
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    flow = np.stack([u - c, v - c], -1)
    img = flow_to_color(flow, max_flow=c)
    img[np.hypot(u - c, v - c) > c] = 255
    return img


def inverse_depth_to_color(
    disp: np.ndarray,
    vmin: float | None = None,
    vmax: float | None = None,
    cmap: str = DEPTH_CMAP,
    percentiles: tuple[float, float] = DEPTH_PERCENTILES,
) -> np.ndarray:
    """Colour-map an inverse-depth image.

    Args:
        disp: (H, W) inverse depth (``1 / z``); pixels ``<= 0`` or non-finite are invalid.
        vmin, vmax: colour-map range; None: the ``percentiles`` of the valid inverse depths.
        cmap: matplotlib colour map name.
        percentiles: robust range used when ``vmin`` / ``vmax`` are not given.
    Returns:
        (H, W, 3) uint8 RGB: ``cmap((disp - vmin) / (vmax - vmin))`` clipped to [0, 1]; invalid black.
    Raises:
        InputError: wrong shape, unknown colour map, ``vmax <= vmin``.
    """
    import matplotlib

    d = np.asarray(disp, np.float64)
    if d.ndim != 2:
        raise InputError(f"inverse_depth_to_color: expected (H, W) inverse depth, got {d.shape}")
    try:
        cm = matplotlib.colormaps[cmap]
    except KeyError:
        raise InputError(f"unknown colour map '{cmap}'") from None
    valid = np.isfinite(d) & (d > 0)
    vals = d[valid]
    lo = vmin if vmin is not None else (float(np.percentile(vals, percentiles[0])) if len(vals) else 0.0)
    hi = vmax if vmax is not None else (float(np.percentile(vals, percentiles[1])) if len(vals) else 1.0)
    if vmin is not None and vmax is not None and not vmax > vmin:
        raise InputError(f"inverse_depth_to_color: need vmax > vmin, got {vmin}, {vmax}")
    span = hi - lo if hi > lo else 1.0
    x = np.clip((np.where(valid, d, lo) - lo) / span, 0.0, 1.0)
    rgb = np.round(255.0 * cm(x)[..., :3]).astype(np.uint8)
    rgb[~valid] = INVALID_RGB
    return rgb
