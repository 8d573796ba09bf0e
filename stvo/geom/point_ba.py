"""Sparse bundle adjustment of camera poses and 3D points from pixel observations (numpy, float64).

The VO's own BA (:mod:`stvo.geom.ba`) works on dense 1/8-resolution flow; this one works on
full-resolution point tracks (e.g. KLT corners), the classical SfM problem:

    minimise  sum_m  rho( || pi(K, T_cw[f_m] X[p_m]) - uv_m ||^2 )

over the world-to-camera poses ``T_cw`` of the free frames and the world points ``X``, with
``rho`` Huber's loss (iteratively re-weighted least squares). Levenberg-Marquardt on the normal
equations; the point blocks (3 x 3 each) are eliminated by the Schur complement, so each step
solves one dense ``6 F x 6 F`` system for the ``F`` free poses (Triggs et al., "Bundle Adjustment -
A Modern Synthesis", 2000, section 6.1; the same reduction as COLMAP's and Ceres' Schur solver).

Pose updates are left-multiplied: ``T_cw <- exp(xi) T_cw`` with ``xi = (omega, v)`` (rotation
vector first). Monocular gauge: the caller fixes at least one pose; the global scale is held by
LM's damping (the update is the minimum-norm-like damped step, so the scale direction, which the
cost does not see, does not move).

Example:
    >>> res = point_ba(T_cw, X, frame_of_obs, point_of_obs, uv, intrinsics, fixed=[0])
    >>> res.T_cw.shape, res.X.shape, res.rms_px
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.linalg import cho_factor, cho_solve

# Huber threshold in pixels: KLT corners are accurate to a few tenths of a pixel (forward-backward
# checked); residuals beyond ~1 px are outliers or moving objects and get weight 1/|r|.
HUBER_PX = 1.0
# Levenberg-Marquardt (Nocedal & Wright, "Numerical Optimization", 2006, section 10.3): initial
# damping relative to the mean diagonal, and the factors it changes by on success / failure.
LM_INIT = 1e-4
LM_DOWN = 1.0 / 3.0
LM_UP = 4.0
# Stop when the relative cost decrease of an accepted step falls below this.
REL_TOL = 1e-6
# Points closer than this (camera z, in the map's units) have no useful Jacobian; they are dropped
# from a step's normal equations.
MIN_DEPTH = 1e-6


@dataclass
class PointBAResult:
    """Output of :func:`point_ba`.

    Attributes:
        T_cw: (N, 4, 4) refined world-to-camera poses (fixed ones unchanged).
        X: (P, 3) refined world points.
        rms_px: (2,) robust-weighted RMS reprojection error before / after, pixels.
        iterations: LM iterations run.
        accepted: accepted LM steps.
    """

    T_cw: np.ndarray
    X: np.ndarray
    rms_px: tuple[float, float]
    iterations: int
    accepted: int
    # with a prior: (G, 2) per group its rotation / translation cost 0.5 e^T info e and redundancy at the
    # solution (_prior_redundancy); None without
    prior_cost: np.ndarray | None = None
    prior_redundancy: np.ndarray | None = None


def _skew(v: np.ndarray) -> np.ndarray:
    """(M, 3) -> (M, 3, 3) cross-product matrices."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1),
                     np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], -2)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(F, 6) twists ``(omega, v)`` -> (F, 4, 4) transforms (closed-form SE(3) exponential)."""
    w, v = xi[:, :3], xi[:, 3:]
    th = np.linalg.norm(w, axis=1)
    W = _skew(w)
    W2 = W @ W
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    c = np.where(small, 1.0 / 6.0 - th ** 2 / 120.0, (ths - np.sin(ths)) / ths ** 3)
    eye = np.eye(3)[None]
    R = eye + a[:, None, None] * W + b[:, None, None] * W2
    V = eye + b[:, None, None] * W + c[:, None, None] * W2
    T = np.repeat(np.eye(4)[None], len(xi), axis=0)
    T[:, :3, :3] = R
    T[:, :3, 3] = (V @ v[:, :, None])[:, :, 0]
    return T


def reprojection(T_cw: np.ndarray, X: np.ndarray, f_obs: np.ndarray, p_obs: np.ndarray, uv: np.ndarray,
                 intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Residuals ``(M, 2)`` (projection minus observation, px) and camera-frame points ``(M, 3)``."""
    fx, fy, cx, cy = (float(v) for v in np.asarray(intrinsics)[:4])
    Xc = np.einsum("mij,mj->mi", T_cw[f_obs, :3, :3], X[p_obs]) + T_cw[f_obs, :3, 3]
    z = Xc[:, 2]
    zs = np.where(np.abs(z) < MIN_DEPTH, MIN_DEPTH, z)
    r = np.stack([fx * Xc[:, 0] / zs + cx, fy * Xc[:, 1] / zs + cy], -1) - uv
    return r, Xc


def _jacobians(T_cw: np.ndarray, Xc: np.ndarray, f_obs: np.ndarray, fx: float, fy: float):
    """The reprojection Jacobian per observation, written out: ``J (M, 2, 9)``, of ``(u, v)`` with
    respect to the left twist ``(omega, v)`` of the observing pose (columns 0-5, ``d Xc / d xi =
    [-[Xc]x | I]``) and to the world point (columns 6-8, ``d Xc / d X = R``); zero where the point
    is not in front of the camera."""
    x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
    good = z > MIN_DEPTH
    iz = np.where(good, 1.0 / np.where(good, z, 1.0), 0.0)
    xz, yz = x * iz, y * iz
    a, b = fx * iz, fy * iz
    J = np.zeros((len(x), 2, 9))
    Jc = J[:, :, :6]
    Jc[:, 0, 0] = -fx * xz * yz
    Jc[:, 0, 1] = fx * (1.0 + xz * xz) * good
    Jc[:, 0, 2] = -fx * yz
    Jc[:, 0, 3] = a
    Jc[:, 0, 5] = -a * xz
    Jc[:, 1, 0] = -fy * (1.0 + yz * yz) * good
    Jc[:, 1, 1] = fy * xz * yz
    Jc[:, 1, 2] = fy * xz
    Jc[:, 1, 4] = b
    Jc[:, 1, 5] = -b * yz
    # d (u, v) / d X = (d (u, v) / d Xc) R, and d (u, v) / d Xc is the translation part of Jc
    J[:, :, 6:] = Jc[:, :, 3:] @ T_cw[:, :3, :3][f_obs]
    return J


def _inv_sym3(A: np.ndarray, lam: float) -> np.ndarray:
    """``(A + lam I)^-1`` for ``(P, 3, 3)`` symmetric positive semi-definite ``A`` and ``lam > 0``
    (adjugate over determinant, vectorised: LAPACK's per-matrix call costs more at this size)."""
    a, b, c = A[:, 0, 0] + lam, A[:, 0, 1], A[:, 0, 2]
    d, e, f = A[:, 1, 1] + lam, A[:, 1, 2], A[:, 2, 2] + lam
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    idet = 1.0 / (a * c00 + b * c01 + c * c02)
    return np.stack([np.stack([c00, c01, c02], -1), np.stack([c01, c11, c12], -1),
                     np.stack([c02, c12, c22], -1)], -2) * idet[:, None, None]


# The Schur product Hcp Hpp^-1 Hpc as one dense matrix product (BLAS) when that costs less than the
# sparse block product: dense work 216 F^2 P multiply-adds against 108 per pair of observations of a
# point (the sparse product's), with BLAS this many times faster per multiply-add than scipy's block
# loops (measured on the sparse frontend's window BAs: 10 free keyframes, ~900 points, ~20,000 pairs).
DENSE_SCHUR_SPEEDUP = 20.0


class _Coupling:
    """The pose-point coupling ``Hcp`` (6F x 3P: a 6 x 3 block per observation in a free frame) of
    the normal equations, and the products the Schur complement needs. Its sparsity is the same
    in every iteration; it is held as a dense matrix when small (:data:`DENSE_SCHUR_SPEEDUP`), else
    as block-sparse (BSR) matrices.

    Args:
        fc: (M,) free-frame column of each observation (-1 in a fixed frame).
        p_obs: (M,) point of each observation.
        F, P: free frames, points.
    """

    def __init__(self, fc: np.ndarray, p_obs: np.ndarray, F: int, P: int):
        self.F, self.P = F, P
        om = np.nonzero(fc >= 0)[0]
        self.om = om[np.lexsort((p_obs[om], fc[om]))]  # block-row order (by frame), as BSR wants
        self.fc, self.p = fc[self.om], p_obs[self.om]
        per_point = np.bincount(self.p, minlength=P)
        self.dense = 216.0 * F * F * P <= DENSE_SCHUR_SPEEDUP * 108.0 * float(np.sum(per_point ** 2))
        if not self.dense:
            self.indptr = np.concatenate([[0], np.cumsum(np.bincount(self.fc, minlength=F))])
            order = np.lexsort((self.fc, self.p))  # by point: Hpc's block rows
            self.omT, self.fcT = self.om[order], self.fc[order]
            self.indptrT = np.concatenate([[0], np.cumsum(per_point)])

    def set_blocks(self, Hcp_m: np.ndarray) -> None:
        """This iteration's blocks: ``Hcp_m (M, 6, 3)``, one per observation."""
        self.blocks = Hcp_m[self.om]
        if self.dense:
            self.Hcp = self._scatter(self.blocks)
        else:
            self.HpcT = sparse.bsr_matrix((np.swapaxes(Hcp_m[self.omT], 1, 2), self.fcT, self.indptrT),
                                          shape=(3 * self.P, 6 * self.F))

    def _scatter(self, blocks: np.ndarray) -> np.ndarray:
        D = np.zeros((self.F, 6, self.P, 3))
        D[self.fc, :, self.p, :] = blocks  # a point is seen at most once per frame: no two blocks collide
        return D.reshape(6 * self.F, 3 * self.P)

    def schur(self, Hpp_inv: np.ndarray, gp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(Hcp Hpp^-1 Hpc (6F, 6F), Hcp Hpp^-1 gp (6F,))`` for the points' inverse blocks
        ``Hpp_inv (P, 3, 3)`` and their gradient ``gp (3P,)``."""
        if self.dense:  # Hcp Hpp^-1 column block by column block (zeros included: cheaper than a scatter)
            Yd = np.einsum("apk,pkl->apl", self.Hcp.reshape(-1, self.P, 3), Hpp_inv, optimize=True)
            Yd = Yd.reshape(6 * self.F, 3 * self.P)
            return Yd @ self.Hcp.T, Yd @ gp
        Y = self.blocks @ Hpp_inv[self.p]  # the blocks of Hcp Hpp^-1 (same sparsity)
        Ys = sparse.bsr_matrix((Y, self.p, self.indptr), shape=(6 * self.F, 3 * self.P))
        return (Ys @ self.HpcT).toarray(), Ys @ gp

    def hpc_times(self, dc: np.ndarray) -> np.ndarray:
        """``Hpc dc (3P,)`` for a pose step ``dc (6F,)``."""
        return self.Hcp.T @ dc if self.dense else self.HpcT @ dc


def _segment_matrix(index: np.ndarray, n: int) -> sparse.csr_matrix:
    """The ``(n, M)`` 0/1 matrix with a one at ``(index[m], m)``: ``S @ values`` sums ``values``
    per segment (built once per BA; one sparse product per sum instead of a bincount per component)."""
    M = len(index)
    return sparse.csr_matrix((np.ones(M), (np.asarray(index, np.int64), np.arange(M))), shape=(n, M))


def _segment_sum(seg: sparse.csr_matrix, values: np.ndarray) -> np.ndarray:
    """``out[i] = sum of values[m] with index[m] == i`` for the segments of :func:`_segment_matrix`:
    ``(M, ...)`` -> ``(n, ...)``."""
    flat = values.reshape(values.shape[0], -1)
    return np.asarray(seg @ flat).reshape((seg.shape[0],) + values.shape[1:])


def _add_prior(H: np.ndarray, g: np.ndarray, col: np.ndarray, info: np.ndarray, pairs: np.ndarray, e, Ji, Jj) -> None:
    """Add the priors' Gauss-Newton blocks ``J^T info J`` / ``J^T info e`` to the reduced camera
    system ``H (6F, 6F)``, ``g (6F,)`` in place (fixed frames, ``col < 0``, drop out); ``info``
    (Q, 6, 6) already carries the robust weights."""
    for a_J, a_idx in ((Ji, pairs[:, 0]), (Jj, pairs[:, 1])):
        ca = col[a_idx]
        JaT_info = np.swapaxes(a_J, 1, 2) @ info  # (Q, 6, 6)
        ga = (JaT_info @ e[:, :, None])[..., 0]
        for b_J, b_idx in ((Ji, pairs[:, 0]), (Jj, pairs[:, 1])):
            cb = col[b_idx]
            blk = JaT_info @ b_J
            ok = (ca >= 0) & (cb >= 0)
            ra = ca[ok][:, None, None] * 6 + np.arange(6)[None, :, None]
            rb = cb[ok][:, None, None] * 6 + np.arange(6)[None, None, :]
            np.add.at(H, (ra, rb), blk[ok])
        ok = ca >= 0
        np.add.at(g, (ca[ok][:, None] * 6 + np.arange(6)[None, :]), ga[ok])


def _huber_weights(r: np.ndarray, delta: float) -> np.ndarray:
    n = np.linalg.norm(r, axis=1)
    return np.where(n <= delta, 1.0, delta / np.maximum(n, 1e-12))


def _robust_cost(r: np.ndarray, delta: float) -> float:
    n = np.linalg.norm(r, axis=1)
    return float(np.sum(np.where(n <= delta, 0.5 * n ** 2, delta * (n - 0.5 * delta))))


@dataclass
class RelativePosePrior:
    """Gaussian priors on relative poses: ``0.5 e_q^T info_q e_q`` with
    ``e_q = log(T_cw[j_q] T_cw[i_q]^-1 T_rel[q]^-1)`` (rotation first), e.g. the motion another
    estimator (the dense VO) measured between frames ``i_q`` and ``j_q``.

    Attributes:
        pairs: (Q, 2) int frame indices ``(i, j)``.
        T_rel: (Q, 4, 4) measured ``T_cw[j] T_cw[i]^-1``.
        info: (Q, 6, 6) information matrices (inverse covariances of ``e``, in the cost's units:
            squared pixels per squared radian / map unit).
        group: optional (Q,) int group of each prior: the result's prior cost and redundancy are
            reported per group (variance component estimation).
        huber: optional threshold on the Mahalanobis distance ``sqrt(e^T info e)`` beyond which a
            prior's cost grows linearly (Huber): one wrong measurement among the priors does
            not pull its frames with its full quadratic weight.
    """

    pairs: np.ndarray
    T_rel: np.ndarray
    info: np.ndarray
    group: np.ndarray | None = None
    huber: float | None = None

    def groups(self) -> np.ndarray:
        """(Q,) group of each prior (all 0 when ``group`` is None)."""
        return np.zeros(len(self.pairs), np.int64) if self.group is None else np.asarray(self.group, np.int64)


def se3_log(T: np.ndarray) -> np.ndarray:
    """(Q, 4, 4) transforms -> (Q, 6) twists ``(omega, v)``, the inverse of :func:`se3_exp`."""
    R = T[:, :3, :3]
    cos = np.clip((np.einsum("qii->q", R) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(cos)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    s = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ths) / ths)
    V = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    w = V / (2.0 * s[:, None])
    W = _skew(w)
    # V^-1 = I - W / 2 + c W^2, c = (1 - th sin th / (2 (1 - cos th))) / th^2
    c = np.where(small, 1.0 / 12.0, (1.0 - ths * np.sin(ths) / (2.0 * np.maximum(1.0 - np.cos(ths), 1e-300))) / ths ** 2)
    Vinv = np.eye(3)[None] - 0.5 * W + c[:, None, None] * (W @ W)
    v = (Vinv @ T[:, :3, 3:4])[..., 0]
    return np.concatenate([w, v], 1)


def _adjoint(T: np.ndarray) -> np.ndarray:
    """(Q, 4, 4) -> (Q, 6, 6) adjoints for ``(omega, v)`` twists: ``[[R, 0], [t^ R, R]]``."""
    R, t = T[:, :3, :3], T[:, :3, 3]
    A = np.zeros((len(T), 6, 6))
    A[:, :3, :3] = R
    A[:, 3:, 3:] = R
    A[:, 3:, :3] = _skew(t) @ R
    return A


def _prior_terms(T_cw: np.ndarray, prior: RelativePosePrior | None):
    """Residuals ``e (Q, 6)``, Jacobians ``J_i, J_j (Q, 6, 6)`` (left perturbations, first order),
    cost (``sum 0.5 e^T info e``, or Huber's in the Mahalanobis distance ``d = sqrt(e^T info e)``
    when ``prior.huber`` is set) and the IRLS weights ``w (Q,)`` (1, or ``huber / d`` beyond it)."""
    if prior is None or len(prior.pairs) == 0:
        return None, None, None, 0.0, None
    i, j = prior.pairs[:, 0], prior.pairs[:, 1]
    A = T_cw[j] @ np.linalg.inv(T_cw[i])
    e = se3_log(A @ np.linalg.inv(prior.T_rel))
    # exp(xi_j) A exp(-xi_i) = exp(xi_j - Ad_A xi_i) A
    Ji, Jj = -_adjoint(A), np.broadcast_to(np.eye(6), (len(i), 6, 6))
    d2 = np.einsum("qa,qab,qb->q", e, prior.info, e)
    if prior.huber is None:
        return e, Ji, Jj, 0.5 * float(d2.sum()), np.ones(len(i))
    d, k = np.sqrt(d2), float(prior.huber)
    w = np.where(d <= k, 1.0, k / np.maximum(d, 1e-300))
    cost = float(np.sum(np.where(d <= k, 0.5 * d2, k * (d - 0.5 * k))))
    return e, Ji, Jj, cost, w


def point_ba(T_cw: np.ndarray, X: np.ndarray, f_obs: np.ndarray, p_obs: np.ndarray, uv: np.ndarray, intrinsics,
             fixed, iterations: int = 20, huber_px: float = HUBER_PX,
             prior: RelativePosePrior | None = None, rel_tol: float = REL_TOL) -> PointBAResult:
    """Refine poses and points by robust Levenberg-Marquardt with the points eliminated (Schur).

    Args:
        T_cw: (N, 4, 4) initial world-to-camera poses.
        X: (P, 3) initial world points.
        f_obs: (M,) int frame index of each observation.
        p_obs: (M,) int point index of each observation (a point is seen at most once per frame).
        uv: (M, 2) observed pixel positions (the convention of ``intrinsics``).
        intrinsics: (4,) ``fx fy cx cy`` shared by all frames.
        fixed: frame indices whose poses stay as given (at least one: the gauge).
        iterations: LM iterations at most.
        huber_px: Huber threshold (pixels).
        prior: optional :class:`RelativePosePrior` terms added to the cost.
        rel_tol: stop when an accepted step lowers the cost by less than this fraction.
    Returns:
        :class:`PointBAResult`.
    """
    T_cw = np.array(T_cw, dtype=np.float64)
    X = np.array(X, dtype=np.float64)
    f_obs, p_obs = np.asarray(f_obs, np.int64), np.asarray(p_obs, np.int64)
    uv = np.asarray(uv, np.float64)
    N, P, M = len(T_cw), len(X), len(f_obs)
    fx, fy = (float(v) for v in np.asarray(intrinsics)[:2])
    is_fixed = np.zeros(N, bool)
    is_fixed[np.asarray(list(fixed), np.int64)] = True
    if not is_fixed.any():
        raise ValueError("point_ba: fix at least one pose (the monocular gauge)")
    col = np.cumsum(~is_fixed) - 1  # free pose -> block column
    col[is_fixed] = -1
    F = int((~is_fixed).sum())
    r, Xc = reprojection(T_cw, X, f_obs, p_obs, uv, intrinsics)
    e_pr, Ji_pr, Jj_pr, cost_pr, w_pr = _prior_terms(T_cw, prior)
    cost = _robust_cost(r, huber_px)
    rms0 = float(np.sqrt(2.0 * cost / max(M, 1)))
    lam, accepted, it, last_chol = None, 0, 0, None
    seg_p = _segment_matrix(p_obs, P)  # observation -> point
    fc = col[f_obs]  # observation -> free frame (-1: a fixed frame, whose observations sum to nothing)
    keep = fc >= 0
    seg_c = sparse.csr_matrix((np.ones(int(keep.sum())), (fc[keep], np.nonzero(keep)[0])), shape=(F, M))
    coupling = _Coupling(fc, p_obs, F, P)
    diag6 = np.arange(F)[:, None] * 6 + np.arange(6)[None, :]
    for it in range(1, iterations + 1):
        J = _jacobians(T_cw, Xc, f_obs, fx, fy)  # (M, 2, 9): pose, then point
        w = _huber_weights(r, huber_px) * (Xc[:, 2] > MIN_DEPTH)
        J_wT = np.swapaxes(J * w[:, None, None], 1, 2)  # (M, 9, 2)
        H_m = J_wT @ J  # (M, 9, 9): one product for the pose, point and coupling blocks
        g_m = (J_wT @ r[:, :, None])[..., 0]  # (M, 9)
        Hcc_m, Hpp_m, Hcp_m = H_m[:, :6, :6], H_m[:, 6:, 6:], H_m[:, :6, 6:]
        gc_m, gp_m = g_m[:, :6], g_m[:, 6:]
        Hpp = _segment_sum(seg_p, Hpp_m)
        gp = _segment_sum(seg_p, gp_m)
        Hcc = _segment_sum(seg_c, Hcc_m)
        gc = _segment_sum(seg_c, gc_m)
        if lam is None:
            diag_mean = np.mean(np.concatenate([np.einsum("fii->fi", Hcc).ravel(), np.einsum("pii->pi", Hpp).ravel()]))
            lam = LM_INIT * max(diag_mean, 1e-12)
        coupling.set_blocks(Hcp_m)
        Hcc_dense = np.zeros((6 * F, 6 * F))  # block diagonal
        Hcc_dense[diag6[:, :, None], diag6[:, None, :]] = Hcc
        gc_all = gc.reshape(-1).copy()
        if e_pr is not None:
            _add_prior(Hcc_dense, gc_all, col, prior.info * w_pr[:, None, None], prior.pairs, e_pr, Ji_pr, Jj_pr)
        improved = False
        for _ in range(10):  # LM retries with larger damping
            Hpp_inv = _inv_sym3(Hpp, lam)
            # reduced camera system S = Hcc - Hcp Hpp^-1 Hpc, and its right-hand side gc - Hcp Hpp^-1 gp
            reduction, rhs_reduction = coupling.schur(Hpp_inv, gp.reshape(-1))
            Sm = Hcc_dense - reduction
            Sm[np.diag_indices(6 * F)] += lam
            rhs = gc_all - rhs_reduction
            try:  # the damped reduced system is symmetric positive definite
                chol = cho_factor(Sm, check_finite=False)
                dc = -cho_solve(chol, rhs, check_finite=False).reshape(F, 6)
            except (np.linalg.LinAlgError, ValueError):
                lam *= LM_UP
                continue
            # back-substitution: dX = -Hpp^-1 (gp + Hpc dc)
            t = gp.reshape(-1) + coupling.hpc_times(dc.reshape(-1))
            dX = -(Hpp_inv @ t.reshape(P, 3)[:, :, None])[..., 0]
            T_new = T_cw.copy()
            T_new[~is_fixed] = se3_exp(dc) @ T_cw[~is_fixed]
            X_new = X + dX
            r_new, Xc_new = reprojection(T_new, X_new, f_obs, p_obs, uv, intrinsics)
            pr_new = _prior_terms(T_new, prior)
            cost_new = _robust_cost(r_new, huber_px)
            if np.isfinite(cost_new + pr_new[3]) and cost_new + pr_new[3] < cost + cost_pr:
                rel = (cost + cost_pr - cost_new - pr_new[3]) / max(cost + cost_pr, 1e-12)
                T_cw, X, r, Xc, cost = T_new, X_new, r_new, Xc_new, cost_new
                e_pr, Ji_pr, Jj_pr, cost_pr, w_pr = pr_new
                last_chol = chol
                lam *= LM_DOWN
                accepted += 1
                improved = True
                break
            lam *= LM_UP
        if not improved or rel < rel_tol:
            break
    out = PointBAResult(T_cw=T_cw, X=X, rms_px=(rms0, float(np.sqrt(2.0 * cost / max(M, 1)))),
                        iterations=it, accepted=accepted)
    if e_pr is not None and last_chol is not None:
        g = prior.groups()
        parts = [0.5 * w_pr * np.einsum("qa,qab,qb->q", e_pr[:, k], prior.info[:, k][:, :, k], e_pr[:, k])
                 for k in (slice(0, 3), slice(3, 6))]
        out.prior_cost = np.stack([np.bincount(g, weights=c, minlength=int(g.max()) + 1) for c in parts], 1)
        out.prior_redundancy = _prior_redundancy(last_chol, col, prior, Ji_pr, Jj_pr, w_pr)
    return out


def _prior_redundancy(chol, col: np.ndarray, prior: RelativePosePrior, Ji: np.ndarray, Jj: np.ndarray,
                      w: np.ndarray) -> np.ndarray:
    """Redundancy ``(G, 2)`` per prior group of the rotation and translation parts, ``3 Q - tr(info J S^-1 J^T)``
    over each part's diagonal (``info`` block diagonal in rotation / translation) with ``S`` the reduced camera
    system (its inverse is the poses' covariance after eliminating the points): how many of the
    priors' 6 Q equations the solution does not simply follow (Foerstner, "Ein Verfahren zur
    Schaetzung von Varianz- und Kovarianzkomponenten", 1979; used for variance component
    estimation)."""
    n = chol[0].shape[0]
    Sinv = cho_solve(chol, np.eye(n), check_finite=False)
    Q = len(prior.pairs)
    cov_e = np.zeros((Q, 6, 6))  # J S^-1 J^T per prior
    Js = ((Ji, prior.pairs[:, 0]), (Jj, prior.pairs[:, 1]))
    for a_J, a_idx in Js:
        ca = col[a_idx]
        for b_J, b_idx in Js:
            cb = col[b_idx]
            ok = (ca >= 0) & (cb >= 0)
            ra = ca[ok][:, None, None] * 6 + np.arange(6)[None, :, None]
            rb = cb[ok][:, None, None] * 6 + np.arange(6)[None, None, :]
            cov_e[ok] += a_J[ok] @ Sinv[ra, rb] @ np.swapaxes(b_J[ok], 1, 2)
    M = np.einsum("qab,qbc->qac", prior.info * w[:, None, None], cov_e)
    g = prior.groups()
    G = int(g.max()) + 1
    rank = prior_ranks(prior)
    out = np.zeros((G, 2))
    out[:, 0] = np.bincount(g, weights=rank[:, 0] - np.einsum("qaa->q", M[:, :3, :3]), minlength=G)
    out[:, 1] = np.bincount(g, weights=rank[:, 1] - np.einsum("qaa->q", M[:, 3:, 3:]), minlength=G)
    return out


def prior_ranks(prior: RelativePosePrior) -> np.ndarray:
    """``(Q, 2)`` number of equations of each prior's rotation and translation part: the ranks of
    its information blocks (3 for a full prior; 1 for a prior on the step length alone, 0 for a
    part left free)."""
    return np.stack([np.linalg.matrix_rank(prior.info[:, :3, :3]), np.linalg.matrix_rank(prior.info[:, 3:, 3:])],
                    1).astype(np.float64)


# Variance component estimation: stop when every component's correction is within this factor of 1,
# and never change a weight by more than VCE_MAX_STEP per round (a component with almost no
# redundancy has an unreliable estimate).
VCE_TOL = 0.05
VCE_MAX_STEP = 100.0
# A component is re-estimated only with at least this redundancy (the relative standard deviation
# of a variance estimate from r redundant equations is sqrt(2 / r): 0.8 at r = 3, 0.45 at r = 10).
VCE_MIN_REDUNDANCY = 10.0


def point_ba_vce(T_cw: np.ndarray, X: np.ndarray, f_obs: np.ndarray, p_obs: np.ndarray, uv: np.ndarray,
                 intrinsics, fixed, prior: RelativePosePrior, rounds: int = 5, iterations: int = 20,
                 huber_px: float = HUBER_PX) -> tuple[PointBAResult, RelativePosePrior, list]:
    """:func:`point_ba` with the priors' weights estimated from the data (variance component
    estimation, Foerstner 1979; Koch, "Parameter Estimation and Hypothesis Testing in Linear
    Models", 1999, section 3.6).

    The reprojections and each prior group's rotation and translation parts are four (or more)
    observation groups with unknown variance factors. After each solve, a group's factor is its
    weighted squared residual over its redundancy (the part of its equations the solution does
    not simply follow, :func:`_prior_redundancy`); the priors' information is rescaled by the
    ratio of the reprojections' factor to theirs, and the problem solved again from the last
    solution, until the factors agree (:data:`VCE_TOL`) or after ``rounds`` rounds. So the
    priors weigh what the data say they are worth relative to the pixels, not a guessed number.

    Returns:
        ``(result, prior with the estimated information, log)``; ``log`` holds per round the
        reprojection RMS (px) and the ``(G, 2)`` weight corrections.
    """
    T, Xw = np.asarray(T_cw, np.float64), np.asarray(X, np.float64)
    g = prior.groups()
    M, P = len(f_obs), len(Xw)
    F = len(T) - len(set(int(i) for i in fixed))
    log, res, rms_start = [], None, None
    for _ in range(max(1, rounds)):
        res = point_ba(T, Xw, f_obs, p_obs, uv, intrinsics, fixed, iterations, huber_px, prior=prior)
        rms_start = res.rms_px[0] if rms_start is None else rms_start
        res.rms_px = (rms_start, res.rms_px[1])  # before the first round, after the last
        T, Xw = res.T_cw, res.X
        if res.prior_redundancy is None:  # no accepted step: nothing to estimate from
            break
        red_prior = np.maximum(res.prior_redundancy, 1e-9)
        red_reproj = 2 * M + float(prior_ranks(prior).sum()) - 3 * P - 6 * F - float(res.prior_redundancy.sum())
        if red_reproj <= 0:
            break
        s_reproj = (res.rms_px[1] ** 2) * M / red_reproj  # 2 * cost / redundancy
        s_prior = 2.0 * res.prior_cost / red_prior
        fac = np.clip(s_reproj / np.maximum(s_prior, 1e-300), 1.0 / VCE_MAX_STEP, VCE_MAX_STEP)
        fac = np.where(res.prior_redundancy >= VCE_MIN_REDUNDANCY, fac, 1.0)
        log.append({"rms_px": res.rms_px[1], "weight_factor": fac.tolist()})
        info = prior.info.copy()
        info[:, :3, :3] *= fac[g, 0][:, None, None]
        info[:, 3:, 3:] *= fac[g, 1][:, None, None]
        prior = RelativePosePrior(prior.pairs, prior.T_rel, info, prior.group, prior.huber)
        if np.all(np.abs(fac - 1.0) < VCE_TOL):
            break
    return res, prior, log
