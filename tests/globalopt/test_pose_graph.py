"""The Sim(3) pose graph (stvo.globalopt.pose_graph) against gtsam's own example and an analytic loop."""
from __future__ import annotations

import numpy as np

from stvo.globalopt import sim3
from stvo.globalopt.pose_graph import Edge, optimize, whitened_errors


def _planar(x: float, y: float, theta: float, s: float = 1.0) -> np.ndarray:
    c, si = np.cos(theta), np.sin(theta)
    return sim3.make(np.array([[c, -si, 0], [si, c, 0], [0, 0, 1.0]]), [x, y, 0.0], s)


def test_pose2_slam_example_numbers():
    """gtsam's Pose2SLAMExample (examples/Pose2SLAMExample.cpp): four odometry steps of 2 m with
    90-degree turns and a loop closure 5 -> 2, from its perturbed initial estimate; its optimised
    poses are (0,0,0), (2,0,0), (4,0,pi/2), (4,2,pi), (2,2,-pi/2). The same graph as Sim(3) edges
    (planar, scale 1) must give them, and match gtsam's own Pose2 solve."""
    import gtsam

    h = np.pi / 2
    meas = [(0, 1, (2, 0, 0)), (1, 2, (2, 0, h)), (2, 3, (2, 0, h)), (3, 4, (2, 0, h)), (4, 1, (2, 0, h))]
    sig = np.array([0.1, 0.1, 0.1, 0.2, 0.2, 0.2, 0.1])
    edges = [Edge(i, j, _planar(*m), sig, "loop" if n == 4 else "odometry") for n, (i, j, m) in enumerate(meas)]
    init = [(0.0, 0.0, 0.0), (2.3, 0.1, -0.2), (4.1, 0.1, h), (4.0, 2.0, np.pi), (2.1, 2.1, -h)]
    res = optimize(np.stack([_planar(*p) for p in init]), edges, max_loop_chi2=24.3)
    expected = [(0, 0, 0), (2, 0, 0), (4, 0, h), (4, 2, np.pi), (2, 2, -h)]
    # gtsam's own Pose2 solve of the example
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(0, 0, 0), gtsam.noiseModel.Diagonal.Sigmas(np.array([0.3, 0.3, 0.1]))))
    for i, j, m in meas:
        graph.add(gtsam.BetweenFactorPose2(i, j, gtsam.Pose2(*m), gtsam.noiseModel.Diagonal.Sigmas(np.array([0.2, 0.2, 0.1]))))
    values = gtsam.Values()
    for k, p in enumerate(init):
        values.insert(k, gtsam.Pose2(*p))
    ref = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    for k, (x, y, th) in enumerate(expected):
        X = res.X[k]
        assert np.allclose(X[:3, 3], [x, y, 0], atol=1e-6)
        assert abs(np.angle(np.exp(1j * (np.arctan2(X[1, 0], X[0, 0]) - th)))) < 1e-6
        assert abs(sim3.scale(X) - 1) < 1e-9
        p = ref.atPose2(k)
        assert np.allclose(X[:2, 3], [p.x(), p.y()], atol=1e-5)
    assert res.kept == [4] and res.removed == []
    assert res.error[1] < 1e-12 < res.error[0]


def test_scale_drift_loop_analytic():
    """n odometry edges each measuring a relative scale e^delta (the truth: 1) and a loop edge
    n -> 0 measuring 1, all with one log-scale sigma: the cycle's inconsistency n delta is shared
    equally by its n + 1 edges, so node k's log-scale is k delta / (n + 1) exactly (rotation and
    translation identity: the log-scale is then linear)."""
    n, delta = 9, 0.05
    sig = np.full(7, 0.01)
    edges = [Edge(k, k + 1, sim3.make(np.eye(3), np.zeros(3), np.exp(delta)), sig) for k in range(n)]
    edges.append(Edge(n, 0, np.eye(4), sig, "loop"))
    X0 = np.stack([sim3.make(np.eye(3), np.zeros(3), np.exp(delta * k)) for k in range(n + 1)])
    res = optimize(X0, edges)
    got = np.log(sim3.scale(res.X))
    assert np.allclose(got, delta * np.arange(n + 1) / (n + 1), atol=1e-9)
    assert np.allclose(res.X[:, :3, 3], 0, atol=1e-9)


def test_wrong_loop_removed_among_consistent_ones():
    """A square loop walked twice with exact odometry, three correct loop edges and one 2 m off:
    the wrong one is the one removed, and the poses are the truth."""
    h = np.pi / 2
    truth = np.stack([_planar(*p) for p in [(0, 0, 0), (2, 0, h), (2, 2, np.pi), (0, 2, -h)] * 2])
    sig = np.array([0.01, 0.01, 0.01, 0.02, 0.02, 0.02, 0.01])
    rel = lambda i, j: sim3.inverse(truth[i]) @ truth[j]  # noqa: E731
    edges = [Edge(k, k + 1, rel(k, k + 1), sig) for k in range(7)]
    edges += [Edge(0, 4, rel(0, 4), 2 * sig, "loop"), Edge(1, 5, rel(1, 5), 2 * sig, "loop"),
              Edge(3, 7, rel(3, 7), 2 * sig, "loop")]
    wrong = rel(2, 6).copy()
    wrong[0, 3] += 2.0
    edges.append(Edge(2, 6, wrong, 2 * sig, "loop"))
    X0 = truth.copy()
    X0[4:, 0, 3] += 0.3  # drifted start
    res = optimize(X0, edges, max_loop_chi2=24.3)
    assert res.removed == [len(edges) - 1]
    assert np.allclose(res.X, truth, atol=1e-6)
    assert np.all(whitened_errors(res.X, [edges[n] for n in res.kept]) < 1e-9)
