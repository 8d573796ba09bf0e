"""Inner loops of the point bundle adjustment (:mod:`stvo.geom.point_ba`), compiled (C).

One Levenberg-Marquardt iteration of the point BA touches every observation a few times: its
residual and Jacobian, its blocks of the normal equations, its share of the Schur complement and
of the back-substitution. Written as numpy array expressions that was ~25 passes over
``(M, 9, 9)``-sized temporaries per iteration (11 ms for a 3,500-observation window BA of the
sparse frontend, measured); as C loops (``_point_ba_c.c``, built with the package) each is one
pass without temporaries: the sparse frontend's window BAs on KITTI 07 stride 2, replayed, took
2.80 s as numpy and 0.71 s as compiled loops, its final BA 1.44 s and 0.32 s (docs/experiments.md). The C
code uses plain IEEE double arithmetic in a fixed order: results are deterministic.

Conventions (as :func:`stvo.geom.point_ba.point_ba`): world-to-camera poses ``T (N, 4, 4)``,
world points ``X (P, 3)``, observation ``m`` of point ``p[m]`` in frame ``f[m]`` at pixel
``uv[m]``; residual = projection - observation; the pose update is the left twist
``(omega, v)`` (rotation first); ``fc[m]`` is the observing frame's block column among the ``F``
free poses (-1: a fixed pose). Observations whose camera depth is at most :data:`MIN_DEPTH`
contribute no Jacobian (their residual, with the depth clamped to it, still counts in the cost).
The wrappers below make every array C-contiguous float64 (indices int64); the C code checks
every buffer's size and every index (frame, point, free column, point groups) before its loops
read through them, so bad input raises ValueError instead of reading out of bounds.
"""
from __future__ import annotations

import numpy as np

from stvo.geom import _point_ba_c as _c

# Camera depth (map units) below which an observation has no useful Jacobian; the projection
# divides by at least this (the C code's MIN_DEPTH).
MIN_DEPTH = 1e-6


def _f64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, np.float64)


def _i64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, np.int64)


def robust_cost(T: np.ndarray, X: np.ndarray, f: np.ndarray, p: np.ndarray, uv: np.ndarray, fx: float, fy: float,
                cx: float, cy: float, delta: float) -> float:
    """``sum_m rho(|r_m|)`` with Huber's ``rho`` (threshold ``delta`` px): the BA's cost."""
    T, X, f, p, uv = _f64(T), _f64(X), _i64(f), _i64(p), _f64(uv)
    return _c.robust_cost(T, X, f, p, uv, len(T), len(X), len(f), fx, fy, cx, cy, float(delta))


def normal_equations(T: np.ndarray, X: np.ndarray, f: np.ndarray, p: np.ndarray, uv: np.ndarray, fx: float,
                     fy: float, cx: float, cy: float, delta: float, fc: np.ndarray, F: int):
    """The Huber-weighted (IRLS) Gauss-Newton normal equations of the reprojection cost.

    Returns:
        ``Hcc (6F, 6F)`` (block diagonal: each free pose's own 6 x 6 block), ``gc (6F,)``,
        ``Hpp (P, 3, 3)``, ``gp (P, 3)`` and the pose-point coupling ``Hcp (M, 6, 3)`` per
        observation (zero in a fixed frame): ``sum_m w_m J_m^T J_m`` and ``sum_m w_m J_m^T r_m``
        split by block, ``J_m = d r_m / d (xi_f, X_p)`` (2 x 9: the pose's left twist, then the
        point), ``w_m`` the Huber weight of ``r_m``.
    """
    T, X, f, p, uv, fc = _f64(T), _f64(X), _i64(f), _i64(p), _f64(uv), _i64(fc)
    M, P = len(f), len(X)
    Hcc, gc = np.zeros((6 * F, 6 * F)), np.zeros(6 * F)
    Hpp, gp, Hcp = np.zeros((P, 3, 3)), np.zeros((P, 3)), np.zeros((M, 6, 3))
    _c.normal_equations(T, X, f, p, uv, fc, len(T), P, M, F, fx, fy, cx, cy, float(delta), Hcc, gc, Hpp, gp, Hcp)
    return Hcc, gc, Hpp, gp, Hcp


def point_groups(p: np.ndarray, P: int) -> tuple[np.ndarray, np.ndarray]:
    """The observations grouped by point (CSR): point ``q``'s are ``order[indptr[q]:indptr[q + 1]]``,
    in observation order; ``(order (M,), indptr (P + 1,))``."""
    p = _i64(p)
    order = np.argsort(p, kind="stable").astype(np.int64)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(p, minlength=P))]).astype(np.int64)
    return order, indptr


def schur_complement(Hcp: np.ndarray, Hpp: np.ndarray, gp: np.ndarray, lam: float, fc: np.ndarray,
                     order: np.ndarray, indptr: np.ndarray, F: int):
    """The points eliminated from the damped normal equations (Schur complement).

    Args:
        Hcp, Hpp, gp, fc: as :func:`normal_equations`'s; ``lam``: the LM damping added to every
            point block's diagonal.
        order, indptr: :func:`point_groups`.
    Returns:
        ``(Hcp Hpp^-1 Hpc (6F, 6F), Hcp Hpp^-1 gp (6F,), Hpp^-1 (P, 3, 3))``, ``Hpp`` damped.
    """
    Hcp, Hpp, gp, fc, order, indptr = _f64(Hcp), _f64(Hpp), _f64(gp), _i64(fc), _i64(order), _i64(indptr)
    M, P = len(Hcp), len(Hpp)
    red, rhs, Hinv = np.zeros((6 * F, 6 * F)), np.zeros(6 * F), np.zeros((P, 3, 3))
    _c.schur_complement(Hcp, Hpp, gp, fc, order, indptr, M, P, F, float(lam), red, rhs, Hinv)
    return red, rhs, Hinv


def back_substitute(Hcp: np.ndarray, Hinv: np.ndarray, gp: np.ndarray, dc: np.ndarray, fc: np.ndarray,
                    order: np.ndarray, indptr: np.ndarray) -> np.ndarray:
    """The points' step for the pose step ``dc (F, 6)``: ``dX_q = -Hpp_q^-1 (gp_q + sum_m Hcp_m^T dc_f)``
    over point ``q``'s observations in free frames; ``(P, 3)``."""
    Hcp, Hinv, gp, dc = _f64(Hcp), _f64(Hinv), _f64(gp), _f64(dc)
    fc, order, indptr = _i64(fc), _i64(order), _i64(indptr)
    P = len(Hinv)
    dX = np.zeros((P, 3))
    _c.back_substitute(Hcp, Hinv, gp, dc, fc, order, indptr, len(Hcp), P, len(dc), dX)
    return dX
