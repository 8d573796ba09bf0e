"""Ctrl-C / SIGTERM in the long commands, damaged run folders, outputs that cannot be written.

Each long command runs in a subprocess (``python -m stvo_map.cli``) on small synthetic inputs; the
test waits for a line of its output that shows it is working (not a fixed sleep), sends the
signal, and checks the exit code, ``"partial": true`` and that every file written loads.
"""
from __future__ import annotations

import json
import os
import re
import resource
import signal
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from stvo.data.synthetic import SynthConfig, render_sequence
from stvo.data.trajectory_io import read_tum
from stvo.io.run_dir import ERROR_LOG, RunDir
from stvo.utils.interrupt import EXIT_SIGINT, EXIT_SIGTERM
from stvo.vo.keyframe_set import KeyframeSet
from stvo_map.cli import main

REPO = Path(__file__).resolve().parents[2]
FRAMES, H, W = 60, 120, 160  # the sparse frontend tracks ~10 frames/s here on a slow 2-core machine
WAIT_S = 300  # generous: the machine may be busy; the tests never assert times


# -- subprocess helpers ------------------------------------------------------------------------------
class Proc:
    """A ``stvo-map`` subprocess whose stderr is collected by a thread (``text``)."""

    def __init__(self, *args, preexec_fn=None):
        env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
        self.p = subprocess.Popen([sys.executable, "-m", "stvo_map.cli", *map(str, args)], cwd=REPO, env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=preexec_fn)
        self.text = ""
        self._threads = [threading.Thread(target=self._read, args=(s,), daemon=True) for s in (self.p.stderr, self.p.stdout)]
        for t in self._threads:
            t.start()

    def _read(self, stream):
        while True:
            ch = stream.read(1)
            if not ch:
                return
            self.text += ch

    def wait_for(self, pattern: str) -> re.Match:
        """Block until ``pattern`` (a regex) appears in the output; fails if the process ends first."""
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            m = re.search(pattern, self.text.replace("\r", "\n"))
            if m:
                return m
            assert self.p.poll() is None, f"ended (rc {self.p.returncode}) before {pattern!r}:\n{self.text}"
            time.sleep(0.01)
        raise AssertionError(f"no {pattern!r} within {WAIT_S} s:\n{self.text}")

    def finish(self) -> int:
        rc = self.p.wait(timeout=WAIT_S)
        for t in self._threads:
            t.join(timeout=10)
        return rc


def _frames_at_least(n: int) -> str:
    """A regex matching the progress bar at frame >= n (of FRAMES)."""
    return r"(?:" + "|".join(rf"\b{k}/{FRAMES}\b" for k in range(n, FRAMES)) + r")"


def _no_temporaries(folder: Path) -> None:
    left = [p.name for p in folder.rglob(".*") if ".tmp" in p.name]
    assert not left, left


# -- inputs ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory) -> Path:
    """A synthetic TartanAir-layout folder (FRAMES frames, 160x120, ground truth)."""
    out = tmp_path_factory.mktemp("seq") / "seq"
    assert main(["synth", "--out", str(out), "--frames", str(FRAMES), "--width", str(W), "--height", str(H)]) == 0
    return out


@pytest.fixture
def gt_run(tmp_path, synth_scene) -> Path:
    """A run folder whose keyframes carry ground-truth depth, marked as written by ``stvo-map run``
    (so ``fuse --depth auto`` runs the multi-view stereo on it)."""
    run = tmp_path / "run"
    synth_scene.kfs.save(run / "keyframes.npz")
    (run / "run.json").write_text(json.dumps({"command": "stvo-map run"}))
    return run


# -- stvo-map run ------------------------------------------------------------------------------------
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, EXIT_SIGINT), (signal.SIGTERM, EXIT_SIGTERM)])
def test_run_sparse_stops_at_the_next_frame(tmp_path, frames_dir, sig, code):
    out = tmp_path / "out"
    p = Proc("run", frames_dir, "--out", out, "--frontend", "sparse", "--device", "cpu")
    p.wait_for(_frames_at_least(12))
    p.p.send_signal(sig)
    assert p.finish() == code, p.text
    assert "stopping after the current frame" in p.text and "Traceback" not in p.text
    info = RunDir(out).read_info()
    assert info["partial"] is True and info["status"] == "ok" and 12 <= info["frames"] < FRAMES
    t, T = RunDir(out).read_trajectory()
    assert len(t) == info["frames"] and np.isfinite(T).all()
    assert len(RunDir(out).load_keyframes()) == info["keyframes"]
    _no_temporaries(out)


def test_run_signal_during_start_up_with_sigint_ignored(tmp_path, frames_dir):
    """A process started with SIGINT ignored (a background job of a script) used to lose a Ctrl-C that
    came before the frame loop: the run went on to the end with exit 0. Now the command line's
    handler is in place before the heavy imports: the command stops at once, nothing written."""
    out = tmp_path / "out"
    p = Proc("run", frames_dir, "--out", out, "--frontend", "sparse", "--device", "cpu",
             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    p.wait_for(r"stvo-map run: ")  # its first line: before the frame loop or (a fast machine) early in it
    p.p.send_signal(signal.SIGINT)
    rc = p.finish()
    assert rc == EXIT_SIGINT, p.text
    assert not out.exists() or not any(out.iterdir()) or RunDir(out).read_info()["partial"] is True, p.text
    assert "Traceback" not in p.text


# -- stvo-map fuse -----------------------------------------------------------------------------------
def test_fuse_stops_in_the_stereo_and_keeps_its_keyframes(gt_run):
    p = Proc("fuse", gt_run)
    p.wait_for(r"MVS depth: +\d+%\|[^\n]*\| *[1-9]\d*/20")  # the sweep's bar past its first keyframe
    p.p.send_signal(signal.SIGINT)
    assert p.finish() == EXIT_SIGINT, p.text
    md = RunDir(gt_run).map_dir()
    summary = md.read_summary()
    assert summary["partial"] is True and summary["stopped_in"] == "mvs"
    depths = md.read_depths()  # complete: stereo depth for the swept keyframes, BA depth for the rest
    n_mvs = int(np.sum(depths["method"] == "mvs"))
    assert n_mvs == summary["depth"]["keyframes_mvs"] and 1 <= n_mvs < 20
    assert md.find_mesh() is None and md.find_points() is None  # no map from a part of the keyframes
    _no_temporaries(gt_run)


def test_fuse_stops_in_the_fusion(gt_run):
    p = Proc("fuse", gt_run, "--depth", "ba")
    p.wait_for(r"consistency filter|TSDF fusion")
    p.p.send_signal(signal.SIGINT)
    assert p.finish() == EXIT_SIGINT, p.text
    md = RunDir(gt_run).map_dir()
    summary = md.read_summary()
    assert summary["partial"] is True and summary["stopped_in"] == "fusion"
    assert md.find_mesh() is None
    _no_temporaries(gt_run)


# -- stvo-map all / bench -----------------------------------------------------------------------------
def test_all_stops_in_fuse_and_keeps_the_run(tmp_path, frames_dir):
    """Ctrl-C while `all`'s fuse stage sweeps its stereo: the run is complete (run.json not partial),
    map.json says partial (stopped in the stereo), the later stages are not started."""
    out = tmp_path / "all"
    p = Proc("all", frames_dir, "--out", out, "--frontend", "sparse", "--device", "cpu", "--max-frames", 40)
    p.wait_for(r"MVS depth: +\d+%\|[^\n]*\| *[1-9]\d*/\d+")  # fuse's sweep past its first keyframe
    p.p.send_signal(signal.SIGINT)
    assert p.finish() == EXIT_SIGINT, p.text
    assert "[all] stopped in fuse" in p.text and "Traceback" not in p.text
    assert "[all] stvo-map render" not in p.text  # the later stages are not started
    rd = RunDir(out)
    info = rd.read_info()
    assert info["partial"] is False and info["status"] == "ok" and info["frames"] == 40
    t, T = rd.read_trajectory()
    assert len(t) == 40 and np.isfinite(T).all()
    kfs = rd.load_keyframes()
    assert len(kfs) == info["keyframes"]
    md = rd.map_dir()
    summary = md.read_summary()
    assert summary["partial"] is True and summary["stopped_in"] == "mvs"
    depths = md.read_depths()
    assert 1 <= int(np.sum(depths["method"] == "mvs")) < len(kfs)
    assert md.find_mesh() is None and md.find_points() is None
    assert not rd.render_dir().path.exists()
    _no_temporaries(out)


def test_all_stops_in_the_run(tmp_path, frames_dir):
    """Ctrl-C while `all`'s VO runs: a partial run.json and trajectory, its report, no map."""
    out = tmp_path / "all"
    p = Proc("all", frames_dir, "--out", out, "--frontend", "sparse", "--device", "cpu")
    p.wait_for(_frames_at_least(12))
    p.p.send_signal(signal.SIGINT)
    assert p.finish() == EXIT_SIGINT, p.text
    assert "[all] the run was interrupted" in p.text and "Traceback" not in p.text
    assert "[all] stvo-map fuse" not in p.text
    rd = RunDir(out)
    info = rd.read_info()
    assert info["partial"] is True and 12 <= info["frames"] < FRAMES
    t, T = rd.read_trajectory()
    assert len(t) == info["frames"] and np.isfinite(T).all()
    assert len(rd.load_keyframes()) == info["keyframes"]
    assert rd.report.is_file() and not rd.map_dir().path.exists()
    _no_temporaries(out)


def test_bench_stops_between_runs_and_writes_the_finished(tmp_path):
    """Ctrl-C after the first of three runs: exit 130, the tables of the finished runs written
    (bench.json partial), every output loads, no temporaries."""
    import csv

    import cv2

    root = tmp_path / "tartan"
    # 24 frames at 5 fps: enough motion per frame for the dense VO's keyframes at 160x120 (at 30 fps
    # only 1-2 of 24 frames become keyframes and every run fails to start)
    bench_frames, bench_fps = 24, 5
    assert main(["synth", "--out", str(root / "seq"), "--frames", str(bench_frames), "--width", str(W),
                 "--height", str(H), "--fps", str(bench_fps)]) == 0
    out = tmp_path / "bench"
    runs = 3
    p = Proc("bench", "tartanair", root, "--matcher", "dis", "--runs", runs, "--device", "cpu", "--out", out)
    p.wait_for(rf"bench tartanair: +\d+%\|[^\n]*\| *[1-9]/{runs}\b")  # its first run scored
    p.p.send_signal(signal.SIGINT)
    assert p.finish() == EXIT_SIGINT, p.text
    assert "Traceback" not in p.text
    rec = json.loads((out / "bench.json").read_text())
    assert rec["interrupted"] is True and rec["partial"] is True
    seq_runs = rec["results"]["dis"]["seq"]
    finished = [r for r in seq_runs if r.get("status") != "interrupted"]
    assert 1 <= len(finished) < runs and all(r["status"] == "ok" for r in finished), seq_runs
    assert rec["tables"]["ate"]["dis"]["seq"] == pytest.approx(np.mean([r["ate"] for r in finished]))
    for r in seq_runs:  # each run folder: complete, or (the one stopped) partial or not begun
        info = RunDir(r["run_dir"]).read_info()
        if r.get("status") == "interrupted":
            assert info is None or info["partial"] is True, info
        else:
            assert info["partial"] is False and len(RunDir(r["run_dir"]).read_trajectory()[0]) == info["frames"]
    for name in rec["outputs"]:
        path = out / name
        if name.endswith(".csv"):
            assert len(list(csv.reader(path.open()))) >= 2, name
        elif name.endswith(".png"):
            assert cv2.imread(str(path)) is not None, name
        else:
            assert path.stat().st_size > 0, name
    _no_temporaries(out)


# -- stvo-map colmap-check / render -------------------------------------------------------------------
def test_colmap_check_stops_between_steps(tmp_path, frames_dir):
    out = tmp_path / "cc"
    p = Proc("colmap-check", "--input", frames_dir, "--out", out, "--max-frames", "20")
    p.wait_for(r"colmap: SIFT features")
    p.p.send_signal(signal.SIGINT)
    assert p.finish() == EXIT_SIGINT, p.text
    report = RunDir(out).read_colmap_check()
    assert report["status"] == "stopped" and report["partial"] is True
    assert not RunDir(out).colmap_sfm.exists()
    _no_temporaries(out)


def test_render_keeps_the_images_done(tmp_path, gt_run):
    assert main(["fuse", str(gt_run), "--depth", "ba", "--no-progress", "--formats", "ply"]) == 0
    rd = RunDir(gt_run)
    png = rd.render_dir().image("map")
    p = Proc("render", gt_run, "--no-report")
    deadline = time.monotonic() + WAIT_S
    while not png.is_file():  # written atomically: once there, it is complete
        assert p.p.poll() is None and time.monotonic() < deadline, p.text
        time.sleep(0.01)
    p.p.send_signal(signal.SIGINT)
    assert p.finish() == EXIT_SIGINT, p.text
    record = rd.render_dir().read_record()
    assert record["partial"] is True and "map.png" in record["outputs"]
    import cv2

    for name in record["outputs"]:  # every image listed is there and complete
        assert cv2.imread(str(rd.render_dir().path / name)) is not None, name
    _no_temporaries(gt_run)


def test_render_video_stops_mid_video_and_writes_none(gt_run, synth_scene):
    """Ctrl-C once the fly-through's frames are being rendered: the video stops at the next frame,
    no flythrough.mp4 (and no temporary) is left, render.json says partial."""
    from stvo.data.trajectory_io import write_tum

    assert main(["fuse", str(gt_run), "--depth", "ba", "--no-progress", "--formats", "ply"]) == 0
    seq = synth_scene.seq
    repeat = 8  # each pose of the sequence 8 times: a 320-frame video, far longer than the stop takes
    write_tum(gt_run / "trajectory_tum.txt", np.linspace(0.0, 1.0, len(seq.T_wc) * repeat),
              np.repeat(seq.T_wc, repeat, axis=0))
    n = len(seq.T_wc) * repeat
    p = Proc("render", gt_run, "--what", "depth", "--depth-keyframes", "1", "--video", "--video-frames", n, "--no-report")
    p.wait_for(rf"fly-through: +\d+%\|[^\n]*\| *[1-9]\d*/{n}\b")  # past its first frame
    p.p.send_signal(signal.SIGINT)
    assert p.finish() == EXIT_SIGINT, p.text
    assert "Traceback" not in p.text and "stopping after the current fly-through frame" in p.text
    assert not re.search(rf"\b{n}/{n}\b", p.text), p.text  # stopped before the last frame
    rd = RunDir(gt_run)
    assert not rd.render_dir().video.exists()
    record = rd.render_dir().read_record()
    assert record["partial"] is True and "flythrough.mp4" not in record["outputs"]
    import cv2

    for name in record["outputs"]:  # the depth image done before the video is kept, complete
        assert cv2.imread(str(rd.render_dir().path / name)) is not None, name
    _no_temporaries(gt_run)


# -- damaged run folders ------------------------------------------------------------------------------
def _damage(path: Path, kind: str) -> None:
    data = path.read_bytes()
    if kind == "truncated" and path.suffix == ".txt":  # cut inside a line: its first number only
        i = data.index(b"\n", len(data) // 2)
        path.write_bytes(data[: data.index(b" ", i + 1)])
    elif kind == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif kind == "garbage":
        path.write_bytes(b"\x00\xff not what it should be {[")
    elif kind == "wrong kind":
        path.write_bytes(b'{"a": "JSON record"}\n' if path.suffix != ".json" else b"[1, 2, 3]\n")
    elif kind == "corrupted member":  # the zip directory intact, a member's bytes flipped (bad CRC)
        with zipfile.ZipFile(path) as z:
            info = z.infolist()[-1]
        buf = bytearray(data)
        at = info.header_offset + 30 + len(info.filename) + len(info.extra) + info.compress_size // 2
        buf[at] ^= 0xFF
        path.write_bytes(bytes(buf))


def _one_line(capsys, name: str) -> str:
    err = [ln for ln in capsys.readouterr().err.replace("\r", "\n").splitlines() if ln.strip()]
    assert len(err) == 1 and "Traceback" not in err[0], err
    assert name in err[0], err
    return err[0]


@pytest.mark.parametrize("kind", ["truncated", "garbage", "wrong kind", "corrupted member"])
def test_fuse_damaged_keyframes(gt_run, capsys, kind):
    _damage(gt_run / "keyframes.npz", kind)
    capsys.readouterr()
    assert main(["fuse", str(gt_run), "--depth", "ba", "--no-progress"]) == 2
    _one_line(capsys, "keyframes.npz")
    assert not (gt_run / "map").exists()


@pytest.mark.parametrize("kind", ["truncated", "garbage", "wrong kind"])
def test_fuse_damaged_run_json(gt_run, capsys, kind):
    (gt_run / "run.json").write_text(json.dumps({"command": "stvo-map run", "frames": list(range(50))}))
    _damage(gt_run / "run.json", kind)
    capsys.readouterr()
    assert main(["fuse", str(gt_run), "--no-progress"]) == 2
    _one_line(capsys, "run.json")
    assert not (gt_run / "map").exists()


@pytest.mark.parametrize("name, kind", [("trajectory_tum.txt", "truncated"), ("trajectory_tum.txt", "wrong kind"),
                                        ("trajectory_tum.txt", "garbage"), ("map.json", "garbage"),
                                        ("map.json", "wrong kind")])
def test_render_damaged_inputs(gt_run, capsys, name, kind, synth_scene):
    from stvo.data.trajectory_io import write_tum

    kfs = synth_scene.kfs
    write_tum(gt_run / "trajectory_tum.txt", kfs.timestamps, kfs.T_wc)
    (gt_run / "map").mkdir()
    (gt_run / "map" / "map.json").write_text(json.dumps({"scale": 1.0, "keyframes": len(kfs)}))
    path = gt_run / name if name != "map.json" else gt_run / "map" / name
    _damage(path, kind)
    capsys.readouterr()
    assert main(["render", str(gt_run), "--what", "trajectory,depth", "--no-report"]) == 2
    _one_line(capsys, name)
    assert not (gt_run / "render").exists()


@pytest.mark.parametrize("kind", ["truncated", "garbage", "wrong kind", "corrupted member"])
def test_damaged_depths_npz(tmp_path, kind):
    from stvo.errors import InputError
    from stvo.io.run_dir import MapDir
    from stvo_map.mvs.pipeline import KeyframeDepths

    md = MapDir(tmp_path / "map")
    K = 3
    kd = KeyframeDepths(np.ones((K, 24, 32), np.float32), np.ones((K, 24, 32), np.float32), np.array(["mvs"] * K),
                        None, [np.array([1]), np.array([0]), np.array([1])], np.arange(K))
    kd.save(md.depths)
    assert md.read_depths()["depth"].shape == (K, 24, 32)
    _damage(md.depths, kind)
    with pytest.raises(InputError, match="depths.npz"):
        md.read_depths()


@pytest.mark.parametrize("kind", ["truncated", "garbage", "wrong kind"])
def test_damaged_checkpoint_and_training_state(tmp_path, capsys, frames_dir, kind):
    import torch

    from stvo.errors import InputError
    from stvo.net.checkpoint import read_training_state

    bad = tmp_path / "stvo.pth"
    bad.write_bytes(Path(REPO / "checkpoints" / "stvo_base.pth").read_bytes()[:200_000])
    _damage(bad, kind)
    capsys.readouterr()
    out = tmp_path / "out"
    assert main(["run", str(frames_dir), "--out", str(out), "--matcher", "stvo", "--weights", str(bad),
                 "--device", "cpu", "--quiet"]) == 2
    _one_line(capsys, "stvo.pth")
    assert not out.exists() or not any(out.iterdir())
    state = tmp_path / "last.pt"
    torch.save({"format": "x", "step": 3}, state)
    assert read_training_state(state)["step"] == 3
    _damage(state, kind if kind != "wrong kind" else "garbage")
    with pytest.raises(InputError, match="last.pt"):
        read_training_state(state)


# -- outputs that cannot be written -------------------------------------------------------------------
def test_file_size_limit_leaves_earlier_outputs(gt_run):
    """RLIMIT_FSIZE below the mesh's size: one line, exit 2, the earlier map.json untouched, no
    temporary file left (without SIGXFSZ ignored the kernel would kill the process instead)."""
    md = RunDir(gt_run).map_dir()
    md.path.mkdir()
    earlier = json.dumps({"keyframes": 20, "outputs": ["map.json"], "note": "an earlier fuse"})
    md.summary.write_text(earlier)
    limit = 200_000  # bytes: the 20-keyframe mesh is larger, the interpreter's own files are not written

    def cap():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    p = Proc("fuse", gt_run, "--depth", "ba", "--no-filter", "--no-progress", "--formats", "ply", preexec_fn=cap)
    assert p.finish() == 2, p.text
    lines = [ln for ln in p.text.splitlines() if ln.strip()]
    assert lines[-1].startswith("stvo-map fuse: error: file too large") and "mesh.ply" in lines[-1], p.text
    assert "Traceback" not in p.text
    assert md.summary.read_text() == earlier
    _no_temporaries(gt_run)


def test_read_only_output_folder(gt_run, capsys):
    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders")
    md = RunDir(gt_run).map_dir()
    md.path.mkdir()
    os.chmod(md.path, 0o555)
    try:
        assert main(["fuse", str(gt_run), "--depth", "ba", "--no-progress"]) == 2
        assert "permission denied" in _one_line(capsys, "map")
    finally:
        os.chmod(md.path, 0o755)


# -- an unexpected error -------------------------------------------------------------------------------
def test_unexpected_error_keeps_the_run(tmp_path, frames_dir, capsys, monkeypatch):
    """A bug at frame 20 (injected into the sparse frontend): the frames before it are saved,
    run.json says "status": "error", the terminal gets one line, the traceback goes to error.log."""
    from stvo.vo.sparse.odometry import SparseOdometry

    real = SparseOdometry.track

    def track(self, frame):
        if self.n_frames == 20:
            raise ZeroDivisionError("injected fault")
        return real(self, frame)

    monkeypatch.setattr(SparseOdometry, "track", track)
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["run", str(frames_dir), "--out", str(out), "--frontend", "sparse", "--device", "cpu", "--quiet"]) == 1
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "ZeroDivisionError: injected fault" in err[0] and ERROR_LOG in err[0], err
    info = RunDir(out).read_info()
    assert info["status"] == "error" and "injected fault" in info["error"] and info["frames"] == 20
    assert info["partial"] is True
    t, T = read_tum(out / "trajectory_tum.txt")
    assert len(t) == 20 and np.isfinite(T).all()
    KeyframeSet.load(out / "keyframes.npz")
    log = (out / ERROR_LOG).read_text()
    assert "Traceback" in log and "ZeroDivisionError: injected fault" in log


# -- stvo-map train ------------------------------------------------------------------------------------
def test_train_stops_between_steps_and_resumes(tmp_path):
    import yaml

    from stvo.data.synthetic import write_tartanair
    from stvo.net.checkpoint import read_training_state
    from stvo.train.trainer import STATE_NAME

    scene = write_tartanair(render_sequence(SynthConfig(frames=12, height=64, width=64, seed=11, fps=10.0)),
                            tmp_path / "scene")
    steps = 200
    raw = {"data": {"roots": [str(scene)], "synthetic_scenes": 0, "val_scenes": 0, "cache_dir": str(tmp_path / "cache"),
                    "image_size": [64, 64], "clip_frames": 3, "max_edges": 4},
           "model": {"iters": 1, "no_grad_iters": 0}, "optim": {"steps": steps},
           "run": {"out": str(tmp_path / "run"), "save_every": 1000, "tensorboard": False}}
    cfg = tmp_path / "train.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    p = Proc("train", "--config", cfg)
    p.wait_for(rf"train: [^\n]*\b[1-9]\d*/{steps}\b")  # past its first step
    p.p.send_signal(signal.SIGINT)
    assert p.finish() == EXIT_SIGINT, p.text
    assert "resumable state saved" in p.text and "Traceback" not in p.text
    state = read_training_state(next((tmp_path / "run").rglob(STATE_NAME)))
    assert 1 <= int(state["step"]) < steps
