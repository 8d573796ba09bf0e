"""Real training sequences: the split (no validation frame trains), depth re-sampling, poses-only scale."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from stvo.errors import InputError
from stvo.geom import lie
from stvo.train.clips import make_clip, step_rng
from stvo.train.config import DataConfig, from_dict
from stvo.train.real_scenes import (colour_depth_from_depth_camera, ground_plane_depth, load_real_scene,
                                    parse_entries, val_frames)
from stvo.train.scenes import Scene

REPO = Path(__file__).resolve().parents[2]
REAL_CONFIG = REPO / "configs" / "train" / "real.yaml"
RECORD = REPO / "checkpoints" / "stvo.json"


def _real_entries():
    raw = yaml.safe_load(REAL_CONFIG.read_text())["data"]
    return parse_entries(raw["real"], raw.get("real_root", "../shared/data"))


def test_overlapping_ranges_and_repeated_sequences_are_rejected(tmp_path):
    with pytest.raises(InputError, match="overlap"):
        parse_entries([{"name": "a", "kind": "tartanair", "path": "x", "train": [0, 60], "val": [50, 100]}], str(tmp_path))
    with pytest.raises(InputError, match="same sequence"):
        parse_entries([{"name": "a", "kind": "kitti", "path": "k/07", "train": [0, 10]},
                       {"name": "b", "kind": "kitti", "path": "k/07", "val": [10, 20]}], str(tmp_path))
    with pytest.raises(InputError, match="kind"):
        parse_entries([{"name": "a", "kind": "video", "path": "x", "train": [0, 10]}], str(tmp_path))


def test_shipped_record_trains_no_validation_frame():
    """checkpoints/stvo.json lists its training frames; none is a validation frame of the real split."""
    record = json.loads(RECORD.read_text())
    assert "training_frames" in record, "checkpoints/stvo.json must list the real frames it trained on"
    val = val_frames(_real_entries())
    assert val, "the real split names validation frames"
    for name, frames in record["training_frames"].items():
        leaked = set(int(f) for f in frames) & set(val.get(name, []))
        assert not leaked, f"{name}: validation frames {sorted(leaked)[:5]} are among the training frames"


def test_real_config_holds_out_each_evaluation_sequence():
    entries = {e.name: e for e in _real_entries()}
    assert entries["tartanair_p000"].val == (60, 100) and entries["tartanair_p000"].train == (0, 60)
    assert entries["kitti_06"].train is None and entries["kitti_06"].val is not None
    assert entries["7scenes_seq00"].val[0] >= entries["7scenes_seq00"].train[1]


def test_colour_depth_resampling_moves_an_edge_by_the_focal_ratio():
    """A depth step at depth-camera column 400 lands at cx + (400 - cx) * f_colour / f_depth in colour."""
    h, w, cx, cy = 48, 640, 320.0, 24.0
    d = np.full((h, w), 2.0, np.float32)
    d[:, 400:] = 3.0
    out = colour_depth_from_depth_camera(d, cx, cy, 525.0, 585.0)
    edge = cx + (400 - cx) * 525.0 / 585.0  # 391.8
    row = out[h // 2]
    assert row[int(np.floor(edge)) - 1] == 2.0 and row[int(np.ceil(edge)) + 1] == 3.0
    # the colour camera sees wider: its outermost columns look past the depth image
    assert row[0] == 0.0 and row[-1] == 0.0 and (row[40:600] > 0).all()


def test_ground_plane_depth_lies_on_the_road():
    K = np.array([707.0, 707.0, 600.0, 183.0])
    z = ground_plane_depth(K, 370, 1226, height_m=1.65)
    v = np.arange(370)
    ok = z[:, 0] > 0
    assert not ok[:184].any() and ok[190:].all()
    y = (v[ok] - K[3]) * z[ok, 0] / K[1]  # back-projected height below the camera (y down)
    np.testing.assert_allclose(y, 1.65, rtol=1e-5)


def test_poses_only_scene_is_scaled_by_its_nominal_inverse_depth():
    n, h, w = 6, 64, 64
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = np.arange(n) * 1.0  # 1 m forward per frame
    graph = np.full((n, n), 0.05, np.float32)
    np.fill_diagonal(graph, 0.0)
    mk = lambda sd: Scene("k", np.zeros((n, h, w, 3), np.uint8), np.zeros((n, h, w), np.float32), T,
                          np.array([50.0, 50.0, 31.5, 31.5]), graph, frame_ids=np.arange(n), scale_disp=sd)
    cfg = DataConfig(image_size=[64, 64], clip_frames=3, flow_min=0.0, flow_max=1.0)
    a = make_clip([mk(0.0)], step_rng(0, 0, 0), cfg, augment=False)
    b = make_clip([mk(0.25)], step_rng(0, 0, 0), cfg, augment=False)
    assert a.frames == b.frames and float(a.disps_gt.abs().sum()) == 0.0
    torch.testing.assert_close(b.poses_gt[:, :3], 0.25 * a.poses_gt[:, :3])
    assert float(lie.to_matrix(a.poses_gt)[1:, 2, 3].abs().min()) >= 1.0 - 1e-5


def test_real_scenes_hold_only_their_split_frames(shared_data, tmp_path):
    e = {x.name: x for x in parse_entries(yaml.safe_load(REAL_CONFIG.read_text())["data"]["real"], str(shared_data))}
    tr = load_real_scene(e["tartanair_p000"], "train", (96, 128), tmp_path)
    va = load_real_scene(e["tartanair_p000"], "val", (96, 128), tmp_path)
    assert tr.frame_ids.tolist() == list(range(0, 60)) and va.frame_ids.tolist() == list(range(60, 100))
    assert (tr.depths > 0).all() and tr.graph.shape == (60, 60)
    s7 = load_real_scene(e["7scenes_seq00"], "train", (120, 160), tmp_path)
    assert (s7.frame_ids % 5 == 0).all() and s7.frame_ids.max() < 240  # the frames with depth, before the held-out part
    assert s7.images.shape[1:3] == (240, 320) and s7.intrinsics[0] == pytest.approx(525.0 / 2)
    v7 = load_real_scene(e["7scenes_seq00"], "val", (120, 160), tmp_path)
    assert v7.frame_ids.tolist() == list(range(240, 400, 5))  # validation clips: the held-out frames with depth
    frac = (s7.depths > 0).mean()
    assert 0.5 < frac < 0.95 and not (s7.depths[:, :, 0] > 0).any()  # colour camera wider than the depth camera


def test_trainer_records_training_frames_outside_validation(shared_data, tmp_path):
    from stvo.net.checkpoint import read_checkpoint_extra
    from stvo.train.trainer import Trainer

    real = [{"name": "p000", "kind": "tartanair", "path": "tartanair/P000_320x240", "train": [0, 20], "val": [20, 40]}]
    cfg = from_dict({
        "data": {"synthetic_scenes": 0, "val_scenes": 0, "cache_dir": str(tmp_path / "cache"), "image_size": [64, 64],
                 "clip_frames": 3, "max_edges": 4, "real_root": str(shared_data), "real": real, "real_val_clips": 1,
                 "real_share": 1.0},
        "model": {"iters": 1, "freeze": ["fnet"]},
        "optim": {"steps": 2},
        "run": {"out": str(tmp_path / "run"), "val_every": 2, "progress": False, "tensorboard": False},
    })
    summary = Trainer(cfg, log=lambda m: None).run()
    assert summary["training_frames"] == {"p000": list(range(20))}
    assert np.isfinite(summary["val"]["real_flow_epe"]) and summary["val"]["real_clips"] == 1
    extra = read_checkpoint_extra(tmp_path / "run" / "checkpoints" / "weights.pth")
    assert extra["train"]["training_frames"] == {"p000": list(range(20))}
    # the frozen feature encoder did not move
    from stvo.net.checkpoint import load_checkpoint
    from stvo.train.trainer import build_model
    net = build_model(cfg)
    load_checkpoint(tmp_path / "run" / "checkpoints" / "weights.pth", model=net)
    torch.manual_seed(cfg.data.seed)  # the trainer's initialisation
    ref = build_model(cfg)
    for (k, a), (_, b) in zip(net.fnet.state_dict().items(), ref.fnet.state_dict().items()):
        torch.testing.assert_close(a, b, msg=k)


def test_missing_real_data_is_a_clear_error(tmp_path):
    from stvo.train.trainer import Trainer

    cfg = from_dict({"data": {"synthetic_scenes": 0, "val_scenes": 0, "cache_dir": str(tmp_path / "c"),
                              "real_root": str(tmp_path / "nowhere"),
                              "real": [{"name": "p", "kind": "tartanair", "path": "P000", "train": [0, 5]}]},
                     "run": {"out": str(tmp_path / "run"), "progress": False, "tensorboard": False}})
    with pytest.raises(InputError, match="not found at .*data.real_root"):
        Trainer(cfg, log=lambda m: None).run()
