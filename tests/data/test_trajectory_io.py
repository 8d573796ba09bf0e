"""Trajectory files: exact round trips (TUM, KITTI, EuRoC csv) and reading real reference files."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stvo.data.trajectory_io import (
    read_euroc_csv,
    read_kitti,
    read_trajectory,
    read_tum,
    write_euroc_csv,
    write_kitti,
    write_tum,
)
from stvo.errors import InputError


def _random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = rng.normal(0, 10, (n, 3))
    return T


def test_tum_round_trip_exact(tmp_path):
    T = _random_poses(50)
    ts = 1403715273.262142976 + np.cumsum(np.random.default_rng(1).uniform(0.01, 0.1, 50))
    write_tum(tmp_path / "a.txt", ts, T)
    ts1, T1 = read_tum(tmp_path / "a.txt")
    assert np.array_equal(ts1, ts)  # timestamps bit for bit
    assert np.array_equal(T1[:, :3, 3], T[:, :3, 3])  # translations bit for bit
    assert np.abs(T1 - T).max() < 1e-14  # one matrix -> quaternion conversion
    # written again: same timestamps / translations text, quaternions within a few ulp
    write_tum(tmp_path / "b.txt", ts1, T1)
    a = np.loadtxt(tmp_path / "a.txt")
    b = np.loadtxt(tmp_path / "b.txt")
    assert np.array_equal(a[:, :4], b[:, :4])
    assert np.abs(a[:, 4:] - b[:, 4:]).max() < 1e-15


def test_kitti_round_trip_exact(tmp_path):
    T = _random_poses(30, seed=2)
    write_kitti(tmp_path / "k.txt", T)
    assert np.array_equal(read_kitti(tmp_path / "k.txt"), T)


def test_euroc_round_trip_exact_ns(tmp_path):
    T = _random_poses(20, seed=3)
    ns = 1403715273262142976 + np.arange(20, dtype=np.int64) * 5_000_123
    write_euroc_csv(tmp_path / "e.csv", ns, T)
    ns1, T1 = read_euroc_csv(tmp_path / "e.csv", return_ns=True)
    assert ns1.dtype == np.int64 and np.array_equal(ns1, ns)
    assert np.array_equal(T1[:, :3, 3], T[:, :3, 3])
    assert np.abs(T1 - T).max() < 1e-14
    write_euroc_csv(tmp_path / "f.csv", ns1, T1)
    a = np.loadtxt(tmp_path / "e.csv", delimiter=",", dtype=np.float64)
    b = np.loadtxt(tmp_path / "f.csv", delimiter=",", dtype=np.float64)
    assert np.array_equal(a[:, :4], b[:, :4]) and np.abs(a[:, 4:] - b[:, 4:]).max() < 1e-15


def test_real_reference_files_match_evo(shared_data, tmp_path):
    """Our readers agree with evo's file interface on the shared reference trajectories."""
    from evo.tools import file_interface

    tum = shared_data / "trajectories" / "freiburg1_xyz-groundtruth.txt"
    ts, T = read_tum(tum)
    ref = file_interface.read_tum_trajectory_file(str(tum))
    assert np.array_equal(ts, ref.timestamps)
    assert np.abs(T - np.array(ref.poses_se3)).max() < 1e-12

    kit = shared_data / "trajectories" / "KITTI_00_gt.txt"
    refk = file_interface.read_kitti_poses_file(str(kit))
    assert np.abs(read_kitti(kit) - np.array(refk.poses_se3)).max() < 1e-12

    csv = shared_data / "trajectories" / "V102_groundtruth.csv"
    tse, Te = read_euroc_csv(csv)
    refe = file_interface.read_euroc_csv_trajectory(str(csv))
    assert np.allclose(tse, refe.timestamps, rtol=0, atol=1e-6)
    assert np.abs(Te - np.array(refe.poses_se3)).max() < 1e-12
    # KITTI round trip of real data is exact too: read -> write -> read gives the same bits
    K = read_kitti(kit)
    write_kitti(tmp_path / "k.txt", K)
    K2 = read_kitti(tmp_path / "k.txt")
    assert K2.dtype == np.float64 and np.array_equal(K2.view(np.uint64), K.view(np.uint64))
    ts_k, K3 = read_trajectory(kit)  # dispatch: 12 numbers a row -> KITTI, no timestamps
    assert ts_k is None and np.array_equal(K3.view(np.uint64), K.view(np.uint64))


def test_read_trajectory_dispatch_and_errors(tmp_path):
    T = _random_poses(5, seed=4)
    write_tum(tmp_path / "t.txt", np.arange(5.0), T)
    write_euroc_csv(tmp_path / "e.csv", np.arange(5.0), T)
    assert read_trajectory(tmp_path / "t.txt")[1].shape == (5, 4, 4)
    assert np.allclose(read_trajectory(tmp_path / "e.csv")[0], np.arange(5.0))
    (tmp_path / "bad.txt").write_text("0 1 2 3\n")
    with pytest.raises(InputError, match="line 1: expected 8 numbers"):
        read_tum(tmp_path / "bad.txt")
    (tmp_path / "bad2.txt").write_text("0 1 2 x 4 5 6 7\n")
    with pytest.raises(InputError, match="expected numbers"):
        read_tum(tmp_path / "bad2.txt")
    with pytest.raises(InputError, match="not found"):
        read_kitti(tmp_path / "missing.txt")


def test_tum_rows_with_a_trailing_comment(tmp_path):
    """A row may end in a comment (an image name after the pose): the numbers before it are read."""
    T = _random_poses(3, seed=4)
    write_tum(tmp_path / "a.txt", np.arange(3) / 30.0, T)
    rows = (tmp_path / "a.txt").read_text().splitlines()
    (tmp_path / "b.txt").write_text("# header\n" + "\n".join(f"{r}  # IMG_{i}.jpg" for i, r in enumerate(rows)) + "\n")
    ts, Tb = read_tum(tmp_path / "b.txt")
    ts0, Ta = read_tum(tmp_path / "a.txt")
    assert np.array_equal(ts, ts0) and np.array_equal(Tb, Ta)
