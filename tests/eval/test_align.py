"""Umeyama alignment against known transforms and an independent estimator (Open3D)."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from stvo.errors import InputError
from stvo.eval.align import apply_sim3, sim3_matrix, transform_poses, umeyama


def _random_sim3(rng):
    R = Rotation.random(random_state=rng).as_matrix()
    return float(rng.uniform(0.3, 3.0)), R, rng.normal(size=3) * 5


def test_umeyama_recovers_known_sim3():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    s, R, t = _random_sim3(rng)
    dst = s * src @ R.T + t
    s_e, R_e, t_e = umeyama(src, dst, with_scale=True)
    assert s_e == pytest.approx(s, rel=1e-10)
    np.testing.assert_allclose(R_e, R, atol=1e-10)
    np.testing.assert_allclose(t_e, t, atol=1e-9)
    np.testing.assert_allclose(apply_sim3(s_e, R_e, t_e, src), dst, atol=1e-9)


def test_umeyama_se3_keeps_unit_scale_and_recovers_rigid():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    _, R, t = _random_sim3(rng)
    dst = src @ R.T + t
    s_e, R_e, t_e = umeyama(src, dst, with_scale=False)
    assert s_e == 1.0
    np.testing.assert_allclose(R_e, R, atol=1e-10)
    np.testing.assert_allclose(t_e, t, atol=1e-9)


def test_umeyama_matches_open3d_on_noisy_points():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(100, 3))
    s, R, t = _random_sim3(rng)
    dst = s * src @ R.T + t + rng.normal(scale=0.05, size=src.shape)
    s_e, R_e, t_e = umeyama(src, dst)
    est = o3d.pipelines.registration.TransformationEstimationPointToPoint(with_scaling=True)
    corr = o3d.utility.Vector2iVector(np.stack([np.arange(100), np.arange(100)], 1))
    M_o3d = est.compute_transformation(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src)),
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst)),
        corr,
    )
    np.testing.assert_allclose(sim3_matrix(s_e, R_e, t_e), M_o3d, atol=1e-9)
    assert abs(np.linalg.det(R_e) - 1) < 1e-12


def test_umeyama_no_reflection_for_planar_mirrored_points():
    # mirrored points: the best orthogonal map is a reflection; Umeyama must return a rotation
    rng = np.random.default_rng(3)
    src = rng.normal(size=(30, 3))
    dst = src * np.array([1.0, 1.0, -1.0])
    _, R_e, _ = umeyama(src, dst)
    assert np.linalg.det(R_e) == pytest.approx(1.0)


def test_transform_poses_moves_centres_and_rotations():
    rng = np.random.default_rng(4)
    s, R, t = _random_sim3(rng)
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = Rotation.random(5, random_state=rng).as_matrix()
    T[:, :3, 3] = rng.normal(size=(5, 3))
    out = transform_poses(s, R, t, T)
    np.testing.assert_allclose(out[:, :3, 3], s * T[:, :3, 3] @ R.T + t, atol=1e-12)
    np.testing.assert_allclose(out[:, :3, :3], R @ T[:, :3, :3], atol=1e-12)


@pytest.mark.parametrize(
    "src,dst",
    [
        (np.zeros((2, 3)), np.zeros((2, 3))),  # too few
        (np.ones((5, 3)), np.zeros((5, 3))),  # coincident source
        (np.zeros((5, 2)), np.zeros((5, 2))),  # wrong shape
    ],
)
def test_umeyama_rejects_degenerate_input(src, dst):
    with pytest.raises(InputError):
        umeyama(src, dst)


def test_scale_poses_moves_positions_only():
    from scipy.spatial.transform import Rotation

    from stvo.eval.align import scale_poses

    T = np.tile(np.eye(4), (20, 1, 1))
    T[:, :3, :3] = Rotation.random(20, random_state=4).as_matrix()
    T[:, :3, 3] = np.random.default_rng(4).normal(size=(20, 3))
    S = scale_poses(T, 0.37)
    np.testing.assert_array_equal(S[:, :3, :3], T[:, :3, :3])
    np.testing.assert_array_equal(S[:, :3, 3], T[:, :3, 3] * 0.37)  # bit for bit: the identity rotation is exact
    np.testing.assert_array_equal(S[:, 3], T[:, 3])
