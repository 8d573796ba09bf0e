"""The sparse frontend's map pieces against references: a dict for the point map, exact geometry for
triangulation, BA and the keyframe depth rasterisation."""
from __future__ import annotations

import numpy as np
import pytest

from stvo.geom.point_ba import se3_exp
from stvo.vo.sparse.point_map import (PointMap, SparseKeyframe, bundle_adjust, keyframe_depth, scale_gauge,
                                sorted_observations, triangulate_newest)

K = np.array([200.0, 200.0, 160.0, 120.0])
SIZE = (240, 320)


def _project(T_cw, X):
    Xc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    return np.c_[K[0] * Xc[:, 0] / Xc[:, 2] + K[2], K[1] * Xc[:, 1] / Xc[:, 2] + K[3]], Xc[:, 2]


def _scene(n_frames=4, n_points=300, step=0.2, seed=0):
    """Cameras moving along x, looking down +z at points 3-8 m away; observations of every point in view."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-3, 3 + step * n_frames, n_points), rng.uniform(-2, 2, n_points), rng.uniform(3, 8, n_points)]
    kfs = []
    for k in range(n_frames):
        T = np.eye(4)
        T[0, 3] = -step * k
        uv, z = _project(T, X)
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < SIZE[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < SIZE[0])
        ids, xy = sorted_observations(np.nonzero(ok)[0], uv[ok])
        kfs.append(SparseKeyframe(k, T, ids, xy))
    return X, kfs


def test_point_map_matches_a_dict():
    rng = np.random.default_rng(1)
    pm, ref = PointMap(), {}
    for _ in range(30):
        ids = rng.choice(200, size=rng.integers(1, 20), replace=False)
        X = rng.normal(size=(len(ids), 3))
        pm.set(ids, X)
        ref.update({int(i): x for i, x in zip(ids, X)})
        gone = rng.choice(200, size=5, replace=False)
        pm.remove(gone)
        for g in gone:
            ref.pop(int(g), None)
    assert pm.ids.tolist() == sorted(ref) and np.all(np.diff(pm.ids) > 0)
    q = np.arange(-3, 205)
    has, idx = pm.find(q)
    assert has.tolist() == [int(i) in ref for i in q]
    assert np.array_equal(pm.X[idx[has]], np.stack([ref[int(i)] for i in q[has]]))
    keep = np.array(sorted(ref))[::2]
    pm.keep_only(np.r_[keep, 999])
    assert pm.ids.tolist() == keep.tolist()


def test_triangulation_is_exact_and_gated_by_angle():
    X, kfs = _scene()
    pm = PointMap()
    n = triangulate_newest(kfs[:2], pm, K, min_angle_deg=0.0, outlier_px=1.0)
    shared = np.intersect1d(kfs[0].ids, kfs[1].ids)
    assert n == len(shared) == len(pm) > 100
    assert np.abs(pm.X - X[pm.ids]).max() < 1e-6  # exact up to the solver's 1e-12 regulariser
    # a 0.2 m baseline at 3-8 m gives 1.4-3.8 degree rays: a 3-degree gate keeps only the near points
    pm3 = PointMap()
    triangulate_newest(kfs[:2], pm3, K, min_angle_deg=3.0, outlier_px=1.0)
    depth = X[pm3.ids, 2]
    assert 0 < len(pm3) < n and depth.max() < 0.2 / np.radians(3.0) + 1e-6
    # already mapped tracks are not triangulated again
    assert triangulate_newest(kfs[:2], pm, K, 0.0, 1.0) == 0


def test_bundle_adjust_recovers_poses_and_holds_the_scale():
    X, kfs = _scene(n_frames=5)
    truth = [kf.T_cw.copy() for kf in kfs]
    pm = PointMap()
    has = np.isin(np.arange(len(X)), np.concatenate([kf.ids for kf in kfs]))
    rng = np.random.default_rng(2)
    pm.set(np.nonzero(has)[0], X[has] + rng.normal(0, 0.02, (has.sum(), 3)))
    for kf in kfs[2:]:
        kf.T_cw = se3_exp(rng.normal(0, 0.01, (1, 6)))[0] @ kf.T_cw
    info = bundle_adjust(kfs, pm, K, n_fixed=2, iterations=30, outlier_px=2.0)
    assert not info["rejected"] and info["removed"] == 0 and info["rms_px"] < 1e-3
    for kf, T in zip(kfs, truth):
        assert np.abs(kf.T_cw - T).max() < 1e-4
    # the gauge prior: frame 0 fixed and the length of the 0 -> 1 step held, its direction free
    X, kfs = _scene(n_frames=5, seed=3)
    pm = PointMap()
    pm.set(np.arange(len(X)), X * 1.0)
    kfs[1].T_cw = se3_exp(np.array([[0.0, 0.01, 0.0, 0.0, 0.0, 0.0]]))[0] @ kfs[1].T_cw
    step = np.linalg.norm((kfs[1].T_cw @ np.linalg.inv(kfs[0].T_cw))[:3, 3])
    prior = scale_gauge(np.stack([kf.T_cw for kf in kfs]))
    assert prior.pairs.tolist() == [[0, 1]] and np.linalg.matrix_rank(prior.info[0]) == 1
    bundle_adjust(kfs, pm, K, n_fixed=1, iterations=30, outlier_px=5.0, hold_scale=True)
    step_after = np.linalg.norm((kfs[1].T_cw @ np.linalg.inv(kfs[0].T_cw))[:3, 3])
    assert step_after == pytest.approx(step, rel=1e-4)
    assert np.abs(kfs[1].T_cw[:3, :3] - np.eye(3)).max() < 1e-4  # the rotation error was removed


def test_bundle_adjust_removes_outliers_and_rejects_a_degenerate_result():
    X, kfs = _scene(n_frames=4)
    pm = PointMap()
    pm.set(np.arange(len(X)), X)
    bad = kfs[3].ids[:5]
    kfs[3].xy[:5] += 25.0  # five gross mismatches
    info = bundle_adjust(kfs, pm, K, n_fixed=2, iterations=10, outlier_px=3.0)
    assert info["removed"] == 5 and not np.isin(bad, pm.ids).any()
    # every point behind the cameras (as after the scale passes through zero): nothing applied
    pm_flip = PointMap()
    pm_flip.set(pm.ids, -pm.X)
    before = [kf.T_cw.copy() for kf in kfs]
    info = bundle_adjust(kfs, pm_flip, K, n_fixed=2, iterations=1, outlier_px=3.0)
    assert info["rejected"] and len(pm_flip) == len(pm)
    assert all(np.array_equal(kf.T_cw, T) for kf, T in zip(kfs, before))


def test_keyframe_depth_is_the_median_inverse_depth_of_each_cell():
    # a fronto-parallel plane at z = 4 and a few points at z = 2 in one cell
    u, v = np.meshgrid(np.arange(4.5, 320, 16.0), np.arange(4.5, 120, 16.0))
    uv = np.c_[u.ravel(), v.ravel()]
    z = np.full(len(uv), 4.0)
    uv = np.r_[uv, [[4.6, 4.6], [5.0, 5.0], [6.0, 6.0]]]
    z = np.r_[z, [2.0, 2.0, 2.0]]  # the cell (0, 0) then holds 4, 2, 2, 2: median 1/2
    X = np.c_[(uv[:, 0] - K[2]) / K[0] * z, (uv[:, 1] - K[3]) / K[1] * z, z]
    pm = PointMap()
    pm.set(np.arange(len(X)), X)
    d = keyframe_depth(SparseKeyframe(0, np.eye(4), *sorted_observations(np.arange(len(X)), uv)), pm, SIZE)
    assert d["disps"].shape == (30, 40) and d["disps_up"].shape == d["confidence"].shape == SIZE
    assert d["disps"][0, 0] == pytest.approx(0.5)
    cells = d["confidence"][::8, ::8] > 0
    assert cells.sum() == 8 * 20  # every other cell of the top 15 rows holds a point
    assert np.allclose(d["disps"][cells][1:], 0.25)
    assert np.allclose(d["disps"][16:], 0.25)  # the empty bottom half takes its nearest filled cell
    assert d["confidence"][200:].max() == 0.0
    empty = keyframe_depth(SparseKeyframe(0, np.eye(4), np.zeros(0, np.int64), np.zeros((0, 2))), pm, SIZE)
    assert not empty["disps"].any() and not empty["confidence"].any()
