"""scripts/bench_captures.py end to end on a tiny synthetic capture (12 frames at 160x120, TartanAir
layout with depth): stvo-map all with default settings and both COLMAP mappers, scored against the
ground truth; and its one-line message when no capture folder exists."""
from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

from stvo.data.synthetic import SynthConfig, render_sequence, write_tartanair

REPO = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("bench_captures", REPO / "scripts" / "bench_captures.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_captures"] = mod
    spec.loader.exec_module(mod)
    return mod


bench = _script()


def test_bench_captures_on_a_tiny_synthetic_capture(tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    # 3 frames/s: the handheld camera moves far enough per frame for DROID's keyframe distance at 160x120
    seq = render_sequence(SynthConfig(frames=12, height=120, width=160, fps=3.0, seed=0))
    cap = write_tartanair(seq, tmp_path / "caps" / "synth_room")
    out = tmp_path / "out"
    assert bench.main([str(cap), "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "bench_captures.json").read_text())
    recs = {r["method"]: r for r in doc["records"]}
    # the VO's own poses (trajectory_vo_tum.txt) are scored too: the global optimization ran
    assert set(recs) == {"stvo-map all", "VO poses before global opt", "COLMAP incremental", "COLMAP global"}
    vo = recs["stvo-map all"]
    assert vo["rc"] == 0 and vo["posed"] == vo["frames"] == 12 and vo["breaks"] == 0
    assert set(vo["stages_s"]) == {"run", "fuse", "render", "global_opt"} and all(v > 0 for v in vo["stages_s"].values())
    run_info = json.loads((out / "synth_room" / "stvo" / "run.json").read_text())
    if run_info["global_opt"]["loops"] == 0:  # nothing to close in 12 frames: the same poses, the same scores
        assert recs["VO poses before global opt"]["scores"]["ate_m"] == pytest.approx(vo["scores"]["ate_m"], abs=1e-9)
    assert vo["resize"] == "auto -> native 160x120"
    for r in recs.values():
        s = r["scores"]
        assert s["frames_scored"] == r["posed"] >= 10
        assert math.isfinite(s["ate_m"]) and s["ate_pct_extent"] < 10.0  # a few % of the room-sized extent
        assert math.isclose(s["ate_pct_extent"], 100 * s["ate_m"] / s["extent_m"])
        assert 0 <= s["rre_median_deg"] < 2.0
        assert r.get("wall_s", 1.0) > 0  # (the VO-poses row has no run of its own)
    assert {"features", "matching", "mapping"} <= set(recs["COLMAP incremental"]["stages_s"])
    m = vo["map"]  # the capture has depth ground truth
    assert m is not None and math.isfinite(m["accuracy_m"]) and 0 < m["fscore"] <= 1


def test_no_capture_folder_is_one_clear_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(bench, "SHARED", tmp_path / "nothing")
    assert bench.main(["--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "no capture folders" in err and "pass capture folders" in err
    assert bench.main([str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err
