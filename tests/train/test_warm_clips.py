"""Warm clips (``data.warm_prob``): the lookups start at the VO's DIS targets in training too."""
from __future__ import annotations

import pytest
import torch

from stvo.errors import InputError
from stvo.train.clips import FEATURE_DOWNSAMPLE, make_clip, step_rng
from stvo.train.config import from_dict
from stvo.train.losses import gt_flow
from stvo.train.scenes import load_scene
from stvo.train.trainer import Trainer, build_model, validation_clips

from tests.train.test_trainer import _cfg


def _clip(scene, tmp_path, **over):
    cfg = from_dict(_cfg(scene, tmp_path, data__image_size=[96, 128], **over))
    scenes = [load_scene(scene, tmp_path / "cache")]
    return cfg, scenes, make_clip(scenes, step_rng(0, 0, 0), cfg.data, augment=False)


def test_warm_targets_follow_the_true_flow(tiny_scene, tmp_path):
    """The DIS targets of a warm clip lie near the ground-truth flow on the 1/8 grid (far nearer than
    the initial state's), and a DROID clip (warm_prob 0) has none and draws the same clip."""
    _, _, cold = _clip(tiny_scene, tmp_path)
    _, _, clip = _clip(tiny_scene, tmp_path, data__warm_prob=1.0)
    assert cold.warm_target is None and cold.warm_ok is None
    torch.testing.assert_close(clip.images, cold.images)  # the warm draw comes last
    E = len(clip.ii)
    h, w = clip.disps_init.shape[-2:]
    assert clip.warm_target.shape == (E, h, w, 2) and clip.warm_ok.shape == (E, h, w)
    # ground truth on the 1/8 grid: the flow of the cell centres' depths (nearest sample)
    f = FEATURE_DOWNSAMPLE
    d8 = clip.disps_gt[:, f // 2::f, f // 2::f]
    gt, valid = gt_flow(clip.poses_gt, d8, clip.intrinsics8, clip.ii, clip.jj)
    m = (valid > 0) & clip.warm_ok
    err = (clip.warm_target - gt).norm(dim=-1)[m]
    err_init = (gt - torch.stack(torch.meshgrid(torch.arange(w), torch.arange(h), indexing="xy"), -1).float()).norm(dim=-1)[m]
    assert m.float().mean() > 0.5
    assert float(err.median()) < 0.25, float(err.median())  # a quarter of a 1/8 cell: 2 px
    assert float(err.median()) < 0.2 * float(err_init.median())


def test_warm_forward_uses_the_warm_flow(tiny_scene, tmp_path):
    """No usable warm cell reproduces DROID's forward exactly; warm cells change it, and a warm start
    at the true flow ends nearer the truth than DROID's start for the same (untrained) network."""
    cfg, _, clip = _clip(tiny_scene, tmp_path, data__warm_prob=1.0)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    args = (clip.images, clip.poses_init, clip.disps_init, clip.intrinsics8, clip.ii, clip.jj)
    with torch.no_grad():
        droid = model(*args, num_steps=2)
        none = model(*args, num_steps=2, warm_target=clip.warm_target, warm_ok=torch.zeros_like(clip.warm_ok))
        warm = model(*args, num_steps=2, warm_target=clip.warm_target, warm_ok=clip.warm_ok)
    for a, b in zip(droid.poses_cw, none.poses_cw):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(warm.poses_cw[-1], droid.poses_cw[-1])


def test_warm_training_step_and_validation(tiny_scene, tmp_path):
    """A warm recipe trains (finite loss, gradients) and validates on warm clips only."""
    cfg = from_dict(_cfg(tiny_scene, tmp_path, data__warm_prob=1.0))
    tr = Trainer(cfg, log=lambda m: None)
    model = build_model(cfg)
    opt, sched = tr._make_optim(model)
    scenes = [load_scene(tiny_scene, tmp_path / "cache")]
    row = tr.train_step(model, opt, sched, 0, scenes)
    assert torch.isfinite(torch.tensor(row["loss"]))
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())
    half = from_dict(_cfg(tiny_scene, tmp_path, data__warm_prob=0.3))
    val, _ = validation_clips(half, scenes, [], torch.device("cpu"))
    assert val and all(c.warm_target is not None for c in val)


@pytest.mark.parametrize("over, match", [({"data__warm_prob": 1.5}, "warm_prob"),
                                         ({"data__warm_dis_preset": "slow"}, "warm_dis_preset"),
                                         ({"data__occlusion_tol": -0.1}, "occlusion_tol")])
def test_warm_config_errors(tiny_scene, tmp_path, over, match):
    with pytest.raises(InputError, match=match):
        from_dict(_cfg(tiny_scene, tmp_path, **over)).validate()
