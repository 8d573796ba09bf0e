"""``stvo-map batch`` on a local Ray with 2 CPUs: three tiny inputs, one broken; Ctrl-C.

The batch driver runs as a subprocess (``python -m stvo_map.cli batch``, its own Ray); the
sequential reference is ``stvo-map run`` of the same inputs with the same options.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from stvo.io.run_dir import RunDir
from stvo.utils.interrupt import EXIT_SIGINT
from stvo_map.cli import main

REPO = Path(__file__).resolve().parents[2]
FRAMES, H, W = 24, 120, 160  # the sparse frontend poses these in about a second
LONG_FRAMES = 600  # an input still running when the Ctrl-C test interrupts the batch
VO = ["--frontend", "sparse", "--device", "cpu"]
WAIT_S = 400  # generous: the machine may be busy; the tests never assert times


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", RAY_USAGE_STATS_ENABLED="0")


def _synth(out: Path, frames: int, seed: int) -> Path:
    assert main(["synth", "--out", str(out), "--frames", str(frames), "--width", str(W), "--height", str(H),
                 "--seed", str(seed)]) == 0
    return out


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> list[Path]:
    """Two synthetic sequences with ground truth and a folder whose only 'image' is text."""
    root = tmp_path_factory.mktemp("inputs")
    broken = root / "broken"
    broken.mkdir()
    (broken / "000000.png").write_text("not an image\n")
    return [_synth(root / "room_a", FRAMES, 1), _synth(root / "room_b", FRAMES, 2), broken]


def test_batch_two_runs_one_clear_error_same_as_sequential(tmp_path, inputs):
    out = tmp_path / "batch"
    p = subprocess.run([sys.executable, "-m", "stvo_map.cli", "batch", *map(str, inputs), "--out", str(out),
                        "--stages", "run,fuse", "--jobs", "2", *VO], capture_output=True, text=True, cwd=REPO,
                       env=_env(), timeout=WAIT_S)
    assert p.returncode == 1, p.stdout + p.stderr  # one input failed, the others finished
    assert "Traceback" not in p.stderr
    record = json.loads((out / "batch.json").read_text())
    rows = {r["name"]: r for r in record["inputs"]}
    assert list(rows) == ["room_a", "room_b", "broken"] and record["ray"]["cpus"] == 2.0
    assert record["interrupted"] is False

    bad = rows["broken"]
    assert bad["status"] == "failed" and bad["stages"][0]["rc"] == 2
    assert bad["error"].startswith("stvo-map run: error: ") and "000000.png" in bad["error"]
    assert "\n" not in bad["error"] and bad["frames"] is None
    assert [s["status"] for s in bad["stages"]] == ["failed", "skipped"]  # its fuse never ran
    assert bad["error"] in p.stdout  # the printed table shows it too

    for name, inp in zip(("room_a", "room_b"), inputs):
        row = rows[name]
        assert row["status"] == "ok" and row["error"] is None and row["partial"] is False, row
        rd = RunDir(out / name)
        info = rd.read_info()
        assert info["frames"] == FRAMES == row["frames"] and row["keyframes"] == info["keyframes"] >= 3
        assert len(rd.load_keyframes()) == info["keyframes"]
        assert row["ate_rmse"] == pytest.approx(rd.read_ate()["rmse"]) and np.isfinite(row["ate_rmse"])
        assert row["seconds"]["run"] > 0 and row["seconds"]["fuse"] > 0
        md = rd.map_dir()  # the fuse task read the run folder the run task wrote
        summary = md.read_summary()  # a complete fuse: no "partial", every output it lists written
        assert not summary.get("partial") and summary["keyframes"] == info["keyframes"]
        assert md.find_mesh() is not None and md.find_points() is not None
        assert all((md.path / f).is_file() for f in summary["outputs"])
        # sequential `stvo-map run` of the same input with the same options: the same bytes
        ref = tmp_path / f"seq_{name}"
        assert main(["run", str(inp), "--out", str(ref), *VO, "--quiet"]) == 0
        assert rd.trajectory.read_bytes() == RunDir(ref).trajectory.read_bytes()
        assert (out / "logs" / f"{name}.run.log").is_file()
        assert re.search(rf"\| {name} \| ok \| {FRAMES} \| {info['keyframes']} \|", p.stdout), p.stdout


def test_batch_ctrl_c_cancels_and_keeps_finished_folders(tmp_path, inputs):
    """SIGINT once the short input's run has finished: the long one stops (partial folder, or none
    when it was still starting), nothing else starts, exit 130, the finished folder complete."""
    long_input = _synth(tmp_path / "long", LONG_FRAMES, 3)
    out = tmp_path / "batch"
    proc = subprocess.Popen([sys.executable, "-m", "stvo_map.cli", "batch", str(inputs[0]), str(long_input),
                             "--out", str(out), "--stages", "run,fuse", "--jobs", "2", *VO], cwd=REPO, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    text = {"err": ""}

    def read():
        for line in proc.stderr:
            text["err"] += line

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    deadline = time.monotonic() + WAIT_S
    while "room_a run ok" not in text["err"]:
        assert proc.poll() is None and time.monotonic() < deadline, text["err"]
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    stdout, _ = proc.communicate(timeout=WAIT_S)
    reader.join(timeout=10)
    assert proc.returncode == EXIT_SIGINT, text["err"] + stdout
    assert "Traceback" not in text["err"]
    record = json.loads((out / "batch.json").read_text())
    assert record["interrupted"] is True
    rows = {r["name"]: r for r in record["inputs"]}
    done = RunDir(out / "room_a").read_info()  # finished before the Ctrl-C: complete
    assert done["partial"] is False and done["frames"] == FRAMES
    assert rows["room_a"]["stages"][0]["status"] == "ok"
    assert rows["room_a"]["stages"][1]["status"] in ("ok", "interrupted", "cancelled")
    long_row = rows["long"]
    assert long_row["stages"][0]["status"] in ("interrupted", "cancelled"), long_row
    assert long_row["stages"][1]["status"] in ("cancelled", "skipped")  # its fuse never ran
    assert not RunDir(out / "long").map_dir().summary.exists()
    info = RunDir(out / "long").read_info()
    if info is not None:  # stopped in its frame loop: what was posed, marked partial
        assert info["partial"] is True and 0 < info["frames"] < LONG_FRAMES
        t, T = RunDir(out / "long").read_trajectory()
        assert len(t) == info["frames"] and np.isfinite(T).all()


def test_bench_through_ray_gives_the_sequential_tables(tmp_path, inputs):
    """``stvo-map bench --ray --jobs 2`` (each run a Ray task) against the sequential benchmark of the
    same two sequences: the same bench.md, the same ATE of every run."""
    root = tmp_path / "root"  # TartanAir layout: a folder per trajectory with image_left/
    root.mkdir()
    for inp in inputs[:2]:
        os.symlink(inp, root / inp.name)
    opts = ["--matcher", "auto", "--runs", "1", "--set", "frontend=sparse", "--device", "cpu", "--quiet"]
    assert main(["bench", "tartanair", str(root), *opts, "--out", str(tmp_path / "seq")]) == 0
    p = subprocess.run([sys.executable, "-m", "stvo_map.cli", "bench", "tartanair", str(root), *opts,
                        "--out", str(tmp_path / "ray"), "--ray", "--jobs", "2"], capture_output=True, text=True,
                       cwd=REPO, env=_env(), timeout=WAIT_S)
    assert p.returncode == 0, p.stdout + p.stderr
    seq, ray = (json.loads((tmp_path / m / "bench.json").read_text()) for m in ("seq", "ray"))
    runs = {m: {s: r[0] for s, r in rec["results"]["auto"].items()} for m, rec in (("seq", seq), ("ray", ray))}
    assert sorted(runs["ray"]) == ["room_a", "room_b"]
    for s in runs["seq"]:
        assert runs["seq"][s]["status"] == "ok" == runs["ray"][s]["status"]
        assert runs["ray"][s]["ate"] == runs["seq"][s]["ate"] and np.isfinite(runs["ray"][s]["ate"])
    assert (tmp_path / "ray" / "bench.md").read_bytes() == (tmp_path / "seq" / "bench.md").read_bytes()
    assert (tmp_path / "ray" / "logs" / "auto_room_a_run0.run.log").is_file()
