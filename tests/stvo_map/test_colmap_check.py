"""COLMAP cross-check (stvo_map.colmap.check, ``stvo-map colmap-check``) with real pycolmap SfM.

One COLMAP run (module fixture) on a synthetic textured room, as a finished ``stvo-map run`` folder
whose "VO" trajectory is the ground truth moved by a known similarity (so every number the check
reports has a known answer); the comparison logic is also tested on its own, and the error paths.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from stvo.data import read_tum, write_tum
from stvo.errors import InputError
from stvo_map.cli import main
from stvo_map.colmap.check import (
    MIN_REGISTERED,
    ColmapSfmConfig,
    compare_trajectories,
    open_run_frames,
    path_length,
    run_sfm,
)
from stvo_map.export.colmap import read_colmap_poses

# 20 frames at 10 fps of the handheld room, seed 0 (0.84 m of path at ~3 m depth): enough parallax
# for COLMAP's initial pair (init_min_tri_angle 16 deg); 25 frames at 30 fps register none (measured).
FRAMES, FPS, H, W, SEED = 20, 10.0, 240, 320, 0
# Measured here (seed 0, three runs; COLMAP is multi-threaded, not bit-exact): 20/20 registered,
# Sim3 ATE 0.43-0.56 % of the path length. Other scene seeds gave 0.7 % (3), 4 % (1) and 29 % (2,
# a wrong COLMAP reconstruction), so the scene is fixed. Bounds with margin:
MIN_REGISTERED_FRACTION = 0.9
MAX_REL_ATE = 0.03
# SIFT budget for the test (the 320x240 renders give fewer features than this anyway).
TEST_FEATURES = 2048
# The "VO" trajectory: ground truth mapped by this similarity (monocular scale and frame).
VO_SCALE = 0.37


def _random_sim3(rng, scale):
    from scipy.spatial.transform import Rotation

    S = np.eye(4)
    S[:3, :3] = scale * Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    S[:3, 3] = rng.normal(size=3) * 5
    return S


def _sim3_poses(S, T_wc):
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    out = T_wc.copy()
    out[:, :3, :3] = (S[:3, :3] / s) @ T_wc[:, :3, :3]
    out[:, :3, 3] = T_wc[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    return out


def _write_run(run_dir, seq_dir, timestamps, T_wc_vo, intrinsics, stride=1, max_frames=None):
    run_dir.mkdir(parents=True, exist_ok=True)
    write_tum(run_dir / "trajectory_tum.txt", timestamps, T_wc_vo)
    info = {"command": "stvo-map run", "inputs": {
        "input": str(seq_dir), "format": "tartanair", "stride": stride, "max_frames": max_frames,
        "resize": None, "working_size": [W, H], "intrinsics": [float(v) for v in intrinsics], "calib": None, "gt": None}}
    (run_dir / "run.json").write_text(json.dumps(info))
    return run_dir


@pytest.fixture(scope="module")
def synth_run(tmp_path_factory):
    """A synthetic sequence on disk (TartanAir layout), a run folder for it, and one colmap-check of it."""
    from stvo.data.synthetic import SynthConfig, render_sequence, write_tartanair

    root = tmp_path_factory.mktemp("colmap_check")
    seq = render_sequence(SynthConfig(frames=FRAMES, height=H, width=W, fps=FPS, seed=SEED))
    seq_dir = write_tartanair(seq, root / "seq")
    S = _random_sim3(np.random.default_rng(1), VO_SCALE)
    run_dir = _write_run(root / "run", seq_dir, seq.timestamps, _sim3_poses(S, seq.T_wc), seq.intrinsics)
    rc = main(["colmap-check", str(run_dir), "--quiet", "--max-features", str(TEST_FEATURES)])
    report = json.loads((run_dir / "colmap_check.json").read_text())
    return {"seq": seq, "seq_dir": seq_dir, "run_dir": run_dir, "rc": rc, "report": report, "S": S, "root": root}


def test_colmap_registers_and_matches_ground_truth(synth_run):
    rep = synth_run["report"]
    assert synth_run["rc"] == 0 and rep["status"] == "ok"
    c = rep["colmap"]
    assert c["frames"] == FRAMES
    assert c["registered"] / FRAMES >= MIN_REGISTERED_FRACTION
    assert c["intrinsics"] == pytest.approx(list(synth_run["seq"].intrinsics))  # the known camera, not refined
    cmp = rep["comparison"]
    g = cmp["colmap_vs_gt"]
    assert g["n_matched"] == c["registered"]
    assert g["rmse"] / path_length(synth_run["seq"].T_wc) < MAX_REL_ATE
    assert g["rmse_relative"] < MAX_REL_ATE


def test_vo_comparison_has_known_answers(synth_run):
    """The VO is GT moved by a similarity: exact vs GT, scale 1 / VO_SCALE, VO vs COLMAP = COLMAP's error."""
    cmp = synth_run["report"]["comparison"]
    assert cmp["vo_vs_gt"]["rmse"] < 1e-6
    assert cmp["vo_vs_gt"]["scale"] == pytest.approx(1 / VO_SCALE, rel=1e-6)
    assert cmp["vo_vs_gt"]["n_matched"] == FRAMES
    assert cmp["vo_vs_gt_common"]["rmse"] < 1e-6
    assert cmp["common_frames"] == cmp["colmap_registered"]
    assert cmp["vo_vs_colmap"]["rmse_relative"] < MAX_REL_ATE
    # VO vs COLMAP-in-metres measures COLMAP's error against GT (VO == GT up to Sim3): same order
    g = cmp["colmap_vs_gt"]["rmse"]
    assert 0.5 * g < cmp["vo_vs_colmap_metric"]["rmse"] < 2.0 * g


def test_outputs_written_and_consistent(synth_run):
    run_dir, seq = synth_run["run_dir"], synth_run["seq"]
    t, T = read_tum(run_dir / "colmap_trajectory_tum.txt")
    assert len(t) == synth_run["report"]["colmap"]["registered"]
    model = read_colmap_poses(run_dir / "colmap_sfm")
    assert len(model) == len(t)
    # the model's image names are the frame numbers; their poses are the trajectory file's
    idx = np.rint(t * FPS).astype(int)
    assert np.allclose(t, seq.timestamps[idx], atol=1e-6)
    T_model = np.stack([model[f"{i:06d}.png"] for i in idx])
    assert np.allclose(T_model, T, atol=1e-5)
    assert set(synth_run["report"]["outputs"]) == {"colmap_sfm", "colmap_trajectory_tum.txt", "colmap_check.json"}
    assert not list(run_dir.glob(".*tmp*"))  # no temporary leftovers


def test_compare_trajectories_recovers_known_sim3():
    rng = np.random.default_rng(3)
    from scipy.spatial.transform import Rotation

    n = 40
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = np.cumsum(rng.normal(size=(n, 3)) * 0.1, axis=0)
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.3).as_matrix()
    t = np.arange(n) / 10.0
    S = _random_sim3(rng, 2.5)
    colmap = _sim3_poses(S, T)
    keep = np.ones(n, bool)
    keep[[3, 7, 20]] = False  # frames COLMAP did not register
    r = compare_trajectories(t, T, t[keep], colmap[keep], n_frames=n)
    assert r["common_frames"] == keep.sum() and r["registered_fraction"] == pytest.approx(keep.mean())
    v = r["vo_vs_colmap"]
    assert v["rmse"] < 1e-9 and v["scale"] == pytest.approx(2.5, rel=1e-9)
    assert np.allclose(v["alignment"], S, atol=1e-8)
    # a perturbed copy: the ATE is the perturbation's RMS (Sim3 fitted to zero-mean noise barely moves)
    noisy = colmap.copy()
    noise = rng.normal(size=(n, 3)) * 0.01
    noisy[:, :3, 3] += noise
    r = compare_trajectories(t, T, t, noisy, gt=(t, T))
    assert r["vo_vs_colmap"]["rmse"] == pytest.approx(np.sqrt((noise ** 2).sum(1).mean()), rel=0.15)
    assert r["vo_vs_gt"]["rmse"] < 1e-9
    assert r["colmap_vs_gt"]["rmse"] == pytest.approx(r["vo_vs_colmap"]["rmse"] / 2.5, rel=0.15)
    assert r["vo_vs_colmap_metric"]["rmse"] == pytest.approx(r["colmap_vs_gt"]["rmse"], rel=0.15)


def test_open_run_frames_selection(synth_run, tmp_path):
    seq = synth_run["seq"]
    src, _ = open_run_frames(synth_run["run_dir"], stride=2, max_frames=5)
    assert list(src.source_indices) == [0, 2, 4, 6, 8]
    assert src.image_size == (W, H) and np.allclose(src.intrinsics, seq.intrinsics)
    # a run made with stride 3: colmap-check --stride 2 takes every 6th raw frame
    run3 = _write_run(tmp_path / "run3", synth_run["seq_dir"], seq.timestamps[::3], seq.T_wc[::3], seq.intrinsics, stride=3)
    src, _ = open_run_frames(run3, stride=2)
    assert list(src.source_indices) == list(range(0, FRAMES, 6))
    assert np.array_equal(src[1].image, seq.images[6])


def test_too_few_registered_is_reported_not_raised(tmp_path):
    """Blank frames: no features, nothing registered; an honest result and exit code 1."""
    from stvo.data import Frame

    K = np.array([192.0, 192.0, 159.5, 119.5])
    frames = [Frame(timestamp=i / 10, image=np.full((H, W, 3), 128, np.uint8), intrinsics=K, index=i, source_index=i)
              for i in range(4)]
    sfm = run_sfm(frames, ColmapSfmConfig(max_num_features=TEST_FEATURES), progress=False)
    assert sfm.n_frames == 4 and sfm.n_registered < MIN_REGISTERED and not sfm.ok
    assert np.isnan(sfm.T_wc).all()

    import cv2

    folder = tmp_path / "blank"
    folder.mkdir()
    for f in frames:
        cv2.imwrite(str(folder / f"{f.index:04d}.png"), f.image)
    out = tmp_path / "out"
    rc = main(["colmap-check", "--input", str(folder), "--intrinsics", "192,192,159.5,119.5", "--out", str(out), "--quiet"])
    assert rc == 1
    rep = json.loads((out / "colmap_check.json").read_text())
    assert rep["status"] == "too_few_registered" and "registered only 0 of 4" in rep["message"]
    assert rep["comparison"] is None


@pytest.mark.parametrize("argv, text", [
    ([], "RUN_DIR"),
    (["{tmp}/missing"], "not found"),
    (["{tmp}"], "run.json is missing"),
    (["--input", "{tmp}/missing", "--out", "{tmp}/o"], "not found"),
    (["--input", "{tmp}"], "needs --out"),
    (["{tmp}", "--stride", "0"], "--stride"),
    (["--input", "{frames}", "--intrinsics", "1,2", "--out", "{tmp}/o"], "--intrinsics"),
])
def test_cli_errors_exit_2_with_one_line(tmp_path, capsys, argv, text):
    import cv2

    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "0000.png"), np.zeros((64, 64, 3), np.uint8))
    argv = [a.format(tmp=tmp_path, frames=frames) for a in argv]
    assert main(["colmap-check", *argv, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and text in err and "Traceback" not in err


def test_fewer_than_3_frames_is_input_error(synth_run, capsys):
    assert main(["colmap-check", str(synth_run["run_dir"]), "--max-frames", "2", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "at least 3" in err
    with pytest.raises(InputError, match="at least 3"):
        run_sfm(list(open_run_frames(synth_run["run_dir"], max_frames=2)[0]), progress=False)


def test_run_given_intrinsics_on_the_command_line(synth_run, tmp_path):
    """run.json records the working intrinsics but not --intrinsics: an image folder without calib
    still opens, and COLMAP gets the run's working camera."""
    import shutil

    seq = synth_run["seq"]
    folder = tmp_path / "frames"
    folder.mkdir()
    for p in sorted((synth_run["seq_dir"] / "image_left").glob("*.png"))[:6]:
        shutil.copy(p, folder / p.name)
    run = _write_run(tmp_path / "run", folder, seq.timestamps[:6], seq.T_wc[:6], seq.intrinsics)
    src, _ = open_run_frames(run)
    frames = list(src)
    assert np.array_equal(src.intrinsics, seq.intrinsics)
    assert len(frames) == 6 and all(np.array_equal(f.intrinsics, seq.intrinsics) for f in frames)
    assert np.array_equal(frames[2].image, seq.images[2])
    # a wrong recorded size is caught instead of silently running COLMAP on other frames
    info = json.loads((run / "run.json").read_text())
    info["inputs"]["working_size"] = [W // 2, H // 2]
    (run / "run.json").write_text(json.dumps(info))
    with pytest.raises(InputError, match="worked at"):
        open_run_frames(run)
