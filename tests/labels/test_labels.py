"""Depth labels (stvo_map.labels) on a synthetic scene with known depth: kept labels are accurate,
the multi-view consistency filter is what removes the wrong ones; the label folder round trip."""
from __future__ import annotations

import json

import numpy as np
import pytest

from stvo.errors import InputError
from stvo.io.label_dir import read_labels
from stvo_map.labels import LabelOptions, make_labels
from stvo_map.labels.check import WRONG_REL_ERROR, depth_error
from stvo_map.labels.generate import label_depths, label_mvs_config
from stvo_map.mvs.config import MVSConfig

FRAMES, H, W = 24, 120, 160


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from stvo.data.synthetic import SynthConfig, render_sequence, write_tartanair

    seq = render_sequence(SynthConfig(frames=FRAMES, height=H, width=W, seed=0))
    folder = write_tartanair(seq, tmp_path_factory.mktemp("synth") / "scene")
    return seq, folder


def test_kept_labels_are_accurate_and_the_filter_removes_wrong_depths(synth):
    seq, _ = synth
    cfg = label_mvs_config(progress=False)
    cfg.device = "cpu"
    res = label_depths(seq.images, seq.T_wc, seq.intrinsics, stride=2, mvs=cfg)
    gt = seq.depths[res.index]
    err = depth_error(res.depth, gt)
    assert err["kept_fraction"] > 0.05, err
    assert err["median_rel_error"] < 0.03, err
    assert err["wrong_fraction"] < 0.05, err
    # the same sweeps with a consistency test that passes everything: the pixels the filter
    # removes are far more often wrong than the ones it keeps
    loose = MVSConfig(**{**cfg.__dict__, "geo_max_reproj_px": 1e9, "geo_max_rel_depth": 1e9})
    raw = label_depths(seq.images, seq.T_wc, seq.intrinsics, stride=2, mvs=loose).depth
    removed = (raw > 0) & (res.depth == 0) & (gt > 0)
    assert removed.sum() > 0.05 * (raw > 0).sum()
    rel_removed = np.abs(raw[removed] - gt[removed]) / gt[removed]
    wrong_removed = float((rel_removed > WRONG_REL_ERROR).mean())
    assert wrong_removed > 3 * err["wrong_fraction"], (wrong_removed, err)
    kept = res.depth > 0
    # the filter removes; what it keeps the loose run has too (but for a few flying-pixel decisions,
    # which look at the neighbours that survived)
    assert (raw[kept] > 0).mean() > 0.98


def test_label_folder_round_trip_and_record(synth, tmp_path):
    seq, folder = synth
    out = tmp_path / "labels"
    rec = make_labels(folder, out, LabelOptions(stride=3, progress=False))
    lab = read_labels(out)
    assert lab.frames.tolist() == list(range(FRAMES))
    assert rec["labelled"] == list(range(0, FRAMES, 3))
    assert lab.size == (H, W)  # 120x160 frames for a 120x160 crop: stored unscaled
    np.testing.assert_allclose(lab.T_wc, seq.T_wc, atol=1e-6)
    np.testing.assert_allclose(lab.intrinsics, seq.intrinsics, atol=1e-9)
    on = json.loads((out / "labels.json").read_text())
    assert on["pose_source"] == "gt" and on["mvs"]["geo_min_views"] == 2 and not on["mvs"]["fill"]
    # frames between strides have no label; labelled ones have the kept fraction the record says
    for f in range(FRAMES):
        d = lab.depths[f]
        if f % 3:
            assert not (d > 0).any()
        else:
            assert (d > 0).mean() == pytest.approx(rec["kept_fraction"][str(f)], abs=1e-5)
    # checked against the rendered depth (a TartanAir-layout folder)
    assert rec["check"]["median_rel_error"] < 0.03
    ok = (lab.depths > 0) & (seq.depths > 0)
    assert np.median(np.abs(lab.depths[ok] - seq.depths[ok]) / seq.depths[ok]) < 0.03
    assert lab.image_paths[0].endswith("000000_left.png")


def test_bad_input_is_an_input_error(synth, tmp_path):
    seq, folder = synth
    with pytest.raises(InputError, match="stride"):
        make_labels(folder, tmp_path / "x", LabelOptions(stride=0, progress=False))
    with pytest.raises(InputError, match="pose source"):
        make_labels(folder, tmp_path / "x", LabelOptions(pose_source="imu", progress=False))
    with pytest.raises(InputError, match="need at least"):
        label_depths(seq.images[:2], seq.T_wc[:2], seq.intrinsics, mvs=label_mvs_config(False))
    with pytest.raises(InputError, match="not a label folder"):
        read_labels(tmp_path)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="not a label folder"):
        make_labels(folder, tmp_path / "mine", LabelOptions(end=6, progress=False))
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"
    assert not (tmp_path / "x").exists()


def test_cli_writes_a_folder_and_reports_bad_input_in_one_line(synth, tmp_path, capsys):
    from stvo_map.cli import main

    _, folder = synth
    assert main(["labels", str(folder), "--out", str(tmp_path / "o"), "--stride", "4", "--end", "16", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "4 frames labelled (gt poses)" in err and "median relative error" in err
    assert read_labels(tmp_path / "o").frames.tolist() == list(range(16))
    assert main(["labels", str(folder), "--out", str(tmp_path / "p"), "--crop", "big"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--crop must be HxW" in err[0]
    assert main(["labels", str(folder), "--out", str(tmp_path / "p"), "--poses", "colmap", "--end", "2"]) == 2
    assert not (tmp_path / "p").exists()
