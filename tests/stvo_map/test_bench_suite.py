"""``stvo-map bench --suite``: several benchmarks in one command, sequential and through one local Ray.

Tiny synthetic sequences (TartanAir layout) in two benchmarks of one suite, the second also holding
a trajectory whose camera never moves (its run fails: tracking cannot start) and one with a broken
frame (it cannot be read): through a local Ray with 2 CPUs the suite gives the tables of the
sequential suite (byte-identical bench.md and suite.md), the failures are reported with their errors
and the others finish; the runs are handed to Ray the longest first.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stvo.errors import InputError
from stvo_map.bench.runner import SPARSE_FRONTEND_COST, STVO_MATCHER_COST, longest_first, run_cost
from stvo_map.bench.suite import load_suite
from stvo_map.cli import main

REPO = Path(__file__).resolve().parents[2]
H, W = 120, 160
SHORT, LONG = 24, 36  # frames: the sparse frontend poses these in a second or two
OPTS = ["--matcher", "auto", "--runs", "1", "--set", "frontend=sparse", "--device", "cpu", "--quiet"]
WAIT_S = 400  # generous: the machine may be busy; the tests never assert times
SUITE = """\
benchmarks:
  a:
    dataset: tartanair
    root: a
  b:
    dataset: tartanair
    root: b
    sequences: [room_b, static, broken]
"""


def _synth(out: Path, frames: int, seed: int) -> Path:
    assert main(["synth", "--out", str(out), "--frames", str(frames), "--width", str(W), "--height", str(H),
                 "--seed", str(seed)]) == 0
    return out


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    """DATA/a/room_a (24 frames), DATA/b/room_b (36 frames), DATA/b/static (room_a's first frame 24
    times) and DATA/b/broken (room_a with frame 12 replaced by text)."""
    root = tmp_path_factory.mktemp("suite_data")
    room_a = _synth(root / "a" / "room_a", SHORT, 1)
    _synth(root / "b" / "room_b", LONG, 2)
    static, broken = root / "b" / "static", root / "b" / "broken"
    shutil.copytree(room_a, static)
    frames = sorted((static / "image_left").iterdir())
    for f in frames[1:]:
        shutil.copyfile(frames[0], f)
    shutil.copytree(room_a, broken)
    sorted((broken / "image_left").iterdir())[12].write_text("not an image\n")
    (root / "suite.yaml").write_text(SUITE)
    return root


def test_suite_through_ray_gives_the_sequential_tables(tmp_path, data):
    suite = data / "suite.yaml"
    seq_out, ray_out = tmp_path / "seq", tmp_path / "ray"
    assert main(["bench", "--suite", str(suite), *OPTS, "--out", str(seq_out)]) == 0  # roots: the file's folder
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", RAY_USAGE_STATS_ENABLED="0")
    p = subprocess.run([sys.executable, "-m", "stvo_map.cli", "bench", "--suite", str(suite), "--root", str(data),
                        *OPTS, "--out", str(ray_out), "--ray", "--jobs", "2"], capture_output=True, text=True,
                       cwd=REPO, env=env, timeout=WAIT_S)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "Traceback" not in p.stderr
    for name in ("a", "b"):
        assert (ray_out / name / "bench.md").read_bytes() == (seq_out / name / "bench.md").read_bytes()
    assert (ray_out / "suite.md").read_bytes() == (seq_out / "suite.md").read_bytes()
    records = {m: {n: json.loads((out / n / "bench.json").read_text()) for n in ("a", "b")}
               for m, out in (("seq", seq_out), ("ray", ray_out))}
    for m in ("seq", "ray"):
        runs = {(n, s): r[0] for n, rec in records[m].items() for s, r in rec["results"]["auto"].items()}
        assert sorted(runs) == [("a", "room_a"), ("b", "broken"), ("b", "room_b"), ("b", "static")]
        assert runs[("b", "static")]["status"] == "failed"
        assert "tracking could not start" in runs[("b", "static")]["error"]  # the run's own one-line error
        assert runs[("b", "broken")]["status"] == "failed"  # not run: its frames cannot be read
        assert "cannot read image" in records[m]["b"]["missing"]["broken"]
        for key in (("a", "room_a"), ("b", "room_b")):
            assert runs[key]["status"] == "ok" and np.isfinite(runs[key]["ate"])
            assert runs[key]["ate"] == {(n, s): r[0] for n, rec in records["seq"].items()
                                        for s, r in rec["results"]["auto"].items()}[key]["ate"]
    combined = json.loads((ray_out / "suite.json").read_text())
    assert [b["name"] for b in combined["benchmarks"]] == ["a", "b"] and combined["ray"] is True
    # one Ray for the whole suite, the longest run handed out first (36 frames before 24)
    tasks = json.loads((ray_out / "logs" / "ray_tasks.json").read_text())["tasks"]
    assert [t["name"] for t in tasks][0] == "b_auto_room_b_run0"
    assert sorted(t["name"] for t in tasks) == ["a_auto_room_a_run0", "b_auto_room_b_run0", "b_auto_static_run0"]
    assert "tracking could not start" in (ray_out / "logs" / "b_auto_static_run0.run.log").read_text()


def test_suite_roots_relative_to_root_or_file(tmp_path):
    (tmp_path / "s.yaml").write_text(SUITE)
    entries = load_suite(tmp_path / "s.yaml")
    assert [(e.name, e.dataset, e.root, e.sequences) for e in entries] == [
        ("a", "tartanair", tmp_path / "a", None), ("b", "tartanair", tmp_path / "b",
                                                      ("room_b", "static", "broken"))]
    assert [e.root for e in load_suite(tmp_path / "s.yaml", "/data")] == [Path("/data/a"), Path("/data/b")]


@pytest.mark.parametrize("text, words", [
    ("benchmarks:\n  k:\n    dataset: nope\n    root: k\n", "dataset 'nope'"),
    ("benchmarks:\n  k:\n    dataset: kitti\n", "no root"),
    ("benchmarks:\n  k:\n    dataset: kitti\n    root: k\n    seqs: [a]\n", "unknown key(s) seqs"),
    ("benchmarks:\n  ../k:\n    dataset: kitti\n    root: k\n", "not a folder name"),
    ("kitti: [\n", "not valid YAML"),
    ("- a\n", "expected a 'benchmarks:' mapping"),
])
def test_suite_bad_file_one_line(tmp_path, text, words):
    (tmp_path / "s.yaml").write_text(text)
    with pytest.raises(InputError) as e:
        load_suite(tmp_path / "s.yaml")
    assert words in str(e.value)


def test_suite_command_bad_input(tmp_path, capsys):
    (tmp_path / "s.yaml").write_text(SUITE)
    assert main(["bench", "--suite", str(tmp_path / "s.yaml"), "--out", str(tmp_path / "o")]) == 2
    assert "root not found" in capsys.readouterr().err
    assert main(["bench", "kitti", str(tmp_path), "--suite", str(tmp_path / "s.yaml")]) == 2
    assert "not both" in capsys.readouterr().err
    assert main(["bench", "--out", str(tmp_path / "o")]) == 2
    assert "DATASET ROOT" in capsys.readouterr().err


def test_longest_first_and_run_costs():
    assert longest_first([1.0, 5.0, 3.0, 5.0]) == [1, 3, 2, 0]  # ties keep the given order
    dense = run_cost(100, (320, 240), "dense", "dis")
    assert dense == 100 * 320 * 240
    assert run_cost(100, (320, 240), "sparse", "klt") == pytest.approx(dense * SPARSE_FRONTEND_COST)
    assert run_cost(100, (320, 240), "dense", "stvo") == pytest.approx(dense * STVO_MATCHER_COST)
