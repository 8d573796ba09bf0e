"""Sparse point bundle adjustment (stvo.geom.point_ba) on a synthetic scene with known poses and points."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stvo.geom.point_ba import point_ba, reprojection, se3_exp
from tests.geom.point_scene import K, point_scene


def _scene(n_frames=25, n_points=500, seed=0):
    """World-to-camera poses, points and every visible point's exact observation, flattened."""
    T_wc, X, views, rng = point_scene(n_frames, n_points, seed)
    f = np.concatenate([np.full(len(ids), k) for k, (ids, _, _) in enumerate(views)])
    p = np.concatenate([ids for ids, _, _ in views])
    uv = np.concatenate([uv for _, uv, _ in views])
    return np.linalg.inv(T_wc), X, f, p, uv, rng


def test_se3_exp_rotation_matches_scipy_and_small_angle_is_continuous():
    xi = np.array([[0.3, -0.2, 0.5, 1.0, 2.0, -1.0], [1e-10, 0, 0, 0.1, 0, 0]])
    T = se3_exp(xi)
    np.testing.assert_allclose(T[:, :3, :3], Rotation.from_rotvec(xi[:, :3]).as_matrix(), atol=1e-12)
    # translation: V v with V = sum_n W^n / (n+1)!  (series, to high order)
    w = xi[0, :3]
    Wm = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    V, term = np.eye(3), np.eye(3)
    for n in range(1, 25):
        term = term @ Wm / (n + 1)
        V = V + term
    np.testing.assert_allclose(T[0, :3, 3], V @ xi[0, 3:], atol=1e-12)
    np.testing.assert_allclose(T[1, :3, 3], xi[1, 3:], atol=1e-9)


def test_noise_free_observations_recover_the_true_poses_from_a_perturbed_start():
    T_cw, X, f, p, uv, rng = _scene()
    T0 = se3_exp(rng.normal(0, 0.01, (len(T_cw), 6))) @ T_cw
    T0[:2] = T_cw[:2]  # two fixed poses fix the gauge including the scale
    X0 = X + rng.normal(0, 0.1, X.shape)
    assert np.abs(reprojection(T0, X0, f, p, uv, K)[0]).max() > 5.0
    res = point_ba(T0, X0, f, p, uv, K, fixed=[0, 1], iterations=50)
    assert res.rms_px[1] < 1e-6
    np.testing.assert_allclose(res.T_cw, T_cw, atol=1e-6)
    seen = np.nonzero(np.bincount(p, minlength=len(X)) >= 2)[0]  # a single ray does not fix a depth
    np.testing.assert_allclose(res.X[seen], X[seen], atol=1e-5)
    np.testing.assert_array_equal(res.T_cw[:2], T0[:2])


def test_huber_keeps_gross_outliers_from_bending_the_poses():
    T_cw, X, f, p, uv, rng = _scene(seed=1)
    noisy = uv + rng.normal(0, 0.3, uv.shape)
    out = rng.random(len(uv)) < 0.05
    noisy[out] += rng.uniform(-25, 25, (out.sum(), 2))
    T0 = se3_exp(rng.normal(0, 0.005, (len(T_cw), 6))) @ T_cw
    T0[:2] = T_cw[:2]

    def pos_err(T):
        return np.abs(np.linalg.inv(T)[:, :3, 3] - np.linalg.inv(T_cw)[:, :3, 3]).max()

    robust = point_ba(T0, X, f, p, noisy, K, fixed=[0, 1], iterations=50)
    plain = point_ba(T0, X, f, p, noisy, K, fixed=[0, 1], iterations=50, huber_px=1e9)
    assert pos_err(robust.T_cw) < 0.05  # path length ~3 units
    assert pos_err(robust.T_cw) < 0.5 * pos_err(plain.T_cw)


def test_needs_a_fixed_pose():
    T_cw, X, f, p, uv, _ = _scene(n_frames=5, n_points=50)
    with pytest.raises(ValueError, match="fix at least one pose"):
        point_ba(T_cw, X, f, p, uv, K, fixed=[])
