"""``stvo-map run --calib auto``: COLMAP self-calibration on KLT tracks recovers the synthetic
generator's known focal length (pinhole and radial models) and TartanAir P000's; static and
textureless clips exit 2 with one line; the rule that picks among the focal priors' models."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stvo.data.calib import read_calib
from stvo.data.synthetic import SynthConfig, render_sequence, write_video

REPO = Path(__file__).resolve().parents[2]
W, H, F = 256, 192, 180.0  # focal 180 px: a 71 degree horizontal field of view (not the generator's default)
FRAMES = 24  # two interleaved halves of 12 frames for the two self-calibration estimates


def _cli(*args) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "stvo_map.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, env=env, timeout=600)


@pytest.fixture(scope="module")
def rendered():
    return render_sequence(SynthConfig(scene="room", trajectory="handheld", frames=2 * FRAMES, width=W, height=H,
                                       fx=F, fy=F, seed=3))


def test_calib_auto_recovers_synthetic_focal(rendered, tmp_path):
    video = write_video(rendered, tmp_path / "video", codec="ffv1")
    (video.parent / "calib.txt").unlink()  # an uncalibrated clip: nothing but the pixels
    out = tmp_path / "run"
    res = _cli("run", video, "--out", out, "--calib", "auto", "--matcher", "dis", "--device", "cpu", "--quiet",
               "--stride", 2, "--max-frames", FRAMES)
    assert res.returncode == 0, res.stderr
    K, dist = read_calib(out / "calib_estimated.txt")
    assert abs(K[0] - F) / F < 0.05 and abs(K[1] - F) / F < 0.05  # the bound: 5%
    true_c = np.array([(W - 1) / 2.0, (H - 1) / 2.0])  # the generator's principal point
    assert np.all(np.abs(K[2:] - true_c) / np.array([W, H]) < 0.05)
    assert not np.any(dist)  # the default model is a pinhole
    info = json.loads((out / "run.json").read_text())
    ca = info["calib_auto"]
    assert ca["confidence"] in ("high", "medium") and all(c["ok"] for c in ca["checks"].values())
    assert "focal_agreement" in ca["checks"]  # the two halves were both reconstructed and agree
    assert "calib_estimated.txt" in info["outputs"]
    # the run used the estimate: its working intrinsics are the estimated ones (no resize here)
    np.testing.assert_allclose(info["inputs"]["intrinsics"], K, rtol=1e-9)



def _assert_refused_with_one_line(clip, video_dir, run_dir, needle: str) -> None:
    """``run --calib auto`` on ``clip`` exits 2 with one stderr line naming ``needle``, writing no trajectory."""
    video = write_video(clip, video_dir, codec="ffv1")
    res = _cli("run", video, "--out", run_dir, "--calib", "auto", "--matcher", "dis", "--quiet")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "--calib auto" in lines[0] and needle in lines[0]
    assert not (run_dir / "trajectory_tum.txt").exists()

def test_calib_auto_static_clip_exits_2_with_one_line(rendered, tmp_path):
    import dataclasses

    n = 8  # above the self-calibration's minimum of 6 frames, so COLMAP itself has to fail
    still = dataclasses.replace(rendered, images=np.repeat(rendered.images[:1], n, axis=0),
                                timestamps=rendered.timestamps[:n], T_wc=np.repeat(rendered.T_wc[:1], n, axis=0),
                                depths=np.repeat(rendered.depths[:1], n, axis=0))
    _assert_refused_with_one_line(still, tmp_path / "still", tmp_path / "run", "--intrinsics")


def test_calib_auto_textureless_clip_exits_2_with_one_line(rendered, tmp_path):
    import dataclasses

    n = 12
    flat = dataclasses.replace(rendered, images=np.full_like(rendered.images[:n], 128),
                               timestamps=rendered.timestamps[:n], T_wc=rendered.T_wc[:n], depths=rendered.depths[:n])
    _assert_refused_with_one_line(flat, tmp_path / "flat", tmp_path / "run", "registered")


def test_calib_auto_tartanair_p000(shared_data):
    """Low texture, repetitive tiles, a 90 degree field of view (far from COLMAP's prior 1.2 max(W, H)):
    the KLT tracks and the focal priors recover the camera (true fx = fy = 160, c = (160, 120)).

    Two of the default priors (test time): the widest and COLMAP's own 1.2 max(W, H), from which
    bundle adjustment ends in a worse-fitting minimum (~260 px) that the choice must reject."""
    from stvo_map.self_calib import PRIOR_FOCAL_FACTORS, SelfCalibConfig, calibrate_input

    priors = (PRIOR_FOCAL_FACTORS[0], PRIOR_FOCAL_FACTORS[-1])
    est = calibrate_input(shared_data / "tartanair" / "P000_320x240", progress=False,
                          config=SelfCalibConfig(prior_factors=priors))
    assert len(est["candidates"]) == 2
    fx, fy, cx, cy = est["native_intrinsics"]
    assert abs(fx - 160.0) / 160.0 < 0.05 and abs(fy - 160.0) / 160.0 < 0.05
    assert abs(cx - 160.0) / 320 < 0.05 and abs(cy - 120.0) / 240 < 0.05
    assert est["confidence"] in ("high", "medium") and est["checks"]["focal_agreement"]["ok"]
    # the kept model is the best-fitting of the priors' (most registered, then lowest reprojection error)
    cands = [c for c in est["candidates"] if c["focal_px"] is not None]
    top = max(c["registered"] for c in cands)
    assert est["reprojection_error_px"] == min(c["reprojection_error_px"] for c in cands if c["registered"] == top)


def test_calib_auto_radial_model(rendered, tmp_path):
    """``--calib-model radial`` (SIMPLE_RADIAL): the focal length within 5 % and a small radial
    coefficient for the generator's distortion-free camera (one prior, one model: test time)."""
    from stvo_map.self_calib import CALIB_MODELS, SelfCalibConfig, calibrate_input

    video = write_video(rendered, tmp_path / "video", codec="ffv1")
    (video.parent / "calib.txt").unlink()
    cfg = SelfCalibConfig(camera_model=CALIB_MODELS["radial"], prior_factors=(0.8,), consistency_check=False)
    est = calibrate_input(video, config=cfg, progress=False)  # all 48 frames: the radial term needs the views
    f = est["native_intrinsics"][0]
    assert abs(f - F) / F < 0.05
    k1 = est["calib"][4]
    assert k1 != 0.0 and abs(k1) < 0.05 and est["calib"][5:] == [0.0, 0.0, 0.0]
    assert est["confidence"] == "low"  # no second estimate to confirm it


def test_choose_model_rule():
    """Inside the field-of-view bounds first, then most registered, then lowest reprojection error."""
    from stvo_map.self_calib import choose_model
    from stvo_map.track_sfm import TrackSfmResult

    def res(f, reg, err):
        return TrackSfmResult(n_frames=60, n_registered=reg, camera_params=np.array([f, 160.5, 120.5]),
                              mean_reprojection_error=err)

    results = [res(80.0, 60, 0.5), res(262.0, 54, 0.85), res(166.0, 54, 0.68), res(170.0, 50, 0.3),
               TrackSfmResult(n_frames=60)]
    assert choose_model(results, (100.0, 900.0)) == 2  # 80 px is outside; 54 registered; 0.68 < 0.85 px
    assert choose_model(results) == 0  # without bounds the most registered wins
    assert choose_model([TrackSfmResult(n_frames=60), res(300.0, 3, 1.5)], (100.0, 900.0)) == 1
