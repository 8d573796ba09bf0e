"""A second sweep direction for a keyframe: planes along the ground, or its dominant slanted plane.

Fronto-parallel plane sweeps warp every ZNCC window as if its surface faced the camera. A surface
seen at a grazing angle, such as the road ahead of a car, is sheared and scaled between views
(strongly so under forward motion), and its windows then fail to match. Gallup et al. ("Real-time
plane-sweeping stereo with multiple sweeping directions", CVPR 2007) sweep planes parallel to the
ground and to the facades as well, and keep per pixel the direction whose best cost is lowest.

Gallup et al. take the ground from the vehicle's known camera mounting. Here:

* :func:`gravity_from_cameras`: the world's downward direction from the keyframes' own image axes,
  assuming most were taken upright (as COLMAP's image-orientation alignment does), and
  :func:`ground_family`: planes perpendicular to it for each keyframe (the road, floors);
* otherwise (no consensus: a camera held at every roll angle) :func:`plane_family`: the slanted
  plane (more than ``MIN_SLANT_DEG`` from the optical axis: planes facing the camera are what the
  fronto-parallel sweep already covers) that holds the most points of the BA depth, fitted by
  RANSAC (:func:`dominant_plane`).

Deterministic (a fixed random seed).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Points of the BA depth used for the fit (a sub-sampled grid, as for the view score).
PLANE_POINTS = 2048
# RANSAC hypotheses (3-point samples). With an inlier share of 0.2 a sample is all inliers with
# probability 0.008, so 500 samples find one with probability 0.98.
RANSAC_SAMPLES = 500
# Inlier residual, relative to the point's inverse depth: the BA depth is 1/8-resolution and
# smoothed, a few per cent of the depth off on large planes; 5 % admits that and still separates a
# road from a car or a kerb-side wall a few metres away.
INLIER_REL_DIST = 0.05
# A plane must hold at least this share of the points to be swept (smaller planes are left to the
# fronto-parallel sweep and the fine level's surface-following band).
MIN_INLIER_FRACTION = 0.2
# Planes within this angle of facing the camera (normal near the optical axis) are not swept again.
MIN_SLANT_DEG = 30.0
# The family's farthest plane is at most 1 / this times the fitted plane's offset (rho): planes far
# beyond it (u = 1 / rho -> 0) would be at infinity along every ray.
FAMILY_MIN_U_FRACTION = 0.1
# Gravity from the camera axes (COLMAP's EstimateGravityVectorFromImageOrientation defaults): axes
# within this cosine distance of each other agree (0.05: about 18 degrees) ...
GRAVITY_MAX_AXIS_DISTANCE = 0.05
# ... and a majority of the keyframes must agree for the capture to count as upright.
GRAVITY_MIN_INLIER_FRACTION = 0.5
# Fewest sampled pixels with valid depth a plane is fitted to (dominant_plane) or centred on (the
# pixels looking below the horizon, ground_family).
MIN_PLANE_POINTS = 30
# Fixed seed: reruns give the same plane (byte-identical outputs).
RANSAC_SEED = 0


@dataclass
class PlaneFamily:
    """Parallel planes ``n . X = rho`` of the reference camera, uniform in ``1 / rho`` over
    ``[rho_min, rho_max]`` (a second sweep direction, :mod:`stvo_map.mvs.planes`)."""

    normal: np.ndarray  # (3,) unit normal, camera frame, rho > 0 on the planes
    rho_min: float
    rho_max: float
    rho: float  # the plane the family is centred on (fitted, or the median height below the camera)
    num_planes: int  # planes swept

    def depth(self, intr: np.ndarray, H: int, W: int) -> np.ndarray:
        """(H, W) z-depth of the centre plane along every pixel's ray, 0 where the ray misses it."""
        fx, fy, cx, cy = (float(x) for x in intr)
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        nr = (u - cx) / fx * self.normal[0] + (v - cy) / fy * self.normal[1] + self.normal[2]
        return np.where(nr > 0, self.rho / np.where(nr > 0, nr, 1.0), 0.0)


def grid_step(H: int, W: int, n_points: int) -> int:
    """Pixel step of a regular grid with about ``n_points`` points on an ``H x W`` image (at least 1)."""
    return max(1, int(np.sqrt(H * W / max(n_points, 1))))


def _grid_rays(depth: np.ndarray, valid: np.ndarray, intr: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Rays ``(x, y)`` (``r = (x, y, 1)``) and inverse depths ``w`` of about ``n`` valid pixels on a
    regular grid: (M, 2) and (M,) float64."""
    H, W = depth.shape
    step = grid_step(H, W, n)
    v, u = np.mgrid[step // 2:H:step, step // 2:W:step]
    ok = valid[v, u] & (depth[v, u] > 0) & np.isfinite(depth[v, u])
    u, v = u[ok], v[ok]
    fx, fy, cx, cy = (float(x) for x in intr)
    xy = np.stack([(u - cx) / fx, (v - cy) / fy], axis=1).astype(np.float64)
    return xy, 1.0 / depth[v, u].astype(np.float64)


def dominant_plane(depth: np.ndarray, valid: np.ndarray, intr: np.ndarray) -> tuple[np.ndarray, float, float] | None:
    """The slanted plane holding the most points of a depth map, or None.

    A plane ``n . X = rho`` not through the camera is an affine function of the pixel's ray in
    inverse depth: ``w = (n . r) / rho = a x + b y + c``. RANSAC fits that model to 3-point
    samples with a residual relative to ``w`` (the depth's error is relative to the depth), then
    the inliers are refitted by least squares on the same relative residual.

    Args:
        depth: (H, W) z-depth (the BA depth); valid: (H, W) bool.
        intr: (4,) fx fy cx cy.

    Returns:
        ``(n, rho, nr)``: (3,) float64 unit normal ``n`` (camera frame) of the plane
        ``n . X = rho``, ``rho > 0`` (the camera is on the side ``n`` points away from), and the
        median over its inliers of ``n . r = rho / z`` (the inverse depth per unit of
        ``1 / rho`` there); None when no plane more than ``MIN_SLANT_DEG`` from facing the camera
        holds ``MIN_INLIER_FRACTION`` of the points.
    """
    xy, w = _grid_rays(depth, valid, intr, PLANE_POINTS)
    M = len(w)
    if M < MIN_PLANE_POINTS:
        return None
    A = np.concatenate([xy, np.ones((M, 1))], axis=1)  # (M, 3) rows (x, y, 1)
    rng = np.random.default_rng(RANSAC_SEED)
    idx = rng.integers(0, M, size=(RANSAC_SAMPLES, 3))
    S = A[idx]  # (S, 3, 3)
    good = np.abs(np.linalg.det(S)) > 1e-12
    if not good.any():
        return None
    p = np.linalg.solve(S[good], w[idx[good]][..., None])[..., 0]  # (S, 3) (a, b, c)
    rel = np.abs(A @ p.T - w[:, None]) / w[:, None]  # (M, S)
    count = (rel < INLIER_REL_DIST).sum(0)
    cos_axis = np.abs(p[:, 2]) / np.maximum(np.linalg.norm(p, axis=1), 1e-300)
    count[cos_axis > np.cos(np.radians(MIN_SLANT_DEG))] = -1  # planes facing the camera: swept already
    inl = rel[:, int(np.argmax(count))] < INLIER_REL_DIST
    if inl.sum() < MIN_INLIER_FRACTION * M:
        return None
    # least squares on the relative residual (a x + b y + c) / w - 1 over the inliers
    p = np.linalg.lstsq(A[inl] / w[inl, None], np.ones(int(inl.sum())), rcond=None)[0]
    norm = float(np.linalg.norm(p))
    if not norm > 0:
        return None
    n, rho = p / norm, 1.0 / norm
    if np.degrees(np.arccos(min(1.0, abs(float(n[2]))))) < MIN_SLANT_DEG:
        return None
    nr = float(np.median(A[inl] @ n))
    if not nr > 0:
        return None
    return n, rho, nr


def _family(n: np.ndarray, rho: float, nr: float, inv_step: float, num_planes: int) -> PlaneFamily:
    """``num_planes`` planes ``n . X = rho'`` uniform in ``1 / rho'``, centred on ``rho``, spaced so that
    where ``n . r = nr`` consecutive planes are ``inv_step`` apart in inverse depth."""
    du = abs(inv_step) / nr
    half = 0.5 * (num_planes - 1) * du
    u0 = 1.0 / rho
    u_lo = max(u0 - half, u0 * FAMILY_MIN_U_FRACTION)  # planes behind the centre one, not beyond infinity
    u_hi = u_lo + 2.0 * half
    return PlaneFamily(normal=np.asarray(n, np.float64), rho_min=1.0 / u_hi, rho_max=1.0 / u_lo, rho=float(rho),
                       num_planes=int(num_planes))


def plane_family(depth: np.ndarray, valid: np.ndarray, intr: np.ndarray, inv_step: float, num_planes: int):
    """A second sweep direction for a keyframe: planes parallel to its dominant slanted plane.

    ``num_planes`` planes uniform in ``1 / rho``, centred on the fitted plane, spaced so that at the
    plane's median inlier pixel consecutive planes are ``inv_step`` apart in inverse depth (the
    fronto-parallel sweep's spacing: the same image-space sampling density).

    Args:
        depth: (H, W) z-depth; valid: (H, W) bool; intr: (4,) fx fy cx cy.
        inv_step: the fronto-parallel sweep's plane spacing in inverse depth (> 0).
        num_planes: planes of the family.

    Returns:
        :class:`PlaneFamily`, or None (no slanted dominant plane).
    """
    found = dominant_plane(depth, valid, intr)
    if found is None:
        return None
    return _family(*found, inv_step, num_planes)


def gravity_from_cameras(T_wc: np.ndarray) -> np.ndarray | None:
    """The world's downward direction, assuming most keyframes were taken upright.

    As COLMAP's ``EstimateGravityVectorFromImageOrientation`` (``model_orientation_aligner
    --method IMAGE-ORIENTATION``): an upright camera's image y axis points down, so the cameras'
    y axes in the world frame cluster around gravity. The axis that has the most others within
    ``GRAVITY_MAX_AXIS_DISTANCE`` (cosine distance) is taken, and the mean of those.

    Args:
        T_wc: (K, 4, 4) camera-to-world poses.

    Returns:
        (3,) unit vector (world frame), or None when fewer than ``GRAVITY_MIN_INLIER_FRACTION`` of
        the keyframes agree (a camera held at every roll angle).
    """
    axes = np.asarray(T_wc, np.float64)[:, :3, 1]  # (K, 3) camera y axes in the world frame
    if len(axes) == 0:
        return None
    close = (1.0 - axes @ axes.T) < GRAVITY_MAX_AXIS_DISTANCE  # (K, K)
    best = int(np.argmax(close.sum(1)))
    inl = close[best]
    if inl.sum() < GRAVITY_MIN_INLIER_FRACTION * len(axes):
        return None
    g = axes[inl].mean(0)
    return g / np.linalg.norm(g)


def ground_family(down: np.ndarray, depth: np.ndarray, valid: np.ndarray, intr: np.ndarray, inv_step: float,
                  num_planes: int) -> PlaneFamily | None:
    """Planes perpendicular to gravity (the ground, floors, table tops) for a keyframe.

    Their offsets ``rho`` (the height below the camera) are centred on the median of
    ``z (n . r)`` over the valid pixels that look down (``n . r > 0``), and spaced as in
    :func:`plane_family` at those pixels' median ``n . r``.

    Args:
        down: (3,) gravity in the keyframe's camera frame (``R_cw g``: the ground normal, pointing
            away from the camera).
        depth: (H, W) z-depth (the BA depth); valid: (H, W) bool; intr: (4,) fx fy cx cy.
        inv_step, num_planes: as for :func:`plane_family`.

    Returns:
        :class:`PlaneFamily`, or None when fewer than ``MIN_PLANE_POINTS`` valid pixels look down.
    """
    n = np.asarray(down, np.float64)
    n = n / np.linalg.norm(n)
    xy, w = _grid_rays(depth, valid, intr, PLANE_POINTS)
    nr = xy @ n[:2] + n[2]
    down_px = nr > 0
    if down_px.sum() < MIN_PLANE_POINTS:
        return None
    rho = float(np.median(nr[down_px] / w[down_px]))
    return _family(n, rho, float(np.median(nr[down_px])), inv_step, num_planes)
