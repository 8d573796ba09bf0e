"""``stvo-map render`` on a run folder built from a synthetic ground-truth scene."""
from __future__ import annotations

import json

import cv2
import matplotlib
import numpy as np
import pytest

from stvo.data.trajectory_io import write_tum
from stvo.vo.keyframe_set import KeyframeSet
from stvo_map.cli import main
from viewers.trajectory_plot import TRAJECTORY_COLORS

FRAMES, HEIGHT, WIDTH = 8, 96, 128
SIM3_SCALE = 0.5  # the "estimate" is the ground truth in another Sim(3) frame


def _keyframes(seq) -> KeyframeSet:
    """Every frame a keyframe, inverse depth = 1 / ground-truth depth."""
    disps = (1.0 / np.maximum(seq.depths, 1e-6)).astype(np.float32) * (seq.depths > 0)
    K = len(seq.depths)
    return KeyframeSet(
        timestamps=seq.timestamps, frame_index=np.arange(K), T_wc=seq.T_wc,
        intrinsics=np.tile(seq.intrinsics, (K, 1)), disps=disps[:, ::8, ::8], disps_up=disps,
        confidence=np.ones_like(disps), images=seq.images,
    )


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from stvo.data.synthetic import SynthConfig, render_sequence
    from stvo.io.run_dir import RunDir
    from stvo_map.pipeline import MapOptions, fuse_map

    seq = render_sequence(SynthConfig(frames=FRAMES, height=HEIGHT, width=WIDTH, seed=0, noise_sigma=0.0,
                                      exposure_variation=0.0, texture_size=64, fps=5.0))
    d = tmp_path_factory.mktemp("run")
    write_tum(d / "groundtruth.txt", seq.timestamps, seq.T_wc)
    # as in a real run, trajectory and keyframes share the VO's frame, a Sim(3) away from the GT
    S = np.eye(4)
    S[:3, :3] = SIM3_SCALE * cv2.Rodrigues(np.array([0.2, -0.5, 0.1]))[0]
    S[:3, 3] = [1.0, 2.0, -3.0]
    T_est = S @ seq.T_wc
    T_est[:, :3, :3] /= SIM3_SCALE  # keep rotations orthonormal
    write_tum(d / "trajectory_tum.txt", seq.timestamps, T_est)
    seq.T_wc, seq.depths = T_est, seq.depths * SIM3_SCALE
    _keyframes(seq).save(d / "keyframes.npz")
    (d / "run.json").write_text(json.dumps({"inputs": {"gt": str(d / "groundtruth.txt")}}))
    fuse_map(RunDir(d), MapOptions(formats=("ply",), progress=False))
    return d


def _colour_pixels(img_rgb, rgb, tol=40):
    return np.abs(img_rgb.astype(int) - np.asarray(rgb)).sum(-1) < tol


def test_render_writes_map_trajectory_and_depth_images(run_dir, capsys):
    out = run_dir / "render"
    assert main(["render", str(run_dir), "--size", "320x240"]) == 0
    names = sorted(p.name for p in out.glob("*.png"))
    kfs = KeyframeSet.load(run_dir / "keyframes.npz")
    depth_names = [f"depth_{i:06d}.png" for i in (0, 2, 5, 7)]  # 4 evenly spaced of 8
    assert names == sorted(["map.png", "trajectory.png", "trajectory_error.png"] + depth_names)
    assert (out / "trajectory.pdf").is_file() and (out / "trajectory_error.pdf").is_file()  # vector figures
    assert (run_dir / "report.html").is_file() and (out / "render.json").is_file()
    assert "wrote" in capsys.readouterr().out

    # map: the room is in view, the trajectory (blue -> red) and frustums are drawn on it
    m = cv2.imread(str(out / "map.png"))[..., ::-1]
    assert m.shape == (240, 320, 3)
    assert 0.1 < (m != 255).any(-1).mean() < 0.95
    start = _colour_pixels(m, (26, 76, 255), tol=30)
    end = _colour_pixels(m, (255, 51, 26), tol=30)
    assert start.sum() > 5 and end.sum() > 5

    # depth: turbo colours, monotone in the inverse depth, one range for all keyframes
    lut = np.round(255 * matplotlib.colormaps["turbo"](np.linspace(0, 1, 256))[:, :3])
    for name, k in zip(depth_names, (0, 2, 5, 7)):
        img = cv2.imread(str(out / name))[..., ::-1].reshape(-1, 3).astype(float)
        level = np.argmin(((img[:, None] - lut[None]) ** 2).sum(-1), axis=1)
        disp = kfs.disps_up[k].ravel()
        ok = disp > 0
        corr = np.corrcoef(np.argsort(np.argsort(disp[ok])), np.argsort(np.argsort(level[ok])))[0, 1]
        assert corr > 0.97  # rank correlation: nearer is always "hotter"

    # trajectory: the Sim(3)-aligned estimate covers the ground truth in the top view
    t = cv2.imread(str(out / "trajectory.png"))[..., ::-1]
    W = t.shape[1]
    top = t[:, : W // 2]
    gt_px = _colour_pixels(top, [int(TRAJECTORY_COLORS[0][i:i + 2], 16) for i in (1, 3, 5)]).sum()
    est_px = _colour_pixels(top, [int(TRAJECTORY_COLORS[1][i:i + 2], 16) for i in (1, 3, 5)]).sum()
    # the estimate (drawn last) hides the ground truth: only its legend swatch stays blue
    assert est_px > 300 and gt_px < 0.2 * est_px


def test_render_no_cameras_draws_the_map_alone(run_dir, tmp_path):
    out = tmp_path / "bare"
    assert main(["render", str(run_dir), "--what", "map", "--size", "320x240", "--no-cameras", "--no-report",
                 "--out", str(out)]) == 0
    m = cv2.imread(str(out / "map.png"))[..., ::-1]
    assert 0.05 < (m != 255).any(-1).mean() < 0.95  # the room is there (measured 0.098) ...
    # ... without the trajectory's start (blue) and end (red) colours
    assert _colour_pixels(m, (26, 76, 255), tol=30).sum() == 0 and _colour_pixels(m, (255, 51, 26), tol=30).sum() == 0


def test_keyframe_view_reproduces_the_keyframe_image(run_dir, tmp_path):
    out = tmp_path / "kf"
    assert main(["render", str(run_dir), "--what", "mesh", "--view", "keyframe:3", "--out", str(out)]) == 0
    img = cv2.imread(str(out / "mesh.png"))
    kfs = KeyframeSet.load(run_dir / "keyframes.npz")
    assert img.shape == kfs.images[3].shape
    seen = (img != 255).any(-1)
    assert seen.mean() > 0.85
    # the fused colours seen from the keyframe's own pose match the keyframe's pixels
    err = np.abs(img[seen].astype(int) - kfs.images[3][seen].astype(int)).mean(-1)
    assert np.median(err) < 8


def test_points_only_and_bird_eye(run_dir, tmp_path):
    out = tmp_path / "pts"
    assert main(["render", str(run_dir), "--what", "points", "--elevation", "90", "--size", "160x120",
                 "--out", str(out)]) == 0
    assert [p.name for p in out.iterdir() if p.suffix == ".png"] == ["points.png"]
    img = cv2.imread(str(out / "points.png"))
    assert img.shape == (120, 160, 3) and (img != 255).any(-1).mean() > 0.05


def test_bad_input_exits_2_with_one_line(run_dir, tmp_path, capsys):
    assert main(["render", str(tmp_path / "missing")]) == 2
    assert "run folder not found" in capsys.readouterr().err
    empty_run = tmp_path / "bare"
    empty_run.mkdir()
    (empty_run / "trajectory_tum.txt").write_text((run_dir / "trajectory_tum.txt").read_text())
    assert main(["render", str(empty_run), "--what", "mesh"]) == 2
    err = capsys.readouterr().err
    assert "no mesh" in err and "stvo-map fuse" in err and len(err.strip().splitlines()) == 1
    # without a map the default still writes the trajectory figure
    assert main(["render", str(empty_run)]) == 0
    assert (empty_run / "render" / "trajectory.png").is_file()
    assert main(["render", str(run_dir), "--view", "keyframe:99", "--out", str(tmp_path / "x")]) == 2
    assert "out of range" in capsys.readouterr().err
