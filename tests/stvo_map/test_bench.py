"""``stvo-map bench`` on the shared KITTI / TartanAir folders (few frames): the paper's table, the
numbers ``run`` gives, "-" for a sequence made to fail, missing sequences reported, all outputs."""
from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from stvo.data.trajectory_io import read_tum
from stvo.eval.ate import ate

REPO = Path(__file__).resolve().parents[2]
FRAMES = 10  # per sequence, after the protocol's stride: keeps each VO run to seconds
KITTI_SMALL = "416x128"  # a third of KITTI's width (the protocol's 384*512 area costs ~3x more)


def _cli(*args) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-m", "stvo_map.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, env=env, timeout=600)


@pytest.fixture(scope="module")
def kitti_root(shared_data, tmp_path_factory) -> Path:
    """KITTI layout with the shared 06 and a sequence '98' whose camera never moves (one frame repeated)."""
    root = tmp_path_factory.mktemp("kitti")
    (root / "sequences").mkdir()
    (root / "poses").mkdir()
    src = shared_data / "kitti"
    os.symlink(src / "sequences" / "06", root / "sequences" / "06")
    shutil.copy(src / "poses" / "06.txt", root / "poses" / "06.txt")
    static = root / "sequences" / "98"
    (static / "image_0").mkdir(parents=True)
    shutil.copy(src / "sequences" / "06" / "calib.txt", static / "calib.txt")
    img = cv2.imread(str(src / "sequences" / "06" / "image_0" / "000000.png"))
    n = 3 * FRAMES
    for i in range(n):
        cv2.imwrite(str(static / "image_0" / f"{i:06d}.png"), img)
    np.savetxt(static / "times.txt", np.arange(n) * 0.1)
    np.savetxt(root / "poses" / "98.txt", np.tile(np.eye(4)[:3].reshape(1, 12), (n, 1)))
    return root


@pytest.fixture(scope="module")
def kitti_bench(kitti_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench_kitti")
    res = _cli("bench", "kitti", kitti_root, "--sequences", "06", "98", "99", "--matcher", "dis", "--runs", "1",
               "--max-frames", FRAMES, "--resize", KITTI_SMALL, "--device", "cpu", "--out", out)
    return res, out


def test_bench_kitti_table_layout_and_outputs(kitti_bench):
    res, out = kitti_bench
    assert res.returncode == 0, res.stderr
    for name in ("bench.md", "bench.json", "bench_ate.csv", "bench_runs.csv", "bench_ate.png",
                 "bench_t_err_pct.csv", "bench_r_err_deg_per_100m.csv"):
        assert (out / name).is_file(), name
    assert cv2.imread(str(out / "bench_ate.png")) is not None
    rows = list(csv.reader((out / "bench_ate.csv").open()))
    assert rows[0] == ["method", "06", "98", "Avg"]  # one column per sequence, then the mean
    assert rows[1][0] == "DIS-VO" and len(rows) == 2  # one row per method
    assert rows[1][2] == "-" and rows[1][3] == "-"  # the static sequence failed, so the mean is "-"
    md = (out / "bench.md").read_text()
    assert "| DIS-VO |" in md and "| 06 | 98 | Avg |" in md
    assert "99" in md.split("## Missing sequences")[1]  # the missing sequence is reported, not fatal
    assert "99" in res.stderr


def test_bench_kitti_numbers_are_runs(kitti_bench, kitti_root):
    res, out = kitti_bench
    rec = json.loads((out / "bench.json").read_text())
    assert rec["protocol"]["stride"] == 3 and rec["protocol"]["preset"] == "kitti"
    assert rec["missing"].keys() == {"99"}
    r06 = rec["results"]["dis"]["06"][0]
    assert r06["status"] == "ok" and r06["posed_fraction"] == 1.0
    # the table's number is the ATE that the run itself wrote (ate.json of `stvo-map run`) ...
    run_ate = json.loads((Path(r06["run_dir"]) / "ate.json").read_text())
    assert rec["tables"]["ate"]["dis"]["06"] == pytest.approx(run_ate["rmse"], rel=1e-12)
    # ... and an independent evaluation of its trajectory against the KITTI poses file
    t, T = read_tum(Path(r06["run_dir"]) / "trajectory_tum.txt")
    gt = np.loadtxt(kitti_root / "poses" / "06.txt").reshape(-1, 3, 4)[::3][:FRAMES]
    gt_T = np.tile(np.eye(4), (len(gt), 1, 1))
    gt_T[:, :3] = gt
    gt_t = np.loadtxt(kitti_root / "sequences" / "06" / "times.txt")[::3][:FRAMES]
    assert rec["tables"]["ate"]["dis"]["06"] == pytest.approx(ate(t, T, gt_t, gt_T).rmse, rel=1e-9)
    # KITTI drift needs 100 m: a 10-frame clip has none -> "n/a", not "-"
    assert rec["tables"]["t_err_pct"]["dis"]["06"] == "n/a"
    r98 = rec["results"]["dis"]["98"][0]
    assert r98["status"] == "failed" and "tracking" in r98["error"]


def test_bench_kitti_number_equals_a_separate_run(kitti_bench, kitti_root, tmp_path):
    """A user's own `stvo-map run` of the sequence with the protocol's options (a separate process)
    gives the table's number: on the CPU the VO is deterministic."""
    res, out = kitti_bench
    rec = json.loads((out / "bench.json").read_text())
    run = _cli("run", kitti_root / "sequences" / "06", "--out", tmp_path / "run", "--matcher", "dis",
               "--preset", "kitti", "--stride", 3, "--resize", KITTI_SMALL, "--max-frames", FRAMES,
               "--device", "cpu", "--quiet")
    assert run.returncode == 0, run.stderr
    own = json.loads((tmp_path / "run" / "ate.json").read_text())["rmse"]
    assert rec["tables"]["ate"]["dis"]["06"] == pytest.approx(own, rel=1e-9)


def test_bench_tartanair(shared_data, tmp_path):
    res = _cli("bench", "tartanair", shared_data / "tartanair", "--matcher", "dis", "--runs", "1",
               "--max-frames", FRAMES, "--device", "cpu", "--out", tmp_path, "--quiet")
    assert res.returncode == 0, res.stderr
    rec = json.loads((tmp_path / "bench.json").read_text())
    assert rec["sequences"] == ["P000_320x240"]
    r = rec["results"]["dis"]["P000_320x240"][0]
    run_ate = json.loads((Path(r["run_dir"]) / "ate.json").read_text())
    assert r["status"] == "ok" and rec["tables"]["ate"]["dis"]["P000_320x240"] == pytest.approx(run_ate["rmse"])
    assert rec["tables"]["ate"]["dis"]["Avg"] == pytest.approx(run_ate["rmse"])


def test_bench_bad_input_one_line(tmp_path):
    res = _cli("bench", "kitti", tmp_path, "--out", tmp_path / "o", "--sequences", "00")
    assert res.returncode == 2 and "no sequence" in res.stderr and len(res.stderr.strip().splitlines()) == 1
