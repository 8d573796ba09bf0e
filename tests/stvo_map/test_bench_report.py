"""Benchmark scoring and tables without VO runs: the 90%-posed rule, "-" / "n/a" cells, the mean."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stvo_map.bench.protocols import PROTOCOLS, find_sequences
from stvo_map.bench.report import markdown, table, write_reports
from stvo_map.bench.scoring import score_trajectory


def _traj(n, seed=0):
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = np.cumsum(rng.normal(size=(n, 3)), axis=0)
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=0.1, size=(n, 3))).as_matrix()
    return np.arange(n) * 0.1, T


def test_score_posed_fraction_rule():
    t, T = _traj(50)
    est = T.copy()
    est[:, :3, 3] = 0.5 * est[:, :3, 3] + 0.01  # a scaled copy: Sim(3) ATE 0
    s = score_trajectory(t, est, (t, T), PROTOCOLS["tum"], stride=1)
    assert s["status"] == "ok" and s["ate"] < 1e-9 and s["posed_fraction"] == 1.0 and s["ate_scale"] == pytest.approx(2.0)
    # 44 of 50 frames posed (88% < 90%): failed, though the ATE of the posed ones is perfect
    s = score_trajectory(t[:44], est[:44], (t, T), PROTOCOLS["tum"], stride=1)
    assert s["status"] == "failed" and "90%" in s["error"] and s["ate"] < 1e-9
    # 45 of 50 (90%): counts
    assert score_trajectory(t[:45], est[:45], (t, T), PROTOCOLS["tum"], stride=1)["status"] == "ok"


def _record():
    ok = lambda v: {"status": "ok", "ate": v, "rpe_trans": v / 10, "rpe_rot_deg": 1.0, "t_err_pct": None,
                    "r_err_deg_per_100m": None}
    return {"dataset": "kitti", "root": "/x", "sequences": ["00", "05", "07"], "missing": {"05": "not found"},
            "methods": ["dis", "colmap"],
            "protocol": {"resize": "196608", "stride": 3, "preset": "kitti", "align": "sim3", "origin": "o",
                         "runs": 2, "max_frames": None},
            "results": {"dis": {"00": [ok(1.0), ok(3.0)], "07": [ok(0.5), ok(0.7)]},
                        "colmap": {"00": [ok(2.0)], "07": [{"status": "failed", "error": "COLMAP registered 2 of 50"}]}},
            "interrupted": False}


def test_tables_mean_of_runs_dash_and_avg(tmp_path):
    rec = _record()
    t = table(rec, "ate")
    assert t["dis"]["00"] == pytest.approx(2.0) and t["dis"]["07"] == pytest.approx(0.6)  # mean of the runs
    assert t["dis"]["Avg"] == pytest.approx(1.3)  # mean over the sequences
    assert t["colmap"]["07"] is None and t["colmap"]["Avg"] is None  # failed -> "-", and so is the mean
    assert np.isnan(table(rec, "t_err_pct")["dis"]["00"])  # ran fine, metric does not apply -> "n/a"
    md = markdown(rec)
    assert "| | 00 | 07 | Avg |" in md and "| DIS-VO | 2.00 | 0.60 | 1.30 |" in md and "| COLMAP | 2.00 | - | - |" in md
    assert "05: not found" in md and "COLMAP registered 2 of 50" in md
    write_reports(rec, tmp_path)
    rows = list(csv.reader((tmp_path / "bench_ate.csv").open()))
    assert rows[0] == ["method", "00", "07", "Avg"] and rows[2] == ["COLMAP", "2.0", "-", "-"]
    j = json.loads((tmp_path / "bench.json").read_text())  # valid JSON: no NaN
    assert j["tables"]["t_err_pct"]["dis"]["00"] == "n/a" and j["tables"]["ate"]["colmap"]["07"] is None
    assert (tmp_path / "bench_ate.png").stat().st_size > 1000


def test_find_sequences_layouts(tmp_path):
    (tmp_path / "sequences" / "07").mkdir(parents=True)
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses" / "07.txt").write_text("")
    seqs = find_sequences("kitti", tmp_path)
    assert [s.label for s in seqs] == ["00", "03", "04", "05", "06", "07", "08", "09", "10"]  # the paper's columns
    assert [s.label for s in seqs if s.path] == ["07"]
    (tmp_path / "rgbd_dataset_freiburg1_xyz").mkdir()
    assert [s.path.name for s in find_sequences("tum", tmp_path, ["xyz", "desk"]) if s.path] == ["rgbd_dataset_freiburg1_xyz"]
    (tmp_path / "V1_01_easy").mkdir()
    assert find_sequences("euroc", tmp_path, ["V101"])[0].path.name == "V1_01_easy"
    (tmp_path / "env" / "Easy" / "P001" / "image_left").mkdir(parents=True)
    assert [s.label for s in find_sequences("tartanair", tmp_path)] == ["env/Easy/P001"]
