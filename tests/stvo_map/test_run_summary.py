"""``stvo-map run`` on an image folder with a cut between two synthetic scenes: the break is found
at the frame of the cut, recorded in run.json, warned about and listed in the terminal summary;
the same folder without the cut has none. The summary's start lines name the input, size, camera,
frontend and matcher."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from stvo.data.synthetic import SynthConfig, render_sequence

REPO = Path(__file__).resolve().parents[2]
H, W = 120, 160
CUT = 30  # first frame of the second scene


def _cli(*args) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "stvo_map.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, env=env, timeout=600)


def _folder(path: Path, images) -> Path:
    path.mkdir()
    for i, im in enumerate(images):
        cv2.imwrite(str(path / f"frame_{i:04d}.png"), im)
    return path


@pytest.fixture(scope="module")
def scenes():
    cfg = dict(height=H, width=W, noise_sigma=1.0)
    a = render_sequence(SynthConfig(scene="room", trajectory="handheld", frames=CUT, seed=1, **cfg))
    b = render_sequence(SynthConfig(scene="corridor", trajectory="forward", frames=20, seed=5, **cfg))
    return a, b


def _run(folder: Path, out: Path, intrinsics) -> tuple[subprocess.CompletedProcess, dict]:
    k = ",".join(f"{v:.3f}" for v in intrinsics)
    res = _cli("run", folder, "--out", out, "--intrinsics", k, "--matcher", "dis", "--device", "cpu",
               "--set", "filter_thresh=1.2", "--set", "keyframe_thresh=2.0", "--set", "frontend_thresh=8")
    assert res.returncode == 0, res.stderr
    return res, json.loads((out / "run.json").read_text())


def test_cut_is_found_recorded_warned_and_summarised(scenes, tmp_path):
    a, b = scenes
    folder = _folder(tmp_path / "cut", list(a.images) + list(b.images))
    res, info = _run(folder, tmp_path / "out", a.intrinsics)
    breaks = info["tracking_breaks"]
    assert [(s["start"], s["end"], s["state"]) for s in breaks] == [(CUT, CUT, "lost")]
    assert info["tracking_quality"]["counts"] == {"ok": CUT + 20 - 1, "weak": 0, "lost": 1}
    assert len(info["tracking_quality"]["overlap"]) == CUT + 20
    assert any("tracking broke" in w and f"frames {CUT} (lost)" in w for w in info["warnings"])
    err = res.stderr
    assert f"breaks   1: frames {CUT} (lost)" in err
    # start lines: input, size (auto, under the budget: native), camera, frontend and matcher's reason
    assert f"{CUT + 20} frames" in err and f"size     {W}x{H} (auto -> native {W}x{H}" in err
    assert "fx, fy, cx, cy = " in err and "frontend dense" in err and "matcher dis (requested)" in err
    assert "time     open" in err and ", finish " in err and "files    " in err and "trajectory_tum.txt" in err
    assert info["inputs"]["resize"] == f"auto -> native {W}x{H}" and info["inputs"]["working_size"] == [W, H]


def test_clean_folder_has_no_break(scenes, tmp_path):
    a, _ = scenes
    folder = _folder(tmp_path / "clean", a.images)
    res, info = _run(folder, tmp_path / "out", a.intrinsics)
    assert info["tracking_breaks"] == [] and info["tracking_quality"]["counts"]["ok"] == CUT
    assert not any("tracking broke" in w for w in info["warnings"])
    assert "breaks   none" in res.stderr
