"""The project's trained checkpoint (checkpoints/stvo.pth) and its record (checkpoints/stvo.json)."""
from __future__ import annotations

import os

import numpy as np
import torch

from stvo.data.synthetic import render_sequence, write_tartanair
from stvo.net.checkpoint import load_checkpoint
from stvo.net.checkpoint_record import read_checkpoint_record
from stvo.net.stvonet import STVONet
from stvo.train.clips import make_clip, step_rng
from stvo.train.config import DataConfig
from stvo.train.scenes import load_scene
from stvo.train.synthetic_scenes import scene_config
from stvo.train.validate import VAL_SEED_KEY, clip_metrics
from stvo.vo.config import DEFAULT_STVO_CHECKPOINT

MAX_MB = 20  # issue 11: weights only, at most 20 MB


def test_the_checkpoint_and_its_record_are_shipped():
    path = DEFAULT_STVO_CHECKPOINT
    assert os.path.getsize(path) <= MAX_MB * 2 ** 20
    rec = read_checkpoint_record(path)
    assert rec is not None and rec["steps"] >= 10_000  # base steps + fine-tuning steps
    assert rec["network"]["tpm"] and rec["network"]["sam"]
    sel = rec["auto_select"]
    assert sel["stvo_ate_m"] > 0 and sel["dis_ate_m"] > 0
    net, report = load_checkpoint(path)
    assert isinstance(net, STVONet) and net.config.tpm and net.config.sam
    assert not report.missing and not report.unexpected


def test_the_shipped_weights_are_trained(tmp_path):
    """On a held-out synthetic clip (the trainer's validation split, never trained on), the shipped
    network's flow error is a fraction of a randomly initialised network's and of not moving."""
    scene_dir = write_tartanair(render_sequence(scene_config(0, "val", 0, frames=24, height=120, width=160)),
                                tmp_path / "val0")
    scene = load_scene(scene_dir, cache_dir=tmp_path / "cache")
    cfg = DataConfig(image_size=[96, 128], clip_frames=5, max_edges=14)
    clip = make_clip([scene], step_rng(VAL_SEED_KEY, 0, 0, 0), cfg, augment=False)
    net, _ = load_checkpoint(DEFAULT_STVO_CHECKPOINT)
    net.eval()
    torch.manual_seed(0)
    random_net = STVONet(net.config).eval()
    trained = clip_metrics(net, clip, iters=8)
    untrained = clip_metrics(random_net, clip, iters=8)
    assert np.isfinite(trained["flow_epe"])
    assert trained["flow_epe"] < 0.5 * trained["flow_epe_init"], trained
    assert trained["flow_epe"] < 0.5 * untrained["flow_epe"], (trained, untrained)
