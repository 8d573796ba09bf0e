"""A Sim(3) pose graph over keyframes, solved with gtsam (Levenberg-Marquardt).

Nodes are camera-to-world similarities ``X_k`` (:mod:`stvo.globalopt.sim3`; the VO's ``T_wc`` with
scale 1 to start). An edge ``(i, j, S_ij)`` measures ``X_i^-1 X_j``, the map from ``j``'s camera
points to ``i``'s (``gtsam.BetweenFactorSimilarity3``, error ``Log(S_ij^-1 X_i^-1 X_j)`` in gtsam's
tangent order: rotation, translation, log-scale). The first node is held by a tight prior (the
gauge: the VO's first keyframe, its position, orientation and scale). Every edge is Gaussian (as in
ORB-SLAM's essential graph and DPV-SLAM's loop closure: a robust kernel would ignore exactly the
loops that must correct a large drift); after a solve the loop edge with the largest whitened
error beyond a chi-square bound is removed and the graph solved again, until every loop edge
passes (one wrong loop among consistent ones stands out; a single loop has to be right, which the
verification sees to).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stvo.globalopt import sim3

# Prior holding the first node (whitened): far tighter than any edge, so it fixes the gauge only.
GAUGE_SIGMA = 1e-6
# Levenberg-Marquardt: iterations at most and relative error decrease to stop at (gtsam's defaults
# are 100 and 1e-5).
LM_MAX_ITERATIONS = 100
LM_REL_TOL = 1e-8


@dataclass
class Edge:
    """``X_i^-1 X_j ~ S_ij`` with per-axis sigmas ``(7,)`` (rotation 3, translation 3, log-scale)."""

    i: int
    j: int
    S_ij: np.ndarray
    sigmas: np.ndarray
    kind: str = "odometry"  # "odometry" | "break" | "loop"


@dataclass
class PoseGraphResult:
    """Optimised camera-to-world similarities ``X`` (K, 4, 4), the loop edges kept (indices into the
    edge list) and removed, and the whitened error before / after (sum of squares)."""

    X: np.ndarray
    kept: list[int] = field(default_factory=list)
    removed: list[int] = field(default_factory=list)
    error: tuple[float, float] = (0.0, 0.0)
    iterations: int = 0


def whitened_errors(X: np.ndarray, edges: list[Edge]) -> np.ndarray:
    """(E,) squared whitened error of every edge at the similarities ``X`` (no kernel)."""
    import gtsam

    out = np.zeros(len(edges))
    for n, e in enumerate(edges):
        err = gtsam.Similarity3.Logmap(sim3.to_gtsam(e.S_ij).between(sim3.to_gtsam(X[e.i]).between(sim3.to_gtsam(X[e.j]))))
        out[n] = float(((np.asarray(err) / e.sigmas) ** 2).sum())
    return out


def _solve(X0: np.ndarray, edges: list[Edge], use: list[int]):
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorSimilarity3(0, sim3.to_gtsam(X0[0]), gtsam.noiseModel.Isotropic.Sigma(7, GAUGE_SIGMA)))
    for n in use:
        e = edges[n]
        graph.add(gtsam.BetweenFactorSimilarity3(e.i, e.j, sim3.to_gtsam(e.S_ij),
                                                   gtsam.noiseModel.Diagonal.Sigmas(np.asarray(e.sigmas, np.float64))))
    values = gtsam.Values()
    for k in range(len(X0)):
        values.insert(k, sim3.to_gtsam(X0[k]))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(LM_MAX_ITERATIONS)
    params.setRelativeErrorTol(LM_REL_TOL)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    res = opt.optimize()
    X = np.stack([sim3.from_gtsam(res.atSimilarity3(k)) for k in range(len(X0))])
    return X, graph.error(values), graph.error(res), opt.iterations()


def optimize(X0: np.ndarray, edges: list[Edge], max_loop_chi2: float | None = None) -> PoseGraphResult:
    """Solve the graph from the initial similarities ``X0`` (K, 4, 4).

    With ``max_loop_chi2``: loop edges (``kind == "loop"``) whose squared whitened error after the
    solve exceeds it are removed and the graph solved again from ``X0`` (until none is removed).
    """
    X0 = np.asarray(X0, np.float64)
    use = list(range(len(edges)))
    removed: list[int] = []
    err0 = None
    while True:
        X, e_before, e_after, iters = _solve(X0, edges, use)
        err0 = e_before if err0 is None else err0
        if max_loop_chi2 is None:
            break
        loops = [n for n in use if edges[n].kind == "loop"]
        if not loops:
            break
        chi2 = whitened_errors(X, [edges[n] for n in loops])
        bad = [n for n, c in zip(loops, chi2) if c > max_loop_chi2]
        if not bad:
            break
        worst = loops[int(np.argmax(chi2))]  # one at a time: a wrong edge distorts its neighbours' errors
        use.remove(worst)
        removed.append(worst)
    kept = [n for n in use if edges[n].kind == "loop"]
    return PoseGraphResult(X, kept, removed, (float(err0), float(e_after)), int(iters))
