"""ATE against hand-computed values and against evo's own command-line API on real trajectories."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stvo.data.poses import MAX_TIME_DIFF
from stvo.errors import InputError
from stvo.eval.align import umeyama
from stvo.eval.ate import ate


def _poses(positions, rotations=None):
    n = len(positions)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = positions
    if rotations is not None:
        T[:, :3, :3] = rotations
    return T


def _read_tum(path):
    """Independent TUM reader (t tx ty tz qx qy qz qw) -> timestamps, T_wc."""
    a = np.loadtxt(path, comments="#")
    return a[:, 0], _poses(a[:, 1:4], Rotation.from_quat(a[:, 4:8]).as_matrix())  # scipy quat is xyzw


# square in the xy plane; the estimate lifts its corners alternately by +e / -e (a saddle)
SQUARE = np.array([[1.0, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]])
E = 0.1


def test_ate_hand_computed_saddle():
    t = np.arange(4.0)
    est = SQUARE + np.array([0, 0, 1.0])[None] * E * np.array([1, -1, 1, -1])[:, None]
    ref_T, est_T = _poses(SQUARE), _poses(est)
    # no alignment: every corner is off by e
    r = ate(t, est_T, t, ref_T, align="none")
    assert r.rmse == pytest.approx(E) and r.max == pytest.approx(E) and r.n_matched == 4
    # SE3: the cross-covariance is diag(2, 2, 0): R = I, t = 0, the error stays e
    r = ate(t, est_T, t, ref_T, align="se3")
    assert r.rmse == pytest.approx(E, abs=1e-12)
    np.testing.assert_allclose(r.alignment, np.eye(4), atol=1e-12)
    # Sim3: s = 2 / (2 + e^2) (Umeyama eq. 42), residual^2 = 2 (1 - s)^2 + s^2 e^2 at every corner
    s = 2.0 / (2.0 + E**2)
    expected = np.sqrt(2 * (1 - s) ** 2 + s**2 * E**2)
    r = ate(t, est_T, t, ref_T, align="sim3")
    assert r.scale == pytest.approx(s, rel=1e-12)
    assert r.rmse == pytest.approx(expected, rel=1e-10)
    assert r.median == pytest.approx(expected, rel=1e-10)


def test_ate_sim3_recovers_transformed_copy_and_associates_by_time():
    rng = np.random.default_rng(0)
    n = 40
    ref_t = np.arange(n) * 0.1
    ref_pos = np.cumsum(rng.normal(size=(n, 3)), axis=0)
    ref_rot = Rotation.random(n, random_state=rng).as_matrix()
    s, R, tr = 0.37, Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix(), np.array([2.0, -1, 5])
    # estimate = inverse similarity of the reference, every second frame, timestamps off by 3 ms
    est_pos = ((ref_pos - tr) @ R) / s
    est_T = _poses(est_pos, R.T @ ref_rot)[::2]
    r = ate(ref_t[::2] + 0.003, est_T, ref_t, _poses(ref_pos, ref_rot), align="sim3")
    assert r.n_matched == n // 2
    assert r.rmse < 1e-9
    assert r.scale == pytest.approx(s, rel=1e-9)
    np.testing.assert_allclose(r.alignment[:3, :3], s * R, atol=1e-9)


def test_ate_matches_evo_api_on_tum_fr1_xyz(shared_data):
    from evo.core import metrics, sync
    from evo.main_ape import ape
    from evo.tools import file_interface

    gt_path = shared_data / "trajectories" / "freiburg1_xyz-groundtruth.txt"
    est_path = shared_data / "trajectories" / "freiburg1_xyz-ORB_kf_mono.txt"
    ref_t, ref_T = _read_tum(gt_path)
    est_t, est_T = _read_tum(est_path)
    ours = ate(est_t, est_T, ref_t, ref_T, align="sim3", max_diff=0.01)

    # evo's own pipeline (as evo_ape tum gt est -as), from its own file reader
    traj_ref = file_interface.read_tum_trajectory_file(str(gt_path))
    traj_est = file_interface.read_tum_trajectory_file(str(est_path))
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est, max_diff=0.01)
    est_xyz = traj_est.positions_xyz.copy()  # evo's ape aligns traj_est in place
    res = ape(traj_ref, traj_est, metrics.PoseRelation.translation_part, align=True, correct_scale=True)
    assert ours.n_matched == traj_est.num_poses
    assert ours.rmse == pytest.approx(res.stats["rmse"], rel=1e-6)
    assert ours.mean == pytest.approx(res.stats["mean"], rel=1e-6)
    assert ours.max == pytest.approx(res.stats["max"], rel=1e-6)
    # and our own Umeyama on the associated positions gives the same alignment
    s, R, t = umeyama(est_xyz, traj_ref.positions_xyz)
    assert ours.scale == pytest.approx(s, rel=1e-6)
    aligned = s * est_xyz @ R.T + t
    rmse = np.sqrt(np.mean(np.sum((aligned - traj_ref.positions_xyz) ** 2, axis=1)))
    assert ours.rmse == pytest.approx(rmse, rel=1e-6)
    # the monocular ORB estimate is far from metric scale: unaligned it is much worse
    assert ate(est_t, est_T, ref_t, ref_T, align="none").rmse > 5 * ours.rmse


def test_ate_se3_matches_evo_on_rgbdslam(shared_data):
    from evo.core import metrics, sync
    from evo.main_ape import ape
    from evo.tools import file_interface

    gt_path = shared_data / "trajectories" / "freiburg1_xyz-groundtruth.txt"
    est_path = shared_data / "trajectories" / "freiburg1_xyz-rgbdslam.txt"
    ours = ate(*_read_tum(est_path), *_read_tum(gt_path), align="se3")
    traj_ref, traj_est = sync.associate_trajectories(
        file_interface.read_tum_trajectory_file(str(gt_path)),
        file_interface.read_tum_trajectory_file(str(est_path)),
        max_diff=MAX_TIME_DIFF,  # ate's default: the project's one association tolerance
    )
    res = ape(traj_ref, traj_est, metrics.PoseRelation.translation_part, align=True, correct_scale=False)
    assert ours.rmse == pytest.approx(res.stats["rmse"], rel=1e-6)
    assert ours.scale == 1.0


def test_ate_errors():
    t = np.arange(5.0)
    T = _poses(np.random.default_rng(0).normal(size=(5, 3)))
    with pytest.raises(InputError, match="align"):
        ate(t, T, t, T, align="bogus")
    with pytest.raises(InputError, match="matching|matched"):
        ate(t + 100.0, T, t, T)
    with pytest.raises(InputError, match="4, 4"):
        ate(t, T[:, :3], t, T)
    with pytest.raises(InputError):
        ate(t, _poses(np.zeros((5, 3))), t, T)  # static estimate: no Sim3 alignment
