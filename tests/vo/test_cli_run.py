"""``stvo-map run`` end to end on a video written from synthetic frames (subprocesses, real files)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stvo.data.synthetic import SynthConfig, render_sequence, write_video
from stvo.data.trajectory_io import read_tum
from stvo.vo.keyframe_set import KeyframeSet

REPO = Path(__file__).resolve().parents[2]
RENDERED = 120
STRIDE = 2
FRAMES = RENDERED // STRIDE
SIZE = (120, 160)  # (H, W): small to keep the suite fast
# DROID's thresholds are flows on the 1/8 grid; at half of the 320-wide images they were chosen
# for, the same camera motion gives half the flow: halve them (and exercise --set).
HALF_RES = ["--set", "filter_thresh=1.2", "--set", "keyframe_thresh=2.0", "--set", "frontend_thresh=8"]


def _cli(*args, **kw) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "stvo_map.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, env=env, timeout=600, **kw)


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    seq = render_sequence(SynthConfig(scene="room", trajectory="handheld", frames=RENDERED, height=SIZE[0],
                                      width=SIZE[1], seed=3))
    out = tmp_path_factory.mktemp("video")
    return write_video(seq, out, codec="ffv1")


@pytest.fixture(scope="module")
def first_run(video, tmp_path_factory):
    out = tmp_path_factory.mktemp("run1")
    res = _cli("run", video, "--out", out, "--matcher", "dis", "--device", "cpu", "--quiet", "--stride", STRIDE,
               *HALF_RES)
    return res, out


def test_run_writes_all_files(first_run, video):
    res, out = first_run
    assert res.returncode == 0, res.stderr
    for name in ("trajectory_tum.txt", "keyframes.npz", "run.json", "ate.json"):
        assert (out / name).is_file(), name
    ts, T = read_tum(out / "trajectory_tum.txt")
    assert len(ts) == FRAMES and np.isfinite(T).all()
    kf = KeyframeSet.load(out / "keyframes.npz")
    assert kf.image_size == SIZE and len(kf) >= 3
    assert np.isin(kf.frame_index, np.arange(FRAMES)).all()
    info = json.loads((out / "run.json").read_text())
    assert info["frames"] == FRAMES and info["keyframes"] == len(kf) and info["partial"] is False
    assert info["matcher"]["name"] == "dis" and info["config"]["warmup"] == 8
    assert info["config"]["filter_thresh"] == 1.2 and info["inputs"]["stride"] == STRIDE
    assert info["peak_memory_mb"] > 0 and info["frames_per_second"] > 0
    assert {"tracking", "total", "frontend", "filler"} <= set(info["seconds"])
    ate = json.loads((out / "ate.json").read_text())
    gt_ts, gt_T = read_tum(video.parent / "groundtruth.txt")
    assert ate["n_matched"] == FRAMES
    # the estimate is better than a static camera at the mean position (an uninformative guess)
    spread = np.sqrt(((gt_T[:, :3, 3] - gt_T[:, :3, 3].mean(0)) ** 2).sum(1).mean())
    assert ate["rmse"] < 0.2 * spread


def test_second_run_identical(first_run, video, tmp_path):
    res, out = first_run
    res2 = _cli("run", video, "--out", tmp_path, "--matcher", "dis", "--device", "cpu", "--quiet", "--stride", STRIDE,
                *HALF_RES)
    assert res2.returncode == 0, res2.stderr
    assert (tmp_path / "trajectory_tum.txt").read_text() == (out / "trajectory_tum.txt").read_text()


def test_sigint_leaves_valid_partial_output(tmp_path, video):
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    p = subprocess.Popen([sys.executable, "-m", "stvo_map.cli", "run", str(video), "--out", str(out),
                          "--matcher", "dis", "--device", "cpu", *HALF_RES], cwd=REPO, env=env,
                         stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    # wait until the progress bar reports 40 frames (past initialisation), then press Ctrl-C
    buf = ""
    deadline = time.time() + 300
    marks = [f" {k}/{RENDERED}" for k in range(40, 100)]
    while time.time() < deadline:
        ch = p.stderr.read(1)
        if not ch:
            break
        buf += ch
        if any(m in buf[-300:] for m in marks):
            break
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 130, buf + err
    info = json.loads((out / "run.json").read_text())
    assert info["partial"] is True and 40 <= info["frames"] < RENDERED
    ts, T = read_tum(out / "trajectory_tum.txt")
    assert len(ts) == info["frames"] and np.isfinite(T).all()
    KeyframeSet.load(out / "keyframes.npz")


def _one_line_error(res):
    assert res.returncode == 2, (res.stdout, res.stderr)
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    return lines[0]


def test_bad_inputs_exit_2_with_one_line(tmp_path, video):
    msg = _one_line_error(_cli("run", tmp_path / "missing.mp4", "--out", tmp_path / "o1", "--quiet"))
    assert "missing.mp4" in msg
    bad = tmp_path / "bad_calib.txt"
    bad.write_text("500 500\n")
    msg = _one_line_error(_cli("run", video, "--out", tmp_path / "o2", "--calib", bad, "--quiet"))
    assert "calib" in msg.lower() or "intrinsics" in msg.lower()
    _one_line_error(_cli("run", video, "--out", tmp_path / "o3", "--intrinsics", "500,-1,80,60", "--quiet"))
    msg = _one_line_error(_cli("run", video, "--out", tmp_path / "o4", "--max-frames", "3", "--quiet"))
    assert "3 frames" in msg


def test_help_lists_options():
    res = _cli("run", "--help")
    assert res.returncode == 0
    for opt in ("--calib", "--intrinsics", "--matcher", "--weights", "--frontend", "--preset", "--stride", "--resize",
                "--device", "--max-frames", "--gt", "trajectory_tum.txt", "keyframes.npz"):
        assert opt in res.stdout


def test_preset_file_and_bad_overrides_exit_2_with_one_line(tmp_path, video):
    # a user's own preset file: an unknown key in it, or in --set, is one line and exit 2
    bad_yaml = tmp_path / "mine.yaml"
    bad_yaml.write_text("warmup: 8\nfrontend_windw: 12\n")
    msg = _one_line_error(_cli("run", video, "--out", tmp_path / "p1", "--preset", bad_yaml, "--quiet"))
    assert "frontend_windw" in msg
    msg = _one_line_error(_cli("run", video, "--out", tmp_path / "p2", "--set", "dis.prest=fast", "--quiet"))
    assert "prest" in msg
    msg = _one_line_error(_cli("run", video, "--out", tmp_path / "p3", "--set", "warmup=eight", "--quiet"))
    assert "eight" in msg
    msg = _one_line_error(_cli("run", video, "--out", tmp_path / "p4", "--preset", "nope", "--quiet"))
    assert "unknown preset" in msg
    msg = _one_line_error(_cli("run", video, "--out", tmp_path / "p5", "--preset", tmp_path / "no.yaml", "--quiet"))
    assert "no.yaml" in msg


def test_sparse_frontend_run_and_its_matcher_rules(tmp_path, video):
    res = _cli("run", video, "--out", tmp_path / "sp", "--frontend", "sparse", "--quiet", "--stride", STRIDE)
    assert res.returncode == 0, res.stderr
    info = json.loads((tmp_path / "sp" / "run.json").read_text())
    assert info["matcher"]["name"] == "klt" and info["config"]["frontend"] == "sparse"
    ts, T = read_tum(tmp_path / "sp" / "trajectory_tum.txt")
    assert len(ts) == FRAMES and np.isfinite(T).all()
    ate = json.loads((tmp_path / "sp" / "ate.json").read_text())
    assert ate["n_matched"] == FRAMES and ate["rmse"] < 0.05 * ate["gt_path_length"]
    assert len(KeyframeSet.load(tmp_path / "sp" / "keyframes.npz")) >= 3
    msg = _one_line_error(_cli("run", video, "--out", tmp_path / "x", "--frontend", "sparse", "--matcher", "dis",
                               "--quiet"))
    assert "--frontend dense" in msg


def test_frontend_resolution():
    from stvo.vo.config import preset
    from stvo_map.pipeline import resolve_frontend

    cfg, m, _ = resolve_frontend(preset("kitti"), "preset", "auto", None)
    assert cfg.frontend == "sparse" and m == "klt"
    cfg, m, why = resolve_frontend(preset("kitti"), "preset", "dis", None)  # a matcher asked for: dense
    assert cfg.frontend == "dense" and m == "dis" and cfg.filter_thresh == preset("kitti").filter_thresh
    cfg, m, _ = resolve_frontend(preset("default"), "sparse", "auto", None)
    assert cfg.frontend == "sparse" and m == "klt"
    cfg, m, why = resolve_frontend(preset("sparse"), "dense", "auto", "/no/such/weights.pth")
    assert cfg.frontend == "dense" and m == "dis" and "no STVO weights" in why  # auto's rule, unchanged
    with pytest.raises(Exception, match="--weights is for a matcher"):
        resolve_frontend(preset("default"), "sparse", "auto", "w.pth")
