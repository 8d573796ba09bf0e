"""ATE / RPE reproduce evo's command-line tools (evo_ape, evo_rpe) on evo's reference trajectories,
and the KITTI drift metric against analytic cases and an independent transcription of the devkit rule."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stvo.data.poses import MAX_TIME_DIFF
from stvo.data.trajectory_io import read_kitti, read_tum
from stvo.errors import InputError
from stvo.eval.ate import ate
from stvo.eval.kitti_odometry import KITTI_LENGTHS_M, kitti_drift
from stvo.eval.rpe import rpe

EVO_DEFAULT_T_MAX_DIFF = 0.01  # evo_ape / evo_rpe --t_max_diff default (s)
EVO_BIN = Path(sys.executable).parent  # evo's console scripts live next to the venv's python


def _evo(tool: str, *args: str) -> float:
    """Run ``evo_ape`` / ``evo_rpe`` and return the rmse it prints."""
    exe = EVO_BIN / tool
    if not exe.is_file():
        pytest.skip(f"{tool} not installed next to {sys.executable}")
    out = subprocess.run([str(exe), *args, "--no_warnings"], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "MPLBACKEND": "Agg"})
    assert out.returncode == 0, out.stderr
    m = re.search(r"^\s*rmse\s+([0-9.eE+-]+)\s*$", out.stdout, re.M)
    assert m, out.stdout
    return float(m.group(1))


def _kitti(path):
    T = read_kitti(path)
    return np.arange(len(T), dtype=np.float64), T


# (format, reference, estimate, the issue's evo_ape -as rmse measured with evo 1.38.1)
CASES = [
    ("kitti", "KITTI_00_gt.txt", "KITTI_00_ORB.txt", 0.938),
    ("kitti", "KITTI_00_gt.txt", "KITTI_00_SPTAM.txt", 3.635),
    ("tum", "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt", 0.0098),
    ("tum", "fr2_desk_groundtruth.txt", "fr2_desk_ORB_kf_mono.txt", 0.0077),
]


@pytest.mark.parametrize("fmt,ref,est,issue_rmse", CASES, ids=[c[2] for c in CASES])
def test_ate_reproduces_evo_ape_cli(shared_data, fmt, ref, est, issue_rmse):
    d = shared_data / "trajectories"
    read = _kitti if fmt == "kitti" else read_tum
    # evo_ape's own default association tolerance, with which the issue's numbers were measured
    ours = ate(*read(d / est), *read(d / ref), align="sim3", max_diff=EVO_DEFAULT_T_MAX_DIFF)
    cli = _evo("evo_ape", fmt, str(d / ref), str(d / est), "-as")
    assert ours.rmse == pytest.approx(cli, rel=1e-5, abs=1e-6)  # the CLI prints 6 decimals
    assert ours.rmse == pytest.approx(issue_rmse, rel=0.01, abs=1e-4)


def test_rpe_reproduces_evo_rpe_cli(shared_data):
    d = shared_data / "trajectories"
    # KITTI 00, 100 m steps (metres), translation part, Sim(3) aligned
    gt, orb = _kitti(d / "KITTI_00_gt.txt"), _kitti(d / "KITTI_00_ORB.txt")
    r = rpe(*orb, *gt, delta=100, delta_unit="m", align="sim3")
    cli = _evo("evo_rpe", "kitti", str(d / "KITTI_00_gt.txt"), str(d / "KITTI_00_ORB.txt"), "-as",
               "--delta", "100", "--delta_unit", "m")
    assert r.trans_rmse == pytest.approx(cli, rel=1e-5) and r.n_pairs > 10
    # TUM fr2_desk, per frame, rotation angle in degrees (alignment does not change relative rotations)
    ref, est = d / "fr2_desk_groundtruth.txt", d / "fr2_desk_ORB_kf_mono.txt"
    r = rpe(*read_tum(est), *read_tum(ref), delta=1, delta_unit="frames", align="sim3")
    cli = _evo("evo_rpe", "tum", str(ref), str(est), "-as", "--delta", "1", "--delta_unit", "f",
               "--pose_relation", "angle_deg", "--t_max_diff", str(MAX_TIME_DIFF))
    assert r.rot_rmse_deg == pytest.approx(cli, rel=1e-5, abs=1e-6)
    with pytest.raises(InputError, match="delta_unit"):
        rpe(*read_tum(est), *read_tum(ref), delta_unit="s")


# ---------------------------------------------------------------------------------------------
# KITTI drift
# ---------------------------------------------------------------------------------------------
def _line(n, spacing, rot_per_m=0.0):
    """Camera moving along +z by ``spacing`` per frame, rolling about z by ``rot_per_m`` rad per metre."""
    T = np.tile(np.eye(4), (n, 1, 1))
    z = np.arange(n) * spacing
    T[:, 2, 3] = z
    T[:, :3, :3] = Rotation.from_rotvec(np.outer(z * rot_per_m, [0, 0, 1.0])).as_matrix()
    return T


def _devkit_segments(dist, lengths=KITTI_LENGTHS_M, step=10):
    """Independent transcription of evaluate_odometry.cpp's segment choice: (first, last, L) triples."""
    out = []
    for first in range(0, len(dist), step):
        for L in lengths:
            last = next((i for i in range(first, len(dist)) if dist[i] > dist[first] + L), None)
            if last is not None:
                out.append((first, last, L))
    return out


def test_kitti_drift_analytic_scale_error_and_rotation_drift():
    n, spacing = 1300, 0.7  # 909 m straight line: every length 100..800 has segments
    t = np.arange(n, dtype=np.float64)
    gt = _line(n, spacing)
    dist = np.arange(n) * spacing
    segs = _devkit_segments(dist)
    # 1) the estimate travels 5% too far, no alignment: |t(E)| = 0.05 * (true segment length)
    est = gt.copy()
    est[:, :3, 3] *= 1.05
    d = kitti_drift(t, est, t, gt, align="none")
    expected_t = np.mean([0.05 * (dist[b] - dist[a]) / L for a, b, L in segs])
    assert d.n_segments == len(segs)
    assert d.t_err_pct == pytest.approx(100 * expected_t, rel=1e-9)
    assert d.r_err_deg_per_100m == pytest.approx(0.0, abs=1e-6)
    assert set(d.per_length) == set(KITTI_LENGTHS_M)
    # ...and Sim(3) alignment removes a pure scale error (on a circle: a line is degenerate for Umeyama)
    ang = dist / 200.0
    circle = np.tile(np.eye(4), (n, 1, 1))
    circle[:, :3, :3] = Rotation.from_rotvec(np.outer(ang, [0, 1.0, 0])).as_matrix()
    circle[:, 0, 3], circle[:, 2, 3] = 200.0 * (1 - np.cos(ang)), 200.0 * np.sin(ang)
    est = circle.copy()
    est[:, :3, 3] *= 0.3
    assert kitti_drift(t, est, t, circle, align="none").t_err_pct > 50
    assert kitti_drift(t, est, t, circle, align="sim3").t_err_pct == pytest.approx(0.0, abs=1e-6)
    # 2) the estimate rolls 1 degree per 100 m about its (straight) direction of travel: positions
    # are exact, E is a pure rotation of omega * (true segment length)
    omega = np.radians(1.0) / 100.0
    est = _line(n, spacing, rot_per_m=omega)
    d = kitti_drift(t, est, t, gt, align="none")
    expected_r = np.mean([omega * (dist[b] - dist[a]) / L for a, b, L in segs])
    assert d.t_err_pct == pytest.approx(0.0, abs=1e-8)
    assert d.r_err_deg_per_100m == pytest.approx(np.degrees(expected_r) * 100, rel=1e-9)
    assert d.r_err_deg_per_100m == pytest.approx(1.0, rel=0.02)  # ~1 deg / 100 m, as built


def test_kitti_drift_matches_devkit_transcription_on_kitti00(shared_data):
    d = shared_data / "trajectories"
    (t, gt), (_, est) = _kitti(d / "KITTI_00_gt.txt"), _kitti(d / "KITTI_00_ORB.txt")
    res = kitti_drift(t, est, t, gt, align="sim3")
    # independent computation: Sim(3) from our evo-backed ATE, then the devkit's loops
    S = ate(t, est, t, gt, align="sim3").alignment
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    P = est.copy()
    P[:, :3, :3] = (S[:3, :3] / s) @ est[:, :3, :3]
    P[:, :3, 3] = est[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))])
    t_errs, r_errs = [], []
    for a, b, L in _devkit_segments(dist):
        E = np.linalg.inv(np.linalg.inv(P[a]) @ P[b]) @ (np.linalg.inv(gt[a]) @ gt[b])
        t_errs.append(np.linalg.norm(E[:3, 3]) / L)
        r_errs.append(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)) / L)
    assert res.n_segments == len(t_errs)
    assert res.t_err_pct == pytest.approx(100 * np.mean(t_errs), rel=1e-6)
    # the file's rotations carry ~1e-7 rounding, which evo's SE(3) check needs orthonormalised away;
    # acos near 1 amplifies that to ~1e-5 relative on these small angles
    assert res.r_err_deg_per_100m == pytest.approx(np.degrees(np.mean(r_errs)) * 100, rel=1e-3)
    assert 0.1 < res.t_err_pct < 20  # a working SLAM system on KITTI 00


def test_kitti_drift_short_trajectory_has_no_segment():
    t = np.arange(50, dtype=np.float64)
    gt = _line(50, 1.0)  # 49 m
    d = kitti_drift(t, gt, t, gt, align="none")
    assert d.t_err_pct is None and d.n_segments == 0 and d.path_length == pytest.approx(49.0)
