"""Monocular depth prior: robust scale / shift fit and the fill of low-confidence pixels."""
from __future__ import annotations

import numpy as np
import pytest

from stvo.errors import InputError
from stvo_map.fusion.depth_prior import DepthPriorConfig, fill_depth, fit_scale_shift

FIT_TOL = 0.02  # issue 17: scale and shift within 2 %


def _scene(rng, h=120, w=160):
    """A depth map (metres) with a slanted plane and a box: 1.5 .. 9 m."""
    yy, xx = np.mgrid[0:h, 0:w]
    z = 1.5 + 6.0 * yy / h + 1.5 * xx / w
    z[30:60, 40:90] = 2.0
    return z


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_recovers_scale_and_shift_with_20_percent_outliers(seed):
    rng = np.random.default_rng(seed)
    z = _scene(rng).ravel()
    a, b = 3.7, -0.45  # prior = a / z + b (relative inverse depth of a monocular network)
    prior = a / z + b
    prior = prior + rng.normal(0.0, 0.01 * prior.std(), prior.shape)  # 1 % noise
    out = rng.random(prior.size) < 0.20
    prior[out] = rng.uniform(prior.min(), prior.max() * 2.0, out.sum())  # 20 % gross outliers
    fit = fit_scale_shift(prior, 1.0 / z)
    true_scale, true_shift = 1.0 / a, -b / a  # 1/z = (prior - b) / a
    assert abs(fit.scale / true_scale - 1.0) < FIT_TOL
    assert abs(fit.shift / true_shift - 1.0) < FIT_TOL
    assert 0.7 < fit.inliers < 0.9  # the outliers are recognised as such
    # ordinary least squares on the same data is far off (the test is not trivially passable)
    s_ls, t_ls = np.polyfit(prior, 1.0 / z, 1)
    assert abs(s_ls / true_scale - 1.0) > 5 * FIT_TOL


def test_fit_outliers_in_the_multiview_depth():
    rng = np.random.default_rng(3)
    z = _scene(rng).ravel()
    prior = 2.0 / z + 0.3
    target = 1.0 / z
    bad = rng.random(z.size) < 0.2
    target = target.copy()
    target[bad] *= rng.uniform(0.3, 3.0, bad.sum())  # wrong BA depths
    fit = fit_scale_shift(prior, target)
    assert abs(fit.scale / 0.5 - 1.0) < FIT_TOL
    assert abs(fit.shift / -0.15 - 1.0) < FIT_TOL


def test_fill_keeps_confident_depth_and_fills_the_rest():
    rng = np.random.default_rng(4)
    z = _scene(rng)
    prior = 5.0 / z + 1.0  # exact affine prior
    conf = np.ones_like(z)
    conf[:, 100:] = 0.1  # right part: low confidence (e.g. textureless wall)
    depth = z.copy()
    depth[:, 100:] *= 1.7  # ... with wrong depth there
    depth[:10] = 0.0  # top rows: no depth at all
    res = fill_depth(depth, conf, prior, DepthPriorConfig())
    keep = (conf >= 0.5) & (depth > 0)
    np.testing.assert_array_equal(res.depth[keep], depth[keep])  # confident depth untouched
    assert res.from_prior.sum() == (~keep).sum()
    np.testing.assert_allclose(res.depth[~keep], z[~keep], rtol=1e-9)  # filled with the true depth
    assert res.valid.all()
    assert abs(res.fit.scale - 0.2) < 1e-9 and abs(res.fit.shift + 0.2) < 1e-9


def test_fill_needs_enough_confident_pixels_and_never_negative():
    z = _scene(None)
    prior = 1.0 / z
    conf = np.zeros_like(z)
    conf[0, :10] = 1.0  # 10 confident pixels < min_fit_pixels
    res = fill_depth(z, conf, prior)
    assert res.fit is None and res.from_prior.sum() == 0 and res.valid.all()
    np.testing.assert_array_equal(res.depth, z)  # the depth as it was
    # a prior that maps to negative inverse depth somewhere: those pixels keep their own depth,
    # or stay unknown when they had none
    conf = np.ones_like(z)
    conf[:, :20] = 0.0
    depth = z * 1.3
    depth[:3] = 0.0
    prior2 = 1.0 / z
    prior2[:, :5] = -10.0
    res = fill_depth(depth, conf, prior2)
    assert not res.from_prior[:, :5].any() and res.from_prior[:, 5:20].all()
    np.testing.assert_array_equal(res.depth[3:, :5], depth[3:, :5])
    assert not res.valid[:3, :5].any()
    assert res.valid[:, 5:].all() and (res.depth[res.valid] > 0).all()


def test_fill_rejects_mismatched_shapes():
    with pytest.raises(InputError):
        fill_depth(np.ones((4, 5)), np.ones((4, 5)), np.ones((5, 4)))


# ----------------------------------------------------------------------------------------------
# in fuse
# ----------------------------------------------------------------------------------------------
def stand_in_prior(depths: np.ndarray, rng, noise: float = 0.01) -> np.ndarray:
    """A monocular network's output stand-in: per keyframe ``a / z + b`` (random affine) + noise."""
    K = len(depths)
    a = rng.uniform(0.5, 5.0, (K, 1, 1))
    b = rng.uniform(-0.3, 0.3, (K, 1, 1))
    inv = np.where(depths > 0, 1.0 / np.maximum(depths, 1e-6), 0.0)
    p = a * inv + b
    return p + rng.normal(0.0, noise, p.shape) * p.std(axis=(1, 2), keepdims=True)


def _low_confidence_right(kfs, frac=0.4):
    from dataclasses import replace

    conf = kfs.confidence.copy()
    W = conf.shape[2]
    conf[:, :, int(W * (1 - frac)):] = 0.0  # e.g. a textureless wall: no multi-view depth
    return replace(kfs, confidence=conf)


def test_fuse_with_stand_in_prior_completes_the_map(synth_scene):
    from stvo_map.fusion.tsdf import FusionConfig, fuse_keyframes
    from stvo.geom.mesh_types import Mesh
    from stvo_map.quality.map_metrics import evaluate_map

    kfs = _low_confidence_right(synth_scene.kfs)
    prior = stand_in_prior(synth_scene.depths, np.random.default_rng(0))
    cfg = FusionConfig(progress=False)
    base = fuse_keyframes(kfs, cfg)
    withp = fuse_keyframes(kfs, cfg, prior_inv_depth=prior)
    gt = Mesh(synth_scene.seq.mesh_vertices, synth_scene.seq.mesh_faces)
    m0 = evaluate_map(base.mesh, reference_mesh=gt, threshold=0.05, n_samples=20_000)
    m1 = evaluate_map(withp.mesh, reference_mesh=gt, threshold=0.05, n_samples=20_000)
    dp = withp.stats["depth_prior"]
    assert all(f is not None for f in dp["fits"]) and len(dp["fits"]) == len(kfs)
    assert dp["pixels_fused_from_prior"] > 0.5 * dp["pixels_from_prior"] > 0
    assert withp.stats["pixels_fused"] > 1.3 * base.stats["pixels_fused"]
    # the same voxel size / depth cut (from the keyframes' own depth), more surface, still accurate
    assert withp.voxel_size == base.voxel_size and withp.depth_max == base.depth_max
    assert m1.recall > m0.recall + 0.05
    assert m1.precision > 0.95
    print(f"recall {m0.recall:.3f} -> {m1.recall:.3f}, precision {m0.precision:.3f} -> {m1.precision:.3f}")


def test_consistency_filter_still_applies_to_prior_pixels(synth_scene):
    """A prior that is wrong (not affine in the true inverse depth) where it fills is rejected by
    the multi-view filter, as wrong multi-view depth would be."""
    from stvo_map.fusion.tsdf import FusionConfig, fuse_keyframes

    kfs = _low_confidence_right(synth_scene.kfs)
    rng = np.random.default_rng(1)
    prior = stand_in_prior(synth_scene.depths, rng)
    W = prior.shape[2]
    right = slice(int(W * 0.6), None)
    prior[:, :, right] = rng.uniform(prior.min(), prior.max(), prior[:, :, right].shape)  # noise where it fills
    withp = fuse_keyframes(kfs, FusionConfig(progress=False), prior_inv_depth=prior)
    dp = withp.stats["depth_prior"]
    assert dp["pixels_from_prior"] > 0
    assert dp["pixels_fused_from_prior"] < 0.2 * dp["pixels_from_prior"]


def _dav2_file(tmp_path, encoder="vits"):
    import torch

    from stvo.net.depth_anything import DepthAnythingV2

    torch.manual_seed(0)  # random weights in the official layout: the wiring is under test
    path = tmp_path / f"depth_anything_v2_{encoder}.pth"
    torch.save(DepthAnythingV2(encoder).state_dict(), path)
    return path


def test_fuse_cli_depth_prior(tmp_path, synth_scene, capsys):
    import json
    import re

    import torch

    from stvo_map.cli import main

    torch.set_num_threads(1)
    k = 6
    kfs = _low_confidence_right(synth_scene.kfs).select(np.arange(k))
    run = tmp_path / "run"
    kfs.save(run / "keyframes.npz")
    weights = _dav2_file(tmp_path)
    rc = main(["fuse", str(run), "--formats", "ply", "--no-progress", "--depth-prior", "dav2",
               "--depth-weights", str(weights), "--depth-input-size", "70", "--device", "cpu"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "depth prior:" in out
    summary = json.loads((run / "map" / "map.json").read_text())
    assert summary["depth_prior"] == {"model": "depth_anything_v2", "encoder": "vits", "input_size": 70,
                                      "device": "cpu"}
    assert len(summary["stats"]["depth_prior"]["fits"]) == k
    # bad inputs: one line, exit 2, naming the file expected
    with open(tmp_path / "notes.pth", "w") as f:
        f.write("hello")
    cases = [
        (["--depth-prior", "dav2"], "needs --depth-weights.*depth_anything_v2_vits.pth"),
        (["--depth-prior", "dav2", "--depth-weights", str(tmp_path / "missing.pth")], "not found.*depth_anything_v2_vits"),
        (["--depth-prior", "dav2", "--depth-weights", str(tmp_path / "notes.pth")], "not a PyTorch state dict"),
        (["--depth-prior", "dav2", "--depth-weights", str(weights), "--depth-encoder", "vitb"],
         "ViT-S.*depth_anything_v2_vitb.pth"),
        (["--depth-weights", str(weights)], "needs --depth-prior dav2"),
    ]
    for extra, pattern in cases:
        rc = main(["fuse", str(run), "--out", str(tmp_path / "bad"), "--no-progress", *extra])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and re.search(pattern, err), (extra, err)
    assert not (tmp_path / "bad").exists()


def test_all_depth_prior_is_the_maps(tmp_path, capsys):
    """`all --depth-prior` (the option group of fuse): the map's prior, and the SAM's only with the
    stvo matcher: a sparse run keeps the VO without it (run.json) and fuses with it (map.json);
    `run` alone with the same options refuses a prior its frontend cannot use."""
    import json

    import torch

    from stvo_map.cli import main

    torch.set_num_threads(1)
    seq, out = tmp_path / "seq", tmp_path / "all"
    assert main(["synth", "--out", str(seq), "--frames", "40", "--width", "160", "--height", "120"]) == 0
    prior = ["--depth-prior", "dav2", "--depth-weights", str(_dav2_file(tmp_path)), "--depth-input-size", "70"]
    vo = ["--frontend", "sparse", "--device", "cpu", "--quiet"]
    assert main(["all", str(seq), "--out", str(out), *vo, "--depth", "ba", "--formats", "ply", *prior]) == 0
    assert json.loads((out / "run.json").read_text())["depth_prior"] is None
    summary = json.loads((out / "map" / "map.json").read_text())
    assert summary["depth_prior"] == {"model": "depth_anything_v2", "encoder": "vits", "input_size": 70,
                                      "device": "cpu"}
    assert len(summary["stats"]["depth_prior"]["fits"]) == summary["keyframes"]
    capsys.readouterr()
    assert main(["run", str(seq), "--out", str(tmp_path / "run"), *vo, *prior]) == 2
    assert "SAM's depth" in capsys.readouterr().err
