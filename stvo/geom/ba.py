"""Dense differentiable bundle adjustment over keyframe poses and per-pixel inverse depths (DROID's DBA).

Problem: ``N`` keyframes with world-to-camera poses ``poses_cw (N, 7|8)`` (SE3, or Sim3 for 7-DoF
scale-drift correction: the pose size is the flag) and inverse depths ``disps (N, h, w)``; ``E``
edges ``ii -> jj`` with flow targets ``targets (E, h, w, 2)`` (pixel coordinates in frame ``jj``) and
confidences ``weights (E, h, w, 2)``; damping ``eta (N, h, w)`` of the inverse depths. One
Gauss-Newton / Levenberg-Marquardt iteration minimises

    sum_e sum_px  0.001 * valid * weight * |target - reproject(T_jj T_ii^-1, disp_ii)|^2

linearised with the analytic Jacobians of :mod:`stvo.geom.projective`:

* pose blocks ``H (P, P, D, D)`` and gradient ``v (P, D)`` of the ``P = t1 - t0`` free poses,
  accumulated per edge pair with a scatter-sum (:func:`scatter_sum`; poses outside ``[t0, t1)`` are fixed);
* pose / depth coupling ``E``: one ``(HW, D)`` block per (free pose, depth frame) pair that shares an
  edge; the depth frames are ``unique(ii)``;
* inverse-depth diagonal ``C = sum w Jz^2 + eta + 1e-7`` (DROID), eliminated by the Schur complement
  ``S = H + damping - E C^-1 E^T``, ``S dx = v - E C^-1 w``, ``dz = C^-1 (w - E^T dx)``;
* DROID's damping ``H <- H + ep I + lm diag(H)`` (training ``BA`` of DROID, ep = 0.1, lm = 1e-4);
* Cholesky (``torch.linalg.cholesky_ex``) with a safe fallback: a failed or non-finite solve gives
  a zero pose step, never NaN;
* left retraction ``T <- Exp(dx) T`` (:func:`stvo.geom.lie.retr`), ``disp <- max(disp + dz, 0.001)``.

Everything is vectorised over edges and pixels (a Python loop runs over BA iterations only) and
out-of-place, so gradients flow from the outputs to ``targets``, ``weights``, ``eta`` (and the
inputs). Non-finite targets / weights / eta are masked out (zero weight) instead of propagating.

For the exactness test and the benchmark, :func:`dense_ba_full_system` solves the same steps with the
full, un-reduced normal equations (poses and all depths) assembled densely.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Optional, Tuple

import numpy as np
import torch

from stvo.geom import lie
from stvo.geom import projective


@dataclass
class BAConfig:
    """Constants of the dense BA; the defaults are DROID's.

    Attributes:
        weight_scale: DROID: ``w = 0.001 * weight`` (``geom/ba.py`` and the CUDA kernel).
        ep: DROID ``schur_solve``: constant added to the pose diagonal (``ep * I``).
        lm: DROID ``schur_solve``: Levenberg-Marquardt factor on the pose diagonal (``lm * diag(H)``).
        depth_eps: DROID: ``C = sum w Jz^2 + eta + 1e-7`` keeps the depth diagonal invertible.
        min_disp: DROID: inverse depths are clamped to ``>= 0.001`` after each update.
        max_disp: DROID training resets inverse depths above 10 to 0 (then clamped to ``min_disp``);
            ``None`` (the inference behaviour) disables the reset.
        depth_damping_decay: multiply ``eta`` by this factor after every iteration (1.0 = DROID:
            constant damping). Lets a caller run many iterations with a damping that fades, e.g.
            for offline refinement; the frontend keeps DROID's constant damping.
        lm_decay: multiply ``lm`` and ``ep`` by this factor after every iteration (1.0 = DROID).
    """

    weight_scale: float = 1e-3
    ep: float = 0.1
    lm: float = 1e-4
    depth_eps: float = 1e-7
    min_disp: float = 1e-3
    max_disp: Optional[float] = None
    depth_damping_decay: float = 1.0
    lm_decay: float = 1.0


class NormalEquations(NamedTuple):
    """Linearised BA problem in block form (all tensors are new, differentiable).

    Attributes:
        H: ``(P, P, D, D)`` pose blocks (undamped) of the free poses ``t0 .. t1-1``.
        v: ``(P, D)`` pose gradient ``J^T W r``.
        Eb: ``(B, HW, D)`` non-zero pose / depth coupling blocks (``E[p, m] = Eb[b]^T``).
        block_pose: ``(B,)`` free-pose index ``p`` of each block.
        block_depth: ``(B,)`` depth-frame index ``m`` (into ``kx``) of each block.
        C: ``(M, HW)`` inverse-depth diagonal including ``eta + depth_eps``.
        w: ``(M, HW)`` inverse-depth gradient.
        kx: ``(M,)`` frame index of each depth variable (``unique(ii)``).
    """

    H: torch.Tensor
    v: torch.Tensor
    Eb: torch.Tensor
    block_pose: torch.Tensor
    block_depth: torch.Tensor
    C: torch.Tensor
    w: torch.Tensor
    kx: torch.Tensor


# ----------------------------------------------------------------------------------------------
# input checks and sanitising
# ----------------------------------------------------------------------------------------------
def _as_index(idx, name: str, device: torch.device) -> torch.Tensor:
    """Edge indices as an int64 tensor on ``device``.

    Args:
        idx: ``(E,)`` integer tensor (any integer dtype, any device), numpy array or sequence of ints.
    Returns:
        ``(E,)`` ``torch.long`` on ``device`` (the poses' device, so CUDA poses take CPU indices).
    """
    if not isinstance(idx, torch.Tensor):
        arr = np.asarray(idx)
        idx = torch.as_tensor(arr.astype(np.int64) if arr.size == 0 else arr)  # [] is float64 in numpy
    if idx.dtype.is_floating_point or idx.dtype.is_complex or idx.dtype == torch.bool:
        raise TypeError(f"{name} must hold integer indices, got dtype {idx.dtype}")
    return idx.to(device=device, dtype=torch.long)


def _check_inputs(poses_cw, disps, intrinsics, targets, weights, eta, ii, jj) -> None:
    if poses_cw.dim() != 2 or poses_cw.shape[-1] not in (lie.SE3_DIM, lie.SIM3_DIM):
        raise ValueError(f"poses_cw must be (N, 7) or (N, 8), got {tuple(poses_cw.shape)}")
    N = poses_cw.shape[0]
    if disps.dim() != 3 or disps.shape[0] != N:
        raise ValueError(f"disps must be (N={N}, h, w), got {tuple(disps.shape)}")
    h, w = disps.shape[-2:]
    E = ii.shape[0]
    if intrinsics.shape != (N, 4):
        raise ValueError(f"intrinsics must be (N={N}, 4), got {tuple(intrinsics.shape)}")
    if ii.dim() != 1 or jj.shape != ii.shape:
        raise ValueError(f"ii and jj must be (E,) of equal length, got {tuple(ii.shape)}, {tuple(jj.shape)}")
    for name, t in (("targets", targets), ("weights", weights)):
        if t.shape != (E, h, w, 2):
            raise ValueError(f"{name} must be (E={E}, h={h}, w={w}, 2), got {tuple(t.shape)}")
    if eta is not None and eta.shape != (N, h, w):
        raise ValueError(f"eta must be (N={N}, h={h}, w={w}), got {tuple(eta.shape)}")


def _sanitise(targets, weights, ii, jj):
    """Zero weight (and a finite dummy target) where a target or weight is not finite, or ii == jj."""
    target_ok = torch.isfinite(targets).all(dim=-1, keepdim=True)  # (E, h, w, 1)
    weight_ok = target_ok & torch.isfinite(weights) & (ii != jj)[:, None, None, None]
    targets = torch.where(target_ok, targets, torch.zeros_like(targets))
    weights = torch.where(weight_ok, weights, torch.zeros_like(weights))
    return targets, weights


def scatter_sum(src: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    """``out[k] = sum_{i: index[i] == k} src[i]`` for ``src (n_in, ...)``, ``index (n_in,)``; ``out (n, ...)``.

    Entries with an index outside ``[0, n)`` (e.g. -1 for fixed poses) are dropped. Written as a
    product with a one-hot ``(n, n_in)`` matrix: deterministic on every device, differentiable, and
    on CPU several times faster than ``index_add`` for the few, large rows of BA blocks.
    """
    tail = tuple(src.shape[1:])
    onehot = (torch.arange(n, device=index.device)[:, None] == index[None, :]).to(src.dtype)
    flat = src.reshape(src.shape[0], int(np.prod(tail)) if tail else 1)
    return (onehot @ flat).reshape((n,) + tail)


def _free_index(idx: torch.Tensor, t0: int, t1: int) -> torch.Tensor:
    """Free-pose index ``idx - t0`` for ``t0 <= idx < t1``, else -1."""
    inside = (idx >= t0) & (idx < t1)
    return torch.where(inside, idx - t0, torch.full_like(idx, -1))


# ----------------------------------------------------------------------------------------------
# linearisation
# ----------------------------------------------------------------------------------------------
def linearize(
    poses_cw: torch.Tensor,
    disps: torch.Tensor,
    intrinsics: torch.Tensor,
    targets: torch.Tensor,
    weights: torch.Tensor,
    eta: Optional[torch.Tensor],
    ii: torch.Tensor,
    jj: torch.Tensor,
    t0: int,
    t1: int,
    config: BAConfig,
    with_depth: bool = True,
) -> NormalEquations:
    """Build the block normal equations of one Gauss-Newton iteration.

    Args:
        poses_cw: ``(N, 7|8)``; disps: ``(N, h, w)``; intrinsics: ``(N, 4)``;
        targets, weights: ``(E, h, w, 2)`` (already sanitised); eta: ``(N, h, w)`` or ``None``;
        ii, jj: ``(E,)``; t0, t1: free poses ``[t0, t1)`` (already clipped to ``[0, N]``).
        with_depth: also build the depth blocks (``False`` for motion-only BA).
    Returns:
        :class:`NormalEquations` (undamped pose blocks).
    """
    E = ii.shape[0]
    h, w = disps.shape[-2:]
    HW = h * w
    P = t1 - t0
    rp = projective.reproject_planar(poses_cw, disps, intrinsics, ii, jj)
    D = rp.Jj.shape[1]
    # planar layout (pixels last, see projective.PlanarLinearization): r, wt (E, 2, HW)
    r = targets.reshape(E, HW, 2).transpose(1, 2) - rp.coords
    wt = config.weight_scale * rp.valid[:, None, :] * weights.reshape(E, HW, 2).transpose(1, 2)
    ok = torch.isfinite(r).all(dim=1, keepdim=True)
    r = torch.where(ok, r, torch.zeros_like(r))
    wt = torch.where(ok, wt, torch.zeros_like(wt))

    # Everything about pose i follows from pose j through the adjoint: Ji = -Jj Ad(G_ij), hence
    # Hii = Ad^T Hjj Ad, Hij = -Ad^T Hjj, vi = -Ad^T vj, Ei = -Ej Ad (DROID's CUDA kernel forms
    # Ji per pixel instead).
    Ad = lie.adjoint_matrix(rp.Gij)  # (E, D, D)
    AdT = Ad.transpose(1, 2)
    Jj = rp.Jj.reshape(E, D, 2 * HW)
    wJj = Jj * wt.reshape(E, 1, 2 * HW)  # (E, D, 2HW)
    Hjj = wJj @ Jj.transpose(1, 2)  # (E, D, D)
    vj = (wJj @ r.reshape(E, 2 * HW, 1))[..., 0]  # (E, D)
    Hij = -(AdT @ Hjj)
    Hii = -(Hij @ Ad)
    vi = -(AdT @ vj[..., None])[..., 0]

    fi, fj = _free_index(ii, t0, t1), _free_index(jj, t0, t1)
    dtype, device = disps.dtype, disps.device
    # pose blocks: (fi,fi) Hii, (fi,fj) Hij, (fj,fi) Hij^T, (fj,fj) Hjj
    rows = torch.cat([fi, fi, fj, fj])
    cols = torch.cat([fi, fj, fi, fj])
    blocks = torch.cat([Hii, Hij, Hij.transpose(1, 2), Hjj])
    pair = torch.where((rows >= 0) & (cols >= 0), rows * P + cols, torch.full_like(rows, -1))
    H = scatter_sum(blocks, pair, P * P).view(P, P, D, D)
    v = scatter_sum(torch.cat([vi, vj]), torch.cat([fi, fj]), P)

    kx, kk = torch.unique(ii, return_inverse=True)
    M = kx.shape[0]
    if not with_depth:
        empty = torch.zeros(0, HW, D, dtype=dtype, device=device)
        none = torch.zeros(0, dtype=torch.long, device=device)
        return NormalEquations(H, v, empty, none, none, torch.ones(M, HW, dtype=dtype, device=device),
                               torch.zeros(M, HW, dtype=dtype, device=device), kx)

    Jz = rp.Jz  # (E, 2, HW)
    wJz = wt * Jz
    Ck = (wJz * Jz).sum(1)  # (E, HW)
    wk = (wJz * r).sum(1)
    # per-pixel coupling of the edge's two poses with the depth of frame ii, planar (E, D, HW)
    Ej = (rp.Jj * wJz[:, None]).sum(2)
    Ei = -(AdT @ Ej)

    C = scatter_sum(Ck, kk, M)
    wz = scatter_sum(wk, kk, M)
    if eta is not None:
        eta_k = eta[kx].reshape(M, HW)
        C = C + torch.where(torch.isfinite(eta_k), eta_k, torch.zeros_like(eta_k))
    C = C + config.depth_eps

    # coupling blocks keyed by (depth frame m, free pose p), sorted by m so that the blocks of one
    # depth frame are contiguous (used by the Schur complement)
    Pk = max(P, 1)
    key_i = torch.where(fi >= 0, kk * Pk + fi, torch.full_like(fi, -1))
    key_j = torch.where(fj >= 0, kk * Pk + fj, torch.full_like(fj, -1))
    keys = torch.cat([key_i, key_j])
    ukey, inv = torch.unique(keys[keys >= 0], return_inverse=True)
    B = ukey.shape[0]
    slot = torch.full_like(keys, -1)
    slot[keys >= 0] = inv
    # (B, HW, D) as a transposed view of the planar (B, D, HW) blocks
    Eb = (scatter_sum(Ei, slot[:E], B) + scatter_sum(Ej, slot[E:], B)).transpose(1, 2)
    block_depth = torch.div(ukey, Pk, rounding_mode="floor")
    block_pose = ukey - block_depth * Pk
    return NormalEquations(H, v, Eb, block_pose, block_depth, C, wz, kx)


# ----------------------------------------------------------------------------------------------
# solvers
# ----------------------------------------------------------------------------------------------
def _damp(H: torch.Tensor, ep: float, lm: float) -> torch.Tensor:
    """``(P, P, D, D) -> (P*D, P*D)`` with DROID's damping ``H + ep I + lm diag(H)``."""
    P, _, D, _ = H.shape
    A = H.permute(0, 2, 1, 3).reshape(P * D, P * D)
    diag = torch.diagonal(A)
    return A + torch.diag_embed(ep + lm * diag)


def _safe_cholesky_solve(A: torch.Tensor, b: torch.Tensor, symmetrize: bool = True) -> torch.Tensor:
    """Solve ``A x = b`` (``(n, n)``, ``(n,)``) by Cholesky; zero where it fails (never NaN).

    ``symmetrize`` averages ``A`` with its transpose first (rounding of the Schur product).
    """
    if A.shape[0] == 0:
        return torch.zeros_like(b)
    if symmetrize:
        A = 0.5 * (A + A.transpose(0, 1))
    if not bool(torch.isfinite(A).all()) or not bool(torch.isfinite(b).all()):
        return torch.zeros_like(b)
    L, info = torch.linalg.cholesky_ex(A)
    if int(info) != 0:
        return torch.zeros_like(b)
    x = torch.cholesky_solve(b[:, None], L)[:, 0]
    if not bool(torch.isfinite(x).all()):
        return torch.zeros_like(b)
    return x


def schur_solve(neq: NormalEquations, ep: float, lm: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """Solve the damped system by eliminating the inverse depths (Schur complement).

    Args:
        neq: :class:`NormalEquations`.
        ep, lm: DROID's pose damping.
    Returns:
        ``(dx (P, D), dz (M, HW))``.
    """
    H, v, Eb, bp, bm, C, w, _ = neq
    P, D = v.shape
    M, HW = C.shape
    Q = 1.0 / C  # (M, HW)
    A = _damp(H, ep, lm)  # (P*D, P*D)
    b = v.reshape(-1)
    nB = Eb.shape[0]
    if nB > 0 and P > 0:
        # group the blocks of each depth frame into a padded stack (M, L, HW, D)
        counts = torch.bincount(bm, minlength=M)
        L = int(counts.max())
        offsets = torch.cumsum(counts, 0) - counts
        slot = torch.arange(nB, device=bm.device) - offsets[bm]
        Epad = torch.zeros(M, L, D, HW, dtype=Eb.dtype, device=Eb.device).index_put((bm, slot), Eb.transpose(1, 2))
        ppad = torch.full((M, L), -1, dtype=torch.long, device=bm.device).index_put((bm, slot), bp)
        Ef = Epad.reshape(M, L * D, HW)  # (M, L*D, HW)
        QEf = Ef * Q[:, None, :]
        SE = (QEf @ Ef.transpose(1, 2)).view(M, L, D, L, D).permute(0, 1, 3, 2, 4)  # (M, L, L, D, D)
        pa = ppad[:, :, None].expand(M, L, L)
        pb = ppad[:, None, :].expand(M, L, L)
        keep = (pa >= 0) & (pb >= 0)
        S_blocks = scatter_sum(SE[keep], (pa * P + pb)[keep], P * P)
        A = A - S_blocks.view(P, P, D, D).permute(0, 2, 1, 3).reshape(P * D, P * D)
        # v - E C^-1 w
        Ew = torch.einsum("bhd,bh->bd", Eb, Q[bm] * w[bm])
        b = b - scatter_sum(Ew, bp, P).reshape(-1)
    dx = _safe_cholesky_solve(A, b).view(P, D)
    if nB > 0 and P > 0:
        Etdx = torch.einsum("bhd,bd->bh", Eb, dx[bp])
        Etdx = scatter_sum(Etdx, bm, M)
    else:
        Etdx = torch.zeros_like(w)
    dz = Q * (w - Etdx)
    return dx, dz


def full_system(neq: NormalEquations, ep: float, lm: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """The full, un-reduced damped normal equations as one dense matrix (baseline).

    Unknowns are ordered ``[dx (P*D), dz (M*HW)]``.

    Returns:
        ``(A (n, n), b (n,))`` with ``n = P*D + M*HW``.
    """
    H, v, Eb, bp, bm, C, w, _ = neq
    P, D = v.shape
    M, HW = C.shape
    nx, nz = P * D, M * HW
    Epz = torch.zeros(P, M, D, HW, dtype=C.dtype, device=C.device)
    if Eb.shape[0] > 0:
        Epz = Epz.index_put((bp, bm), Eb.transpose(1, 2), accumulate=True)
    Epz = Epz.permute(0, 2, 1, 3).reshape(nx, nz)
    # assembled in one (n, n) buffer (written slice by slice: autograd records the copies)
    A = torch.zeros(nx + nz, nx + nz, dtype=C.dtype, device=C.device)
    A[:nx, :nx] = _damp(H, ep, lm)
    A[:nx, nx:] = Epz
    A[nx:, :nx] = Epz.transpose(0, 1)
    A[nx:, nx:].diagonal().copy_(C.reshape(-1))
    b = torch.cat([v.reshape(-1), w.reshape(-1)])
    return A, b


def full_solve(neq: NormalEquations, ep: float, lm: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """Solve the dense un-reduced system by Cholesky (baseline); same outputs as :func:`schur_solve`."""
    P, D = neq.v.shape
    M, HW = neq.C.shape
    A, b = full_system(neq, ep, lm)
    x = _safe_cholesky_solve(A, b, symmetrize=False)
    return x[: P * D].view(P, D), x[P * D :].view(M, HW)


# ----------------------------------------------------------------------------------------------
# iterations
# ----------------------------------------------------------------------------------------------
def _retract(poses_cw: torch.Tensor, dx: torch.Tensor, t0: int, t1: int) -> torch.Tensor:
    """Left retraction of poses ``t0 .. t1-1`` by ``dx (P, D)``; the others are returned unchanged."""
    if t1 <= t0:
        return poses_cw
    moved = lie.retr(poses_cw[t0:t1], dx)
    return torch.cat([poses_cw[:t0], moved, poses_cw[t1:]], dim=0)


def _update_disps(disps, dz, kx, config: BAConfig):
    h, w = disps.shape[-2:]
    new = disps + scatter_sum(dz, kx, disps.shape[0]).view(-1, h, w)
    if config.max_disp is not None:
        new = torch.where(new > config.max_disp, torch.zeros_like(new), new)
    return new.clamp(min=config.min_disp)


def _prepare(poses_cw, disps, intrinsics, targets, weights, eta, ii, jj, t0, t1, config):
    """Shared entry of the BA functions: config, indices on the poses' device, input checks, the
    ``[t0, t1)`` window clamped to ``[0, N]``, and sanitised targets / weights."""
    cfg = config or BAConfig()
    ii, jj = _as_index(ii, "ii", poses_cw.device), _as_index(jj, "jj", poses_cw.device)
    _check_inputs(poses_cw, disps, intrinsics, targets, weights, eta, ii, jj)
    N = poses_cw.shape[0]
    t0, t1 = max(int(t0), 0), min(int(t1), N)
    t1 = max(t1, t0)
    targets, weights = _sanitise(targets, weights, ii, jj)
    return cfg, ii, jj, t0, t1, targets, weights


def ba_step(
    poses_cw, disps, intrinsics, targets, weights, eta, ii, jj, t0: int, t1: int,
    config: Optional[BAConfig] = None, solver: str = "schur", lm: Optional[float] = None,
    ep: Optional[float] = None,
):
    """One BA step's increments (for tests and benchmarks).

    Args: as :func:`dense_ba`; ``solver`` is ``"schur"`` or ``"full"`` (dense un-reduced baseline);
        ``lm`` / ``ep`` override the config's damping.
    Returns:
        ``(dx (P, D), dz (M, h*w), kx (M,))``.
    """
    cfg, ii, jj, t0, t1, targets, weights = _prepare(poses_cw, disps, intrinsics, targets, weights, eta, ii, jj,
                                                     t0, t1, config)
    neq = linearize(poses_cw, disps, intrinsics, targets, weights, eta, ii, jj, t0, t1, cfg)
    lm = cfg.lm if lm is None else lm
    ep = cfg.ep if ep is None else ep
    if solver == "schur":
        dx, dz = schur_solve(neq, ep, lm)
    elif solver == "full":
        dx, dz = full_solve(neq, ep, lm)
    else:
        raise ValueError(f"solver must be 'schur' or 'full', got {solver!r}")
    return dx, dz, neq.kx


def _run(poses_cw, disps, intrinsics, targets, weights, eta, ii, jj, t0, t1, iters, config, solver):
    cfg, ii, jj, t0, t1, targets, weights = _prepare(poses_cw, disps, intrinsics, targets, weights, eta, ii, jj,
                                                     t0, t1, config)
    lm, ep = cfg.lm, cfg.ep
    for _ in range(int(iters)):
        neq = linearize(poses_cw, disps, intrinsics, targets, weights, eta, ii, jj, t0, t1, cfg)
        dx, dz = solver(neq, ep, lm)
        poses_cw = _retract(poses_cw, dx, t0, t1)
        disps = _update_disps(disps, dz, neq.kx, cfg)
        lm, ep = lm * cfg.lm_decay, ep * cfg.lm_decay
        if eta is not None and cfg.depth_damping_decay != 1.0:
            eta = eta * cfg.depth_damping_decay
    return poses_cw, disps


def dense_ba(
    poses_cw: torch.Tensor,
    disps: torch.Tensor,
    intrinsics: torch.Tensor,
    targets: torch.Tensor,
    weights: torch.Tensor,
    eta: torch.Tensor,
    ii: torch.Tensor,
    jj: torch.Tensor,
    t0: int,
    t1: int,
    iters: int = 2,
    config: Optional[BAConfig] = None,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Dense bundle adjustment of poses and inverse depths (Schur complement solve).

    Args:
        poses_cw: ``(N, 7|8)`` world-to-camera SE3 / Sim3 poses.
        disps: ``(N, h, w)`` inverse depths.
        intrinsics: ``(N, 4)`` at the resolution of ``disps`` (the network's 1/8 resolution).
        targets: ``(E, h, w, 2)`` target pixel coordinates in frame ``jj``.
        weights: ``(E, h, w, 2)`` confidences (scaled by ``config.weight_scale``).
        eta: ``(N, h, w)`` inverse-depth damping (DROID: the network's eta; the frontend passes
            ``0.2 * eta + 1e-7``), or ``None`` for none (only ``config.depth_eps``).
        ii, jj: ``(E,)`` edge indices: integer tensors of any integer dtype (int32, int64, ...)
            on any device, numpy arrays or sequences of ints; used as int64 on ``poses_cw.device``.
        t0, t1: poses ``t0 .. t1-1`` are optimised, the others are fixed.
        iters: Gauss-Newton iterations (DROID: 2 per update).
        config: :class:`BAConfig` (DROID defaults).
    Returns:
        ``(poses_cw (N, 7|8), disps (N, h, w))``: new tensors; the inverse depths of the frames
        ``unique(ii)`` are updated, the others are returned as given.
    """
    return _run(poses_cw, disps, intrinsics, targets, weights, eta, ii, jj, t0, t1, iters, config, schur_solve)


def dense_ba_full_system(
    poses_cw, disps, intrinsics, targets, weights, eta, ii, jj, t0: int, t1: int, iters: int = 2,
    config: Optional[BAConfig] = None,
):
    """Same as :func:`dense_ba`, solving the dense un-reduced normal equations (reference baseline).

    Memory grows with ``(P*D + M*h*w)^2``: only for small problems, tests and benchmarks.
    """
    return _run(poses_cw, disps, intrinsics, targets, weights, eta, ii, jj, t0, t1, iters, config, full_solve)


def motion_only_ba(
    poses_cw: torch.Tensor,
    disps: torch.Tensor,
    intrinsics: torch.Tensor,
    targets: torch.Tensor,
    weights: torch.Tensor,
    ii: torch.Tensor,
    jj: torch.Tensor,
    t0: int,
    t1: int,
    iters: int = 2,
    config: Optional[BAConfig] = None,
) -> torch.Tensor:
    """Pose-only BA with fixed inverse depths (DROID's motion-only BA, used by the trajectory filler).

    Args: as :func:`dense_ba` (no ``eta``).
    Returns:
        ``poses_cw (N, 7|8)`` (new tensor; poses outside ``[t0, t1)`` unchanged).
    """
    cfg, ii, jj, t0, t1, targets, weights = _prepare(poses_cw, disps, intrinsics, targets, weights, None, ii, jj,
                                                     t0, t1, config)
    lm, ep = cfg.lm, cfg.ep
    for _ in range(int(iters)):
        neq = linearize(poses_cw, disps, intrinsics, targets, weights, None, ii, jj, t0, t1, cfg, with_depth=False)
        P, D = neq.v.shape
        dx = _safe_cholesky_solve(_damp(neq.H, ep, lm), neq.v.reshape(-1)).view(P, D)
        poses_cw = _retract(poses_cw, dx, t0, t1)
        lm, ep = lm * cfg.lm_decay, ep * cfg.lm_decay
    return poses_cw
