"""Sparse bundle adjustment of camera poses and 3D points from pixel observations (float64).

The VO's own BA (:mod:`stvo.geom.ba`) works on dense 1/8-resolution flow; this one works on
full-resolution point tracks (e.g. KLT corners), the classical SfM problem:

    minimise  sum_m  rho( || pi(K, T_cw[f_m] X[p_m]) - uv_m ||^2 )

over the world-to-camera poses ``T_cw`` of the free frames and the world points ``X``, with
``rho`` Huber's loss (iteratively re-weighted least squares). Levenberg-Marquardt on the normal
equations; the point blocks (3 x 3 each) are eliminated by the Schur complement, so each step
solves one dense ``6 F x 6 F`` system for the ``F`` free poses (Triggs et al., "Bundle Adjustment -
A Modern Synthesis", 2000, section 6.1; the same reduction as COLMAP's and Ceres' Schur solver).

The per-observation work of each iteration (residuals, Jacobians, the normal equations' blocks,
the Schur complement, the back-substitution) runs in compiled loops
(:mod:`stvo.geom.point_ba_kernels`); the damped reduced system is solved by Cholesky (LAPACK).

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
from scipy.linalg import cho_factor, cho_solve

from stvo.geom import point_ba_kernels as kernels
from stvo.geom.point_ba_kernels import MIN_DEPTH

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
    f_obs, p_obs = np.ascontiguousarray(f_obs, np.int64), np.ascontiguousarray(p_obs, np.int64)
    uv = np.ascontiguousarray(uv, np.float64)
    N, P, M = len(T_cw), len(X), len(f_obs)
    is_fixed = np.zeros(N, bool)
    is_fixed[np.asarray(list(fixed), np.int64)] = True
    if not is_fixed.any():
        raise ValueError("point_ba: fix at least one pose (the monocular gauge)")
    col = np.cumsum(~is_fixed) - 1  # free pose -> block column
    col[is_fixed] = -1
    F = int((~is_fixed).sum())
    fx, fy, cx, cy = (float(v) for v in np.asarray(intrinsics)[:4])
    e_pr, Ji_pr, Jj_pr, cost_pr, w_pr = _prior_terms(T_cw, prior)
    cost = kernels.robust_cost(T_cw, X, f_obs, p_obs, uv, fx, fy, cx, cy, huber_px)
    rms0 = float(np.sqrt(2.0 * cost / max(M, 1)))
    lam, accepted, it, last_chol = None, 0, 0, None
    fc = col[f_obs]  # observation -> free frame (-1: a fixed frame)
    order, indptr = kernels.point_groups(p_obs, P)
    diag = np.diag_indices(6 * F)
    for it in range(1, iterations + 1):
        Hcc, gc, Hpp, gp, Hcp = kernels.normal_equations(T_cw, X, f_obs, p_obs, uv, fx, fy, cx, cy, huber_px, fc, F)
        if lam is None:
            diag_mean = np.mean(np.concatenate([np.diagonal(Hcc), np.einsum("pii->pi", Hpp).ravel()]))
            lam = LM_INIT * max(diag_mean, 1e-12)
        if e_pr is not None:
            _add_prior(Hcc, gc, col, prior.info * w_pr[:, None, None], prior.pairs, e_pr, Ji_pr, Jj_pr)
        improved = False
        for _ in range(10):  # LM retries with larger damping
            # reduced camera system S = Hcc - Hcp Hpp^-1 Hpc, and its right-hand side gc - Hcp Hpp^-1 gp
            reduction, rhs_reduction, Hpp_inv = kernels.schur_complement(Hcp, Hpp, gp, lam, fc, order, indptr, F)
            Sm = Hcc - reduction
            Sm[diag] += lam
            rhs = gc - rhs_reduction
            try:  # the damped reduced system is symmetric positive definite
                chol = cho_factor(Sm, check_finite=False)
                dc = -cho_solve(chol, rhs, check_finite=False).reshape(F, 6)
            except (np.linalg.LinAlgError, ValueError):
                lam *= LM_UP
                continue
            # back-substitution: dX = -Hpp^-1 (gp + Hpc dc)
            dX = kernels.back_substitute(Hcp, Hpp_inv, gp, dc, fc, order, indptr)
            T_new = T_cw.copy()
            T_new[~is_fixed] = se3_exp(dc) @ T_cw[~is_fixed]
            X_new = X + dX
            pr_new = _prior_terms(T_new, prior)
            cost_new = kernels.robust_cost(T_new, X_new, f_obs, p_obs, uv, fx, fy, cx, cy, huber_px)
            if np.isfinite(cost_new + pr_new[3]) and cost_new + pr_new[3] < cost + cost_pr:
                rel = (cost + cost_pr - cost_new - pr_new[3]) / max(cost + cost_pr, 1e-12)
                T_cw, X, cost = T_new, X_new, cost_new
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
