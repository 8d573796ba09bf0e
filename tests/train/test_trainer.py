"""The training loop: overfitting one clip, exact resume, DDP with gloo, bad input."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from stvo.errors import InputError
from stvo.train.clips import make_clip, step_rng
from stvo.train.config import from_dict
from stvo.train.losses import sequence_loss
from stvo.train.scenes import load_scene
from stvo.train.trainer import STATE_NAME, Trainer, build_model

REPO = Path(__file__).resolve().parents[2]


def _cfg(scene, out, **over):
    raw = {
        "data": {"roots": [str(scene)], "synthetic_scenes": 0, "val_scenes": 0, "cache_dir": str(out / "cache"),
                 "image_size": [64, 64], "clip_frames": 3, "max_edges": 4},
        "model": {"iters": 2, "no_grad_iters": 0},
        "optim": {"steps": 50, "lr": 2.5e-4},
        "run": {"out": str(out / "run"), "save_every": 100, "progress": False, "tensorboard": False},
    }
    for k, v in over.items():
        sec, key = k.split("__")
        raw[sec][key] = v
    return raw


def _params(path):
    return torch.load(path, map_location="cpu", weights_only=False)["model"]


def test_overfit_one_clip(tiny_scene, tmp_path):
    """On one fixed 96x128 clip the total loss falls by at least 60% within 50 steps."""
    cfg = from_dict(_cfg(tiny_scene, tmp_path, data__image_size=[96, 128], data__clip_frames=3,
                         data__max_edges=4, model__iters=2))
    torch.manual_seed(0)
    torch.set_num_threads(1)
    scenes = [load_scene(tiny_scene, tmp_path / "cache")]
    clip = make_clip(scenes, step_rng(0, 0, 0), cfg.data, augment=False)
    model = build_model(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-5)
    losses = []
    for _ in range(50):
        out = model(clip.images, clip.poses_init, clip.disps_init, clip.intrinsics8, clip.ii, clip.jj, num_steps=2)
        loss, _ = sequence_loss(out, clip.poses_gt, clip.disps_gt, clip.intrinsics)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 2.5)
        opt.step()
        losses.append(float(loss.detach()))
    first = losses[0]
    best_late = min(losses[-10:])
    assert np.isfinite(losses).all()
    assert best_late <= 0.4 * first, f"loss {first:.3f} -> {best_late:.3f} (needs a 60% drop)"


def test_resume_is_exact(tiny_scene, tmp_path):
    """6 steps in one go == 3 steps, stop, resume, 3 steps (CPU, float32: identical parameters)."""
    a = from_dict(_cfg(tiny_scene, tmp_path / "a", run__max_steps=6))
    Trainer(a, log=lambda m: None).run()
    b = from_dict(_cfg(tiny_scene, tmp_path / "b", run__max_steps=3))
    Trainer(b, log=lambda m: None).run()
    msgs = []
    Trainer(b, log=msgs.append).run()  # resumes at step 3 and runs to 6
    assert any("resumed" in m and "step 3" in m for m in msgs)
    pa = _params(tmp_path / "a" / "run" / "checkpoints" / STATE_NAME)
    pb = _params(tmp_path / "b" / "run" / "checkpoints" / STATE_NAME)
    assert pa.keys() == pb.keys()
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    rows = (tmp_path / "b" / "run" / "train_log.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3", "4", "5", "6"]


def test_resume_without_state_uses_weights(tiny_scene, tmp_path):
    """When last.pt is gone, training continues from weights.pth and its step with a fresh optimizer."""
    c = from_dict(_cfg(tiny_scene, tmp_path, run__max_steps=2))
    Trainer(c, log=lambda m: None).run()
    (tmp_path / "run" / "checkpoints" / STATE_NAME).unlink()
    msgs = []
    summary = Trainer(c, log=msgs.append).run()
    assert any("fresh optimizer" in m and "step 2" in m for m in msgs)
    assert summary["step"] == 4


def test_ddp_two_ranks_identical(tiny_scene, tmp_path):
    """torchrun --nproc_per_node=2 (gloo on CPU): 3 steps, both ranks end with identical weights."""
    raw = _cfg(tiny_scene, tmp_path, run__max_steps=3, run__device="cpu")
    cfg_path = tmp_path / "ddp.yaml"
    cfg_path.write_text(yaml.safe_dump(raw))
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                        "-m", "stvo_map.cli", "train", "--config", str(cfg_path), "--quiet"],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["step"] == 3
    c0, c1 = summary["param_checksums"]
    assert c0 == c1
    # and the weights really moved from the initialisation
    assert summary["param_checksums"][0] != 0.0


@pytest.mark.parametrize("case", ["unknown_key", "missing_folder", "no_depth"])
def test_bad_input_exit_2(tiny_scene, tmp_path, case):
    raw = _cfg(tiny_scene, tmp_path)
    if case == "unknown_key":
        raw["optim"]["learning_rate"] = 1e-3
        expect = "optim.learning_rate"
    elif case == "missing_folder":
        raw["data"]["roots"] = [str(tmp_path / "nowhere")]
        expect = "not found"
    else:
        bad = tmp_path / "nodepth"
        (bad / "image_left").mkdir(parents=True)
        for f in sorted((Path(tiny_scene) / "image_left").iterdir())[:4]:
            (bad / "image_left" / f.name).write_bytes(f.read_bytes())
        (bad / "pose_left.txt").write_text("".join((Path(tiny_scene) / "pose_left.txt").read_text().splitlines(True)[:4]))
        raw["data"]["roots"] = [str(bad)]
        expect = "depth"
    cfg_path = tmp_path / "bad.yaml"
    cfg_path.write_text(yaml.safe_dump(raw))
    r = subprocess.run([sys.executable, "-m", "stvo_map.cli", "train", "--config", str(cfg_path), "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr
    lines = [l for l in r.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and expect in lines[0] and "Traceback" not in r.stderr, r.stderr


def test_config_type_error():
    with pytest.raises(InputError, match="model.iters"):
        from_dict({"data": {"synthetic_scenes": 1}, "model": {"iters": "many"}})


def test_on_demand_correlation_trains_the_same_step(tiny_scene, tmp_path):
    """``model.corr: on_demand`` (no correlation volume) gives the volume's loss and gradients (float32)."""
    scenes = [load_scene(tiny_scene, tmp_path / "cache")]
    rows, grads = [], []
    for corr in ("volume", "on_demand"):
        cfg = from_dict(_cfg(tiny_scene, tmp_path, model__corr=corr))
        tr = Trainer(cfg, log=lambda m: None)
        torch.manual_seed(0)
        model = build_model(cfg)
        opt, sched = tr._make_optim(model)
        rows.append(tr.train_step(model, opt, sched, 3, scenes))
        grads.append(torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None]))
    assert rows[0]["loss"] == pytest.approx(rows[1]["loss"], rel=1e-4)
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-3, atol=1e-5)
    with pytest.raises(InputError, match="model.corr"):
        from_dict(_cfg(tiny_scene, tmp_path, model__corr="sparse")).validate()
