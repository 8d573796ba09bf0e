"""Pinhole cameras, dense reprojection between frames and its analytic Jacobians (DROID conventions).

Intrinsics are ``(fx, fy, cx, cy)`` with OpenCV pixel centres (pixel ``(0, 0)`` has its centre at
``0.0``). Poses are **world-to-camera** ``poses_cw (N, 7|8)`` (SE3 / Sim3 storage of
:mod:`stvo.geom.lie`). An edge ``(i -> j)`` maps pixels of frame ``i`` with inverse depth
``disps[i]`` into frame ``j`` through ``G_ij = T_j * T_i^-1``.

Points are homogeneous ``[X, Y, 1, disp]`` (DROID): ``(X, Y, 1) / disp`` is the 3D point in camera
``i``; a group element acts on them as ``[s R xyz + t W, W]`` (:func:`stvo.geom.lie.act`), so the
transformed third coordinate is the depth ratio ``z_j / z_i``.

Jacobians (``reproject(..., jacobian=True)``) are of the reprojected pixel coordinates with respect
to LEFT perturbations ``T <- Exp(d) * T`` of pose ``i`` and pose ``j`` (tangent
``[t, w]`` for SE3, ``[t, w, sigma]`` for Sim3) and to the inverse depth of frame ``i``:

* ``Jj = Jproj @ Jact`` with ``Jact = d(Exp(d) X1)/dd = [W I, -[xyz]x (, xyz)]`` (closed form),
* ``Ji = -Jj @ Ad(G_ij)``  (because ``G_ij (Exp(d) T_i)^-1 = Exp(-Ad_{G_ij} d) G_ij``),
* ``Jz = Jproj @ [t_ij, 1]``.

Example:
    >>> poses = lie.identity(2)                       # (2, 7)
    >>> disps = torch.ones(2, 30, 40)
    >>> K = torch.tensor([[40.0, 40.0, 20.0, 15.0]]).expand(2, 4)
    >>> out = reproject(poses, disps, K, torch.tensor([0]), torch.tensor([1]), jacobian=True)
    >>> out.coords.shape, out.Ji.shape
    (torch.Size([1, 30, 40, 2]), torch.Size([1, 30, 40, 2, 6]))
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np
import torch

from stvo.geom import lie

MIN_DEPTH = 0.2  # DROID (geom/projective_ops.py): minimum homogeneous depth of a valid reprojection
# DROID proj(): depths below 0.5 * MIN_DEPTH are replaced by 1 so that the division cannot blow up
# (such points are invalid anyway since MIN_DEPTH > 0.5 * MIN_DEPTH).
Z_CLAMP = 0.5 * MIN_DEPTH
# DROID frame_distance kernel: an edge with less than 75 % valid (weighted) reprojections is "far".
FRAME_DISTANCE_MIN_VALID = 0.75
FRAME_DISTANCE_FAR = 1000.0  # DROID: distance reported for such edges
# DROID's 1/8 feature-map resolution: intrinsics are divided by 8 (no half-pixel correction).
FEATURE_DOWNSAMPLE = 8


class Reprojection(NamedTuple):
    """Output of :func:`reproject`.

    Attributes:
        coords: ``(E, h, w, 2)`` pixel coordinates ``[x, y]`` in frame ``jj``.
        valid: ``(E, h, w)`` float in ``{0, 1}``; 1 where the homogeneous depth exceeds
            :data:`MIN_DEPTH` in both frames (DROID).
        Ji: ``(E, h, w, 2, D)`` Jacobian w.r.t. a left perturbation of pose ``ii`` (or ``None``).
        Jj: ``(E, h, w, 2, D)`` Jacobian w.r.t. a left perturbation of pose ``jj`` (or ``None``).
        Jz: ``(E, h, w, 2, 1)`` Jacobian w.r.t. the inverse depth of frame ``ii`` (or ``None``).
    """

    coords: torch.Tensor
    valid: torch.Tensor
    Ji: Optional[torch.Tensor] = None
    Jj: Optional[torch.Tensor] = None
    Jz: Optional[torch.Tensor] = None


# ----------------------------------------------------------------------------------------------
# pixel grids, back-projection, projection
# ----------------------------------------------------------------------------------------------
def coords_grid(h: int, w: int, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """Pixel coordinates of an ``h x w`` image.

    Returns:
        ``(h, w, 2)`` with ``grid[y, x] = [x, y]``.
    """
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=dtype, device=device), torch.arange(w, dtype=dtype, device=device), indexing="ij"
    )
    return torch.stack([xs, ys], dim=-1)


def sample_at_pixels(x: torch.Tensor, coords: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """``grid_sample`` of maps at pixel coordinates (pixel centres at integers), zero outside.

    Args:
        x: ``(E, C, h, w)`` maps to sample.
        coords: ``(E, h', w', 2)`` sampling positions (x, y) in pixels of ``x``.
        mode: ``grid_sample``'s ``"bilinear"`` or ``"nearest"``.
    Returns:
        ``(E, C, h', w')``.
    """
    h, w = x.shape[-2:]
    # align_corners=False normalisation of pixel coordinates: exact for any size, including 1.
    gx = (2.0 * coords[..., 0] + 1.0) / w - 1.0
    gy = (2.0 * coords[..., 1] + 1.0) / h - 1.0
    grid = torch.stack([gx, gy], dim=-1).to(x.dtype)
    return torch.nn.functional.grid_sample(x, grid, mode=mode, padding_mode="zeros", align_corners=False)


def _check_intrinsics(intrinsics: torch.Tensor) -> None:
    if intrinsics.shape[-1] != 4:
        raise ValueError(f"intrinsics must be (..., 4) [fx, fy, cx, cy], got shape {tuple(intrinsics.shape)}")


def backproject(disps: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Homogeneous points of every pixel.

    Args:
        disps: ``(..., h, w)`` inverse depths.
        intrinsics: ``(..., 4)`` ``[fx, fy, cx, cy]`` (leading dims broadcast with those of ``disps``).
    Returns:
        ``(..., h, w, 4)`` points ``[(x - cx) / fx, (y - cy) / fy, 1, disp]``.
    """
    _check_intrinsics(intrinsics)
    h, w = disps.shape[-2:]
    grid = coords_grid(h, w, dtype=disps.dtype, device=disps.device)
    fx, fy, cx, cy = (intrinsics[..., k, None, None] for k in range(4))
    X = (grid[..., 0] - cx) / fx
    Y = (grid[..., 1] - cy) / fy
    X, Y, D = torch.broadcast_tensors(X, Y, disps)
    return torch.stack([X, Y, torch.ones_like(D), D], dim=-1)


def _clamped_inverse_depth(Z: torch.Tensor):
    """``(Zc, clamped)``: DROID's ``Z < 0.5 * MIN_DEPTH -> 1`` replacement and its mask."""
    clamped = Z < Z_CLAMP
    return torch.where(clamped, torch.ones_like(Z), Z), clamped


def project(X: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Pinhole projection of homogeneous (or Euclidean) points.

    Args:
        X: ``(..., 4)`` homogeneous ``[X, Y, Z, W]`` or ``(..., 3)`` points (only ``X, Y, Z`` are used).
        intrinsics: ``(..., 4)`` broadcastable against ``X.shape[:-1]`` (e.g. ``K[:, None, None]``
            for ``X (E, h, w, 4)``).
    Returns:
        ``(..., 2)`` pixel coordinates ``[fx X / Z + cx, fy Y / Z + cy]``; depths below
        ``0.5 * MIN_DEPTH`` are replaced by 1 as in DROID (such points are never valid).
    """
    _check_intrinsics(intrinsics)
    Zc, _ = _clamped_inverse_depth(X[..., 2])
    d = 1.0 / Zc
    x = intrinsics[..., 0] * X[..., 0] * d + intrinsics[..., 2]
    y = intrinsics[..., 1] * X[..., 1] * d + intrinsics[..., 3]
    return torch.stack([x, y], dim=-1)


def _point_jacobians(X1: torch.Tensor, intrinsics: torch.Tensor, t: torch.Tensor, sim3: bool):
    """Closed-form ``Jj = Jproj @ Jact (..., 2, D)`` and ``Jz = Jproj @ [t, 1] (..., 2, 1)``.

    ``Jproj = [[fx d, 0, fx X dZ, 0], [0, fy d, fy Y dZ, 0]]`` with ``d = 1 / Z`` and
    ``dZ = -d^2`` (0 where DROID's clamp replaced Z: exact for the clamped projection),
    ``Jact = [W I, -[xyz]x (, xyz)]`` (rows X, Y, Z; the W row is zero).

    Args:
        X1: ``(..., 4)`` transformed homogeneous points; intrinsics: ``(..., 4)`` broadcastable;
        t: ``(..., 3)`` translation of the transform (broadcastable).
    """
    X, Y, Z, W = X1.unbind(-1)
    Zc, clamped = _clamped_inverse_depth(Z)
    d = 1.0 / Zc
    dZ = torch.where(clamped, torch.zeros_like(d), -d * d)
    fx, fy = intrinsics[..., 0], intrinsics[..., 1]
    fxd, fyd = fx * d, fy * d
    Xd, Yd = fx * X * dZ, fy * Y * dZ  # fx d(X/Z)/dZ, fy d(Y/Z)/dZ
    D = 7 if sim3 else 6
    # written entry by entry into one buffer (no per-row stacks); CopySlices keeps autograd exact
    Jj = torch.zeros(X.shape + (2, D), dtype=X.dtype, device=X.device)
    Jj[..., 0, 0] = fxd * W
    Jj[..., 0, 2] = Xd * W
    Jj[..., 0, 3] = Xd * Y
    Jj[..., 0, 4] = fxd * Z - Xd * X
    Jj[..., 0, 5] = -fxd * Y
    Jj[..., 1, 1] = fyd * W
    Jj[..., 1, 2] = Yd * W
    Jj[..., 1, 3] = Yd * Y - fyd * Z
    Jj[..., 1, 4] = -Yd * X
    Jj[..., 1, 5] = fyd * X
    if sim3:
        Jj[..., 0, 6] = fxd * X + Xd * Z
        Jj[..., 1, 6] = fyd * Y + Yd * Z
    tx, ty, tz = t[..., 0], t[..., 1], t[..., 2]
    Jz = torch.stack([fxd * tx + Xd * tz, fyd * ty + Yd * tz], dim=-1)[..., None]
    return Jj, Jz


# ----------------------------------------------------------------------------------------------
# reprojection
# ----------------------------------------------------------------------------------------------
def _translation_only(G: torch.Tensor) -> torch.Tensor:
    """Keep the translation of ``G (..., 7|8)``; identity rotation (and unit scale)."""
    rest = torch.zeros_like(G[..., 3:])
    rest[..., 3] = 1.0  # qw
    if G.shape[-1] == lie.SIM3_DIM:
        rest[..., 4] = 1.0  # s
    return torch.cat([G[..., :3], rest], dim=-1)


def _transform_points(G: torch.Tensor, X0: torch.Tensor) -> torch.Tensor:
    """``lie.act(G[:, None, None], X0)`` for ``G (E, 7|8)``, ``X0 (E, h, w, 4)`` -> ``(E, h, w, 4)``.

    The same ``[s R xyz + t W, W]``, computed with one rotation matrix per edge and one batched
    matrix product (``baddbmm``) instead of per-pixel quaternion cross products.
    """
    E, h, w, _ = X0.shape
    t, q = G[:, :3], G[:, 3:7]
    R = lie.quat_to_matrix(q)  # (E, 3, 3)
    if G.shape[-1] == lie.SIM3_DIM:
        R = R * G[:, 7:8, None]
    xyz = X0[..., :3].reshape(E, h * w, 3)
    W = X0[..., 3:].reshape(E, h * w, 1)
    out = torch.baddbmm(W * t[:, None, :], xyz, R.transpose(1, 2))  # W t + (R xyz)^T
    return torch.cat([out, W], dim=-1).reshape(E, h, w, 4)


def _check_reproject_inputs(poses_cw, disps, intrinsics, ii, jj) -> None:
    if poses_cw.dim() != 2 or poses_cw.shape[-1] not in (lie.SE3_DIM, lie.SIM3_DIM):
        raise ValueError(f"poses_cw must be (N, 7) or (N, 8), got shape {tuple(poses_cw.shape)}")
    N = poses_cw.shape[0]
    if disps.dim() != 3 or disps.shape[0] != N:
        raise ValueError(f"disps must be (N={N}, h, w), got shape {tuple(disps.shape)}")
    if intrinsics.shape != (N, 4):
        raise ValueError(f"intrinsics must be (N={N}, 4), got shape {tuple(intrinsics.shape)}")
    if ii.shape != jj.shape or ii.dim() != 1:
        raise ValueError(f"ii and jj must be (E,) of equal length, got {tuple(ii.shape)} and {tuple(jj.shape)}")


def reproject(
    poses_cw: torch.Tensor,
    disps: torch.Tensor,
    intrinsics: torch.Tensor,
    ii: torch.Tensor,
    jj: torch.Tensor,
    jacobian: bool = False,
    translation_only: bool = False,
    jacobian_i: bool = True,
) -> Reprojection:
    """Reproject every pixel of frames ``ii`` into frames ``jj``.

    Args:
        poses_cw: ``(N, 7|8)`` world-to-camera SE3 / Sim3 poses.
        disps: ``(N, h, w)`` inverse depths.
        intrinsics: ``(N, 4)`` ``[fx, fy, cx, cy]`` at the resolution of ``disps``.
        ii: ``(E,)`` source frame of each edge (long).
        jj: ``(E,)`` target frame of each edge (long).
        jacobian: also return ``Ji, Jj (E, h, w, 2, D)`` and ``Jz (E, h, w, 2, 1)``
            (``D = 6`` SE3, ``7`` Sim3).
        translation_only: use only the translation of ``G_ij`` (DROID's "translation-only" flow);
            Jacobians are not available in this mode.
        jacobian_i: with ``jacobian``, also form ``Ji`` (``False``: ``Ji`` is ``None``; the BA
            derives everything about pose ``i`` from ``Jj`` and ``Ad(G_ij)`` instead).
    Returns:
        :class:`Reprojection` ``(coords (E, h, w, 2), valid (E, h, w), Ji, Jj, Jz)``.
    """
    _check_reproject_inputs(poses_cw, disps, intrinsics, ii, jj)
    if jacobian and translation_only:
        raise ValueError("reproject: Jacobians are only defined for the full motion (translation_only=False)")
    sim3 = poses_cw.shape[-1] == lie.SIM3_DIM
    Gij = lie.mul(poses_cw[jj], lie.inv(poses_cw[ii]))  # (E, 7|8)
    if translation_only:
        Gij = _translation_only(Gij)
    X0 = backproject(disps[ii], intrinsics[ii])  # (E, h, w, 4)
    X1 = _transform_points(Gij, X0)  # (E, h, w, 4)
    Kj = intrinsics[jj][:, None, None]  # (E, 1, 1, 4)
    coords = project(X1, Kj)
    valid = ((X1[..., 2] > MIN_DEPTH) & (X0[..., 2] > MIN_DEPTH)).to(disps.dtype)
    if not jacobian:
        return Reprojection(coords, valid)

    Jj, Jz = _point_jacobians(X1, Kj, Gij[:, None, None, :3], sim3)  # (E, h, w, 2, D), (E, h, w, 2, 1)
    E, h, w = X1.shape[:3]
    D = Jj.shape[-1]
    # row vectors: Ji = -Jj Ad(G_ij), one (D, D) adjoint per edge
    Ji = None
    if jacobian_i:
        Ji = -(Jj.reshape(E, h * w * 2, D) @ lie.adjoint_matrix(Gij)).reshape(E, h, w, 2, D)
    return Reprojection(coords, valid, Ji, Jj, Jz)


class PlanarLinearization(NamedTuple):
    """Output of :func:`reproject_planar`: reprojection and Jacobians as contiguous pixel planes.

    ``HW = h * w`` pixels are the last (contiguous) axis, so that every entry of the Jacobians is
    one dense plane: the BA's products and sums then run over contiguous memory instead of the
    stride-``2 D`` last axes of :class:`Reprojection` (measured on CPU, one thread, same process,
    float32, 66 edges of a 23 x 77 grid as in the KITTI window: :func:`stvo.geom.ba.linearize`
    1.35-1.47x faster, two iterations of :func:`stvo.geom.ba.dense_ba` 1.24-1.57x).

    Attributes:
        coords: ``(E, 2, HW)`` pixel coordinates ``[x, y]`` in frame ``jj``.
        valid: ``(E, HW)`` float in ``{0, 1}`` (as :attr:`Reprojection.valid`).
        Jj: ``(E, D, 2, HW)``: ``Jj[e, k, c, p]`` = d coordinate ``c`` / d left perturbation ``k``
            of pose ``jj`` (the transpose of :attr:`Reprojection.Jj`).
        Jz: ``(E, 2, HW)`` d coordinates / d inverse depth of frame ``ii``.
        Gij: ``(E, 7|8)`` relative poses ``T_jj T_ii^-1``.
    """

    coords: torch.Tensor
    valid: torch.Tensor
    Jj: torch.Tensor
    Jz: torch.Tensor
    Gij: torch.Tensor


def reproject_planar(
    poses_cw: torch.Tensor,
    disps: torch.Tensor,
    intrinsics: torch.Tensor,
    ii: torch.Tensor,
    jj: torch.Tensor,
) -> PlanarLinearization:
    """:func:`reproject` with ``jacobian=True, jacobian_i=False`` in the planar layout of the BA.

    The same values as :func:`reproject` (same formulas, DROID's depth clamp and validity), laid
    out with the pixels last: see :class:`PlanarLinearization`.

    Args: as :func:`reproject`.
    """
    _check_reproject_inputs(poses_cw, disps, intrinsics, ii, jj)
    sim3 = poses_cw.shape[-1] == lie.SIM3_DIM
    E = ii.shape[0]
    h, w = disps.shape[-2:]
    HW = h * w
    dtype, device = disps.dtype, disps.device
    Gij = lie.mul(poses_cw[jj], lie.inv(poses_cw[ii]))  # (E, 7|8)
    Ki, Kj = intrinsics[ii], intrinsics[jj]  # (E, 4)
    grid = coords_grid(h, w, dtype=dtype, device=device).reshape(HW, 2)
    x0 = (grid[None, :, 0] - Ki[:, 2:3]) / Ki[:, 0:1]  # (E, HW)
    y0 = (grid[None, :, 1] - Ki[:, 3:4]) / Ki[:, 1:2]
    W = disps[ii].reshape(E, HW)
    R = lie.quat_to_matrix(Gij[:, 3:7])  # (E, 3, 3)
    if sim3:
        R = R * Gij[:, 7:8, None]
    t = Gij[:, :3]
    # X1 = R [x0, y0, 1] + t W, as three planes (E, HW)
    P0 = torch.stack([x0, y0, torch.ones_like(x0)], dim=1)  # (E, 3, HW)
    X1 = torch.baddbmm(t[:, :, None] * W[:, None, :], R, P0)  # (E, 3, HW)
    X, Y, Z = X1.unbind(1)
    Zc, clamped = _clamped_inverse_depth(Z)
    d = 1.0 / Zc
    fx, fy, cx, cy = (Kj[:, k:k + 1] for k in range(4))
    coords = torch.stack([fx * X * d + cx, fy * Y * d + cy], dim=1)  # (E, 2, HW)
    valid = (Z > MIN_DEPTH).to(dtype)  # the source point's homogeneous depth is 1 > MIN_DEPTH
    dZ = torch.where(clamped, torch.zeros_like(d), -d * d)
    fxd, fyd = fx * d, fy * d
    Xd, Yd = fx * X * dZ, fy * Y * dZ
    zero = torch.zeros_like(d)
    # rows (x, y) of [W I, -[xyz]x (, xyz)] through the projection, as in _point_jacobians
    cols = [
        (fxd * W, zero),
        (zero, fyd * W),
        (Xd * W, Yd * W),
        (Xd * Y, Yd * Y - fyd * Z),
        (fxd * Z - Xd * X, -Yd * X),
        (-fxd * Y, fyd * X),
    ]
    if sim3:
        cols.append((fxd * X + Xd * Z, fyd * Y + Yd * Z))
    Jj = torch.stack([p for c in cols for p in c], dim=1).view(E, len(cols), 2, HW)  # (E, D, 2, HW)
    tx, ty, tz = (t[:, k:k + 1] for k in range(3))
    Jz = torch.stack([fxd * tx + Xd * tz, fyd * ty + Yd * tz], dim=1)  # (E, 2, HW)
    return PlanarLinearization(coords, valid, Jj, Jz, Gij)


def induced_flow(
    poses_cw: torch.Tensor,
    disps: torch.Tensor,
    intrinsics: torch.Tensor,
    ii: torch.Tensor,
    jj: torch.Tensor,
    translation_only: bool = False,
):
    """Optical flow induced by poses and depths (DROID ``induced_flow``).

    Args: as :func:`reproject`.
    Returns:
        ``(flow (E, h, w, 2), valid (E, h, w))`` with ``flow = coords - grid``.
    """
    out = reproject(poses_cw, disps, intrinsics, ii, jj, translation_only=translation_only)
    h, w = disps.shape[-2:]
    grid = coords_grid(h, w, dtype=disps.dtype, device=disps.device)
    return out.coords - grid, out.valid


def _frame_distance_oneway(poses_cw, disps, intrinsics, ii, jj, beta: float) -> torch.Tensor:
    h, w = disps.shape[-2:]

    def summed(translation_only: bool):
        flow, valid = induced_flow(poses_cw, disps, intrinsics, ii, jj, translation_only=translation_only)
        mag = torch.where(valid > 0, flow.norm(dim=-1), torch.zeros_like(valid))
        return mag.sum(dim=(-2, -1)), valid.sum(dim=(-2, -1))

    # a term whose weight is 0 (beta = 1: full motion only; beta = 0: translation only) is not computed
    parts = [(wt, summed(t)) for wt, t in ((beta, False), (1.0 - beta, True)) if wt != 0.0]
    acc = sum(wt * a for wt, (a, _) in parts)
    cnt = sum(wt * c for wt, (_, c) in parts)
    total = float(h * w)  # beta * hw + (1 - beta) * hw
    far = torch.full_like(acc, FRAME_DISTANCE_FAR)
    ok = cnt / total >= FRAME_DISTANCE_MIN_VALID
    return torch.where(ok, acc / cnt.clamp(min=1.0), far)


def frame_distance(
    poses_cw: torch.Tensor,
    disps: torch.Tensor,
    intrinsics: torch.Tensor,
    ii: torch.Tensor,
    jj: torch.Tensor,
    beta: float = 0.5,
    bidirectional: bool = True,
) -> torch.Tensor:
    """DROID's frame distance: mean induced-flow magnitude (pixels at the resolution of ``disps``).

    Per edge, over pixels with valid reprojection: ``beta * |flow(full motion)| +
    (1 - beta) * |flow(translation only)|``, normalised by the (beta-weighted) valid count; if fewer
    than 75 % of the weighted reprojections are valid the distance is 1000 (DROID
    ``frame_distance_kernel``). With ``bidirectional`` (the default of DROID's
    ``DepthVideo.distance``) the result is ``0.5 * (d(i, j) + d(j, i))``.

    Args: as :func:`reproject`; ``beta`` weights the full-motion term.
    Returns:
        ``(E,)`` distances.
    """
    d = _frame_distance_oneway(poses_cw, disps, intrinsics, ii, jj, beta)
    if bidirectional:
        d = 0.5 * (d + _frame_distance_oneway(poses_cw, disps, intrinsics, jj, ii, beta))
    return d


# ----------------------------------------------------------------------------------------------
# intrinsics helpers (torch tensors or numpy arrays of shape (..., 4))
# ----------------------------------------------------------------------------------------------
def _stack(K, parts):
    if isinstance(K, np.ndarray):
        return np.stack(parts, axis=-1)
    return torch.stack(parts, dim=-1)


def _as_array(K):
    if isinstance(K, (np.ndarray, torch.Tensor)):
        return K
    return np.asarray(K, dtype=np.float64)


def scale_intrinsics(K, sx: float, sy: Optional[float] = None):
    """Intrinsics after resizing the image by ``(sx, sy)`` (``new_size / old_size``).

    Exact for ``cv2.resize`` (and any resize that maps pixel centres by the half-pixel rule
    ``x' = (x + 0.5) s - 0.5``): ``fx sx, fy sy, (cx + 0.5) sx - 0.5, (cy + 0.5) sy - 0.5``.

    Args:
        K: ``(..., 4)`` ``[fx, fy, cx, cy]`` (torch tensor or numpy array).
        sx: horizontal scale ``new_w / old_w``.
        sy: vertical scale ``new_h / old_h`` (default ``sx``).
    Returns:
        ``(..., 4)`` of the same type.
    """
    K = _as_array(K)
    sy = sx if sy is None else sy
    fx, fy, cx, cy = (K[..., k] for k in range(4))
    return _stack(K, [fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5])


def crop_intrinsics(K, x0: float, y0: float):
    """Intrinsics after cropping the image at top-left pixel ``(x0, y0)``: ``cx - x0, cy - y0``.

    Args:
        K: ``(..., 4)`` (torch tensor or numpy array).
    Returns:
        ``(..., 4)`` of the same type.
    """
    K = _as_array(K)
    fx, fy, cx, cy = (K[..., k] for k in range(4))
    return _stack(K, [fx, fy, cx - x0, cy - y0])


def downsample_intrinsics(K, factor: int = FEATURE_DOWNSAMPLE):
    """DROID's feature-map convention: intrinsics divided by ``factor`` (8), no half-pixel shift.

    Args:
        K: ``(..., 4)`` (torch tensor or numpy array).
    Returns:
        ``(..., 4)`` ``K / factor``.
    """
    K = _as_array(K)
    return K / factor
