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
    assert not np.any(dist)  # a distortion-free camera: the automatic choice keeps the pinhole
    info = json.loads((out / "run.json").read_text())
    ca = info["calib_auto"]
    assert ca["camera_model"] == "SIMPLE_PINHOLE" and ca["model_selection"]["chosen"] == "pinhole"
    assert ca["undistort"]["applied"] is False and info["inputs"]["undistorted"] is False
    assert info["inputs"]["intrinsics_source"] == "calib auto"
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
    from stvo_map.calib.self_calib import PRIOR_FOCAL_FACTORS, SelfCalibConfig, calibrate_input

    priors = (PRIOR_FOCAL_FACTORS[0], PRIOR_FOCAL_FACTORS[-1])
    est = calibrate_input(shared_data / "tartanair" / "P000_320x240", progress=False,
                          config=SelfCalibConfig(prior_factors=priors))
    assert len(est["candidates"]) == 2
    fx, fy, cx, cy = est["native_intrinsics"]
    assert abs(fx - 160.0) / 160.0 < 0.05 and abs(fy - 160.0) / 160.0 < 0.05
    assert abs(cx - 160.0) / 320 < 0.05 and abs(cy - 120.0) / 240 < 0.05
    assert est["confidence"] in ("high", "medium") and est["checks"]["focal_agreement"]["ok"]
    # the kept model is mapped from the best-fitting of the priors' (most registered, then lowest
    # reprojection error; the priors are tried on the first half of the keyframes)
    cands = [c for c in est["candidates"] if c["focal_px"] is not None]
    top = max(c["registered"] for c in cands)
    best = min((c for c in cands if c["registered"] == top), key=lambda c: c["reprojection_error_px"])
    assert est["prior_focal_px"] == best["prior_focal_px"]
    assert all(c["frames"] == len(est["keyframes"][0::2]) for c in est["candidates"])


def test_calib_auto_radial_model(rendered, tmp_path):
    """``--calib-model radial`` (SIMPLE_RADIAL): the focal length within 5 % and a small radial
    coefficient for the generator's distortion-free camera (one prior, one model: test time)."""
    from stvo_map.calib.self_calib import CALIB_MODELS, SelfCalibConfig, calibrate_input

    video = write_video(rendered, tmp_path / "video", codec="ffv1")
    (video.parent / "calib.txt").unlink()
    cfg = SelfCalibConfig(camera_model=CALIB_MODELS["radial"], prior_factors=(0.8,), consistency_check=False)
    est = calibrate_input(video, config=cfg, progress=False)  # all 48 frames: the radial term needs the views
    f = est["native_intrinsics"][0]
    assert abs(f - F) / F < 0.05
    k1 = est["distortion"][0]
    assert k1 != 0.0 and abs(k1) < 0.05 and est["camera_model"] == "SIMPLE_RADIAL"
    # forced: the coefficient is used (frames undistorted) exactly when it moves the corner >= 1 px
    from stvo_map.calib.self_calib import corner_displacement_px

    disp = corner_displacement_px(k1, f, (W, H))
    assert est["undistort"]["corner_displacement_px"] == pytest.approx(disp)
    assert est["undistort"]["applied"] == (disp >= 1.0)
    assert est["calib"][4:] == ([k1] if disp >= 1.0 else [0.0]) + [0.0, 0.0, 0.0]
    assert est["confidence"] == "low"  # no second estimate to confirm it


def test_choose_model_rule():
    """Inside the field-of-view bounds first, then most registered, then lowest reprojection error."""
    from stvo_map.calib.self_calib import choose_model
    from stvo_map.colmap.track_sfm import TrackSfmResult

    def res(f, reg, err):
        return TrackSfmResult(n_frames=60, n_registered=reg, camera_params=np.array([f, 160.5, 120.5]),
                              mean_reprojection_error=err)

    results = [res(80.0, 60, 0.5), res(262.0, 54, 0.85), res(166.0, 54, 0.68), res(170.0, 50, 0.3),
               TrackSfmResult(n_frames=60)]
    assert choose_model(results, (100.0, 900.0)) == 2  # 80 px is outside; 54 registered; 0.68 < 0.85 px
    assert choose_model(results) == 0  # without bounds the most registered wins
    assert choose_model([TrackSfmResult(n_frames=60), res(300.0, 3, 1.5)], (100.0, 900.0)) == 1


# ---- the automatic camera model on a distorted lens ------------------------------------------------
K1 = -0.1  # barrel distortion (OpenCV / COLMAP SIMPLE_RADIAL k1 on normalised coordinates)
WD, HD = 256, 192  # distorted frames, cut from a wider 320x240 rendering so that no corner is empty


def _distort(images: np.ndarray, f: float, k1: float) -> np.ndarray:
    """Frames of a lens with radial distortion ``k1``: output pixel ``p_d`` samples the pinhole
    rendering at ``undistort(p_d)`` (OpenCV's model, inverted by cv2.undistortPoints)."""
    import cv2

    K_out = np.array([[f, 0, (WD - 1) / 2], [0, f, (HD - 1) / 2], [0, 0, 1]])
    v, u = np.mgrid[0:HD, 0:WD].astype(np.float64)
    pts = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2)
    xu = cv2.undistortPoints(pts, K_out, np.array([k1, 0, 0, 0])).reshape(HD, WD, 2)
    h0, w0 = images.shape[1:3]
    mx = (f * xu[..., 0] + (w0 - 1) / 2).astype(np.float32)
    my = (f * xu[..., 1] + (h0 - 1) / 2).astype(np.float32)
    assert mx.min() >= 0 and mx.max() <= w0 - 1 and my.min() >= 0 and my.max() <= h0 - 1
    return np.stack([cv2.remap(im, mx, my, cv2.INTER_LINEAR) for im in images])


@pytest.fixture(scope="module")
def wide():
    return render_sequence(SynthConfig(scene="room", trajectory="handheld", frames=2 * FRAMES, width=320,
                                       height=240, fx=F, fy=F, seed=3))


def test_calib_auto_chooses_radial_and_undistorts_a_distorted_lens(wide, tmp_path):
    """A lens with k1 = -0.1 (the corner moves ~12 px): the automatic choice keeps the radial model,
    recovers k1 and the focal length, and the frames the VO then reads are the undistorted ones
    (close to the pinhole rendering, unlike the distorted frames)."""
    import dataclasses

    from stvo.data import open_input
    from stvo_map.calib.self_calib import SelfCalibConfig, calibrate_input, corner_displacement_px

    seq = dataclasses.replace(wide, images=_distort(wide.images, F, K1), intrinsics=np.array([F, F, 127.5, 95.5]))
    video = write_video(seq, tmp_path / "video", codec="ffv1")
    (video.parent / "calib.txt").unlink()
    cfg = SelfCalibConfig(prior_factors=(0.8,), consistency_check=False)  # one prior: test time
    est = calibrate_input(video, config=cfg, progress=False)
    sel = est["model_selection"]
    assert est["camera_model"] == "SIMPLE_RADIAL" and sel["chosen"] == "radial", sel
    assert sel["chi2"] >= 10.83 and sel["error_ratio"] <= 0.95 and sel["radial"]["corner_displacement_px"] >= 1.0
    assert abs(est["distortion"][0] - K1) < 0.3 * abs(K1)
    assert abs(est["native_intrinsics"][0] - F) / F < 0.05
    assert est["undistort"]["applied"] and est["calib"][4] == est["distortion"][0]
    true_disp = corner_displacement_px(K1, F, (WD, HD))
    assert abs(est["undistort"]["corner_displacement_px"] - true_disp) < 0.3 * true_disp
    # what `run` reads with the estimate: undistorted frames, close to the pinhole rendering's centre
    src = open_input(video, intrinsics=est["calib"])
    assert src.undistorts
    i = 5
    ref = wide.images[i][24:24 + HD, 32:32 + WD].astype(float)  # the pinhole view of the same pixels
    inner = (slice(20, HD - 20), slice(20, WD - 20))  # away from the border the remap leaves empty
    err_und = np.abs(src[i].image.astype(float) - ref)[inner].mean()
    err_dist = np.abs(seq.images[i].astype(float) - ref)[inner].mean()
    assert err_und < 0.5 * err_dist, (err_und, err_dist)


def test_choose_camera_model_rule():
    """Radial only when the error drops to <= 0.95 x the pinhole's, the drop is significant
    (chi-square(1) >= 10.83 with 2 observations per point) AND the corner moves >= 1 px."""
    from stvo_map.calib.self_calib import choose_camera_model
    from stvo_map.colmap.track_sfm import TrackSfmResult

    def res(err, k=None, reg=40, f=180.0, points=500):
        p = [f, 128.0, 96.0] + ([k] if k is not None else [])
        return TrackSfmResult(n_frames=40, n_registered=reg, camera_params=np.array(p), mean_reprojection_error=err,
                              n_points3D=points)

    # corner radius of 256x192: 159.4 px; k1 = -0.1 at f = 180 moves it 12.5 px
    assert choose_camera_model(res(1.0), res(0.5, -0.1), (WD, HD))[0]
    assert not choose_camera_model(res(1.0), res(0.96, -0.1), (WD, HD))[0]  # a 4 % drop: not enough
    assert choose_camera_model(res(1.0), res(0.94, -0.1), (WD, HD))[0]
    # 1000 observations: 0.94 x the error gives 1000 (1 - 0.8836) / 0.8836 = 132 >= 10.83; 10 give 1.3
    assert not choose_camera_model(res(1.0, points=5), res(0.94, -0.1, points=5), (WD, HD))[0]
    assert not choose_camera_model(res(1.0), res(0.5, -0.005), (WD, HD))[0]  # 0.6 px at the corner
    assert not choose_camera_model(res(1.0), res(0.5, -0.1, reg=30), (WD, HD))[0]  # fewer registered
    keep, rec = choose_camera_model(res(1.0), res(0.5, -0.1), (WD, HD))
    assert rec["chosen"] == "radial" and abs(rec["radial"]["corner_displacement_px"] - 12.5) < 0.1


@pytest.mark.parametrize("f35,warns", [(25, False), (35, True)])
def test_calib_auto_exif_focal_is_a_prior_and_a_check(rendered, tmp_path, f35, warns):
    """A photo folder with an EXIF 35 mm focal length: it is one more focal prior, and an estimate
    more than 15 % from it is a warning (25 mm on a 256 px wide image: 177.8 px, 1 % from the true
    180 px; 35 mm: 248.9 px, 38 % off)."""
    from PIL import Image

    from stvo.data.exif import EXIF_IFD_TAG, FOCAL_35MM_TAG
    from stvo_map.calib.self_calib import CALIB_MODELS, EXIF_FOCAL_TOLERANCE, SelfCalibConfig, calibrate_input

    ex = Image.Exif()
    ex.get_ifd(EXIF_IFD_TAG)[FOCAL_35MM_TAG] = f35
    for i, img in enumerate(rendered.images[::2]):
        Image.fromarray(img[..., ::-1]).save(tmp_path / f"IMG_{i}.jpg", quality=95, exif=ex.tobytes())
    cfg = SelfCalibConfig(camera_model=CALIB_MODELS["pinhole"], prior_factors=(0.8,), consistency_check=False)
    est = calibrate_input(tmp_path, config=cfg, progress=False)
    f_exif = f35 / 36 * W
    assert est["exif_focal_px"] == pytest.approx(f_exif)
    assert [c["prior_focal_px"] for c in est["candidates"]] == pytest.approx([0.8 * W, f_exif])
    assert abs(est["native_intrinsics"][0] - F) / F < 0.05
    assert est["exif_agreement"]["ok"] is (not warns)
    assert (abs(est["native_intrinsics"][0] - f_exif) / f_exif > EXIF_FOCAL_TOLERANCE) is warns
    assert len(est["warnings"]) == int(warns)
    if warns:
        assert "EXIF focal length 249 px" in est["warnings"][0]
