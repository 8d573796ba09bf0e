"""Draw 3D line segments (the camera trajectory, camera frustums) into a rendered view.

Segments are clipped to the near plane, sampled at about one point per pixel of their projection
and depth-tested against the view's z-buffer, so geometry in front of the trajectory hides it.
Colours go from blue (first pose) to red (last), as in ``cameras.glb`` (:mod:`stvo.geom.camera_glyphs`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stvo.errors import InputError
from stvo.geom.camera_glyphs import FRUSTUM_EDGES, FRUSTUM_FRACTION, frustum_mesh, time_colors
from viewers.raycast_renderer import FrameBuffer
from viewers.render_camera import RenderCamera

LINE_PX = 2  # line width in pixels
DEPTH_TOL = 0.01  # a line sample is visible up to 1% behind the surface (it lies on it, e.g. floor)
NEAR = 1e-3  # near-plane clip distance as a fraction of the segment scale
MAX_SAMPLES_PER_SEGMENT = 4096  # cap of the samples of one (very long, close) segment
MIN_FRUSTUM_SCENE_FRACTION = 0.04  # frustums stay visible when the cameras hardly move


@dataclass
class OverlayStyle:
    """Line drawing options."""

    line_px: int = LINE_PX
    depth_test: bool = True  # hide lines behind the geometry
    depth_tol: float = DEPTH_TOL


def polyline_segments(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive positions ``(N, 3)`` -> segments ``(N-1, 2, 3)`` coloured by time ``(N-1, 3)``."""
    p = np.asarray(positions, np.float64).reshape(-1, 3)
    if len(p) < 2:
        return np.zeros((0, 2, 3)), np.zeros((0, 3), np.uint8)
    return np.stack([p[:-1], p[1:]], 1), time_colors(len(p) - 1)


def default_frustum_depth(T_wc: np.ndarray, scene_size: float) -> float:
    """Frustum depth: ``FRUSTUM_FRACTION`` of the trajectory extent (as in ``cameras.glb``), at
    least ``MIN_FRUSTUM_SCENE_FRACTION`` of the scene size."""
    c = np.asarray(T_wc, np.float64).reshape(-1, 4, 4)[:, :3, 3]
    extent = float(np.linalg.norm(c.max(0) - c.min(0)))
    return max(FRUSTUM_FRACTION * extent, MIN_FRUSTUM_SCENE_FRACTION * scene_size, 1e-9)


def frustum_segments(T_wc: np.ndarray, intrinsics: np.ndarray, image_size: tuple[int, int],
                     depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Edges of one pyramid per camera: ``(8 K, 2, 3)`` segments, ``(8 K, 3)`` colours by time.

    Args:
        T_wc: (K, 4, 4). intrinsics: (K, 4) or (4,). image_size: (H, W). depth: pyramid depth.
    """
    T_wc = np.asarray(T_wc, np.float64).reshape(-1, 4, 4)
    K = len(T_wc)
    intr = np.broadcast_to(np.asarray(intrinsics, np.float64), (K, 4))
    segs = [frustum_mesh(T_wc[i], intr[i], image_size, depth)[0][FRUSTUM_EDGES] for i in range(K)]
    cols = np.repeat(time_colors(K), len(FRUSTUM_EDGES), axis=0)
    return (np.concatenate(segs) if segs else np.zeros((0, 2, 3))), cols


def draw_segments(fb: FrameBuffer, cam: RenderCamera, segments: np.ndarray, colors: np.ndarray,
                  style: OverlayStyle | None = None) -> FrameBuffer:
    """Draw world segments into ``fb`` in place (and return it).

    Args:
        fb: the rendered view (its ``depth`` is the z-buffer for the depth test).
        cam: the camera ``fb`` was rendered with.
        segments: (S, 2, 3) world endpoints. colors: (S, 3) uint8 RGB.
        style: :class:`OverlayStyle`.
    """
    style = style or OverlayStyle()
    segments = np.asarray(segments, np.float64).reshape(-1, 2, 3)
    colors = np.asarray(colors, np.uint8).reshape(-1, 3)
    if len(segments) != len(colors):
        raise InputError(f"draw_segments: {len(segments)} segments but {len(colors)} colours")
    if len(segments) == 0:
        return fb
    T = cam.T_cw
    a = segments[:, 0] @ T[:3, :3].T + T[:3, 3]
    b = segments[:, 1] @ T[:3, :3].T + T[:3, 3]
    near = NEAR * max(float(np.abs(np.concatenate([a, b])).max()), 1e-9)
    # clip to z >= near
    za, zb = a[:, 2], b[:, 2]
    keep = (za >= near) | (zb >= near)
    a, b, colors = a[keep], b[keep], colors[keep]
    za, zb = a[:, 2], b[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.clip((near - za) / (zb - za), 0.0, 1.0)
        a = np.where((za < near)[:, None], a + s[:, None] * (b - a), a)
        b = np.where((zb < near)[:, None], a + (near - a[:, 2:3]) / (b[:, 2:3] - a[:, 2:3]) * (b - a), b)
    if len(a) == 0:
        return fb
    fx, fy, cx, cy = cam.intrinsics

    def proj(X):
        return np.stack([fx * X[:, 0] / X[:, 2] + cx, fy * X[:, 1] / X[:, 2] + cy], 1)

    length = np.linalg.norm(proj(a) - proj(b), axis=1)
    n = np.clip(np.ceil(np.nan_to_num(length, nan=0.0, posinf=MAX_SAMPLES_PER_SEGMENT)) + 1, 2,
                MAX_SAMPLES_PER_SEGMENT).astype(np.int64)
    seg = np.repeat(np.arange(len(a)), n)
    start = np.cumsum(n) - n
    t = (np.arange(n.sum()) - start[seg]) / (n[seg] - 1)
    X = a[seg] + t[:, None] * (b[seg] - a[seg])
    uv = proj(X)
    z = X[:, 2]
    r = max(int(style.line_px), 1)
    off = np.arange(r) - (r - 1) / 2.0
    ou, ov = np.meshgrid(off, off)
    ui = np.rint(uv[:, 0:1] + ou.reshape(1, -1))
    vi = np.rint(uv[:, 1:2] + ov.reshape(1, -1))
    ok = (ui >= 0) & (ui < cam.width) & (vi >= 0) & (vi < cam.height)
    rows = np.nonzero(ok)[0]
    pix = (vi[ok] * cam.width + ui[ok]).astype(np.int64)
    if style.depth_test:
        visible = z[rows] <= fb.depth.reshape(-1)[pix] * (1.0 + style.depth_tol)
        rows, pix = rows[visible], pix[visible]
    fb.rgb.reshape(-1, 3)[pix] = colors[seg[rows]]
    return fb
