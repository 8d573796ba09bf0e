"""scripts/ablation.py: fine-tunes rows from one base and writes the table (tiny settings)."""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch
import yaml

from stvo.net.checkpoint import read_checkpoint_extra, load_checkpoint, save_checkpoint
from stvo.net.stvonet import STVOConfig, STVONet

REPO = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("ablation_script", REPO / "scripts" / "ablation.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["ablation_script"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_ablation_rows_start_from_the_base(tiny_scene, tmp_path):
    torch.manual_seed(3)
    base = STVONet(STVOConfig.droid_vo())
    save_checkpoint(tmp_path / "base.pth", base)
    raw = {"data": {"roots": [str(tiny_scene)], "synthetic_scenes": 0, "val_scenes": 0, "cache_dir": str(tmp_path / "c"),
                    "image_size": [64, 64], "clip_frames": 3, "max_edges": 4},
           "model": {"iters": 2},
           "run": {"save_every": 100, "progress": False, "tensorboard": False}}
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(raw))
    mod = _script()
    rc = mod.main(["--base", str(tmp_path / "base.pth"), "--config", str(tmp_path / "cfg.yaml"), "--steps", "1",
                   "--rows", "base,stvo,stvo_gt", "--out", str(tmp_path / "abl"), "--skip-vo", "--quiet"])
    assert rc == 0
    res = json.loads((tmp_path / "abl" / "ablation.json").read_text())
    assert [r["key"] for r in res["rows"]] == ["base", "stvo", "stvo_gt"] and all(r["steps"] == 1 for r in res["rows"])
    # the ground-truth-depth row trained with the SAM on external depth (the perfect-prior upper bound)
    gt_net, _ = load_checkpoint(tmp_path / "abl" / "stvo_gt" / "checkpoints" / "weights.pth")
    assert gt_net.config.sam and gt_net.config.sam_depth == "external"
    md = (tmp_path / "abl" / "ablation.md").read_text().splitlines()
    assert md[0].startswith("| Method |") and md[2].startswith("| DROID-VO") and md[3].startswith("| STVO |")
    # the STVO row was initialised from the base: its DROID parameters moved by one step only
    stvo, _ = load_checkpoint(tmp_path / "abl" / "stvo" / "checkpoints" / "weights.pth")
    assert stvo.config.tpm and stvo.config.sam
    b = base.state_dict()
    diffs = [float((stvo.state_dict()[k] - b[k]).abs().max()) for k in b if k in stvo.state_dict()]
    assert max(diffs) < 1e-2  # one AdamW step of lr <= 2.5e-4 ... moves a weight by at most ~lr per step
    # a re-run reuses finished rows (no training: same weights file)
    mtime = (tmp_path / "abl" / "stvo" / "checkpoints" / "weights.pth").stat().st_mtime_ns
    assert mod.main(["--base", str(tmp_path / "base.pth"), "--config", str(tmp_path / "cfg.yaml"), "--steps", "1",
                     "--rows", "stvo", "--out", str(tmp_path / "abl"), "--skip-vo", "--quiet"]) == 0
    assert (tmp_path / "abl" / "stvo" / "checkpoints" / "weights.pth").stat().st_mtime_ns == mtime


def test_real_table_lists_every_validation_sequence():
    mod = _script()
    vo = lambda a, b: {"p000": {"ate": a, "frames": 40, "posed": 40, "fps": 1.0, "peak_mb": 700.0},
                       "kitti_06": {"ate": b, "frames": 51, "posed": 50, "fps": 2.0, "peak_mb": 800.0}}
    rows = [{"label": "STVO", "val": {"flow_epe": 0.65, "real_flow_epe": 9.5}, "vo_real": vo(0.05, 0.61)},
            {"label": "classical dis matcher (reference, no training)", "val": None, "vo_real": vo(0.04, 0.56)}]
    md = mod.table(rows).splitlines()
    assert md[0].startswith("| Method |") and "p000 ATE (m)" in md[0] and "kitti_06 ATE (m)" in md[0]
    assert md[2] == "| STVO | 0.650 | 9.500 | 0.050 | 0.610 | 90/91 | 1.50 | 800 |"
    assert md[3].startswith("| classical dis matcher") and "| - | - | 0.040 | 0.560 |" in md[3]


def test_from_weights_rows_switch_modules_off(tiny_scene, tmp_path):
    """``--from-weights``: no fine-tuning; the +TPM / +SAM rows are the STVO weights with the other
    module left out, evaluated on the trainer's real validation clips."""
    torch.manual_seed(5)
    stvo = STVONet(STVOConfig(tpm=True, sam=True))
    train = {"step": 7, "config": {"data": {"warm_prob": 0.8}}}  # trained from warm states
    save_checkpoint(tmp_path / "stvo.pth", stvo, extra={"train": train})
    base, _ = load_checkpoint(tmp_path / "stvo.pth", config=STVOConfig.droid_vo())  # the STVO file's DROID part
    save_checkpoint(tmp_path / "base.pth", base)
    real = [{"name": "tiny", "kind": "tartanair", "path": tiny_scene.name, "val": [0, 24]}]
    raw = {"data": {"roots": [str(tiny_scene)], "synthetic_scenes": 0, "val_scenes": 0, "cache_dir": str(tmp_path / "c"),
                    "image_size": [64, 64],
                    "clip_frames": 3, "max_edges": 4, "real_root": str(tiny_scene.parent), "real": real,
                    "real_val_clips": 1},
           "model": {"iters": 2}, "run": {"val_iters": 2, "progress": False, "tensorboard": False}}
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(raw))
    mod = _script()
    rc = mod.main(["--base", str(tmp_path / "base.pth"), "--from-weights", str(tmp_path / "stvo.pth"),
                   "--weights", f"again={tmp_path / 'stvo.pth'}", "--config", str(tmp_path / "cfg.yaml"),
                   "--out", str(tmp_path / "abl"), "--skip-vo", "--quiet"])
    assert rc == 0
    rows = {r["key"]: r for r in json.loads((tmp_path / "abl" / "ablation.json").read_text())["rows"]}
    assert list(rows) == ["base", "stvo_droid", "tpm", "sam", "stvo", "w_again"]
    assert rows["base"]["weights"] == str(tmp_path / "base.pth") and "SAM left out" in rows["tpm"]["what"]
    ref = stvo.state_dict()
    for key, (tpm, sam) in (("stvo_droid", (False, False)), ("tpm", (True, False)), ("sam", (False, True))):
        net, _ = load_checkpoint(rows[key]["weights"])
        assert (net.config.tpm, net.config.sam) == (tpm, sam)
        own = net.state_dict()
        assert own and all(torch.equal(v, ref[k]) for k, v in own.items())  # every kept parameter the STVO file's
        assert any(k.startswith("sam.") for k in ref) and (sam or not any(k.startswith("sam.") for k in own))
        # the training record goes along, so the VO starts the row as the weights were trained (warm_start auto)
        assert read_checkpoint_extra(rows[key]["weights"])["train"] == train
    # a fresh TPM / SAM leaves DROID-VO's update unchanged: every row sees the same real clip alike
    epe = [rows[k]["val"]["real_flow_epe"] for k in rows]
    assert rows["stvo"]["val"]["real_clips"] == 1 and all(e == pytest.approx(epe[0], rel=1e-4) for e in epe)
    assert rows["w_again"]["val"] == rows["stvo"]["val"]
    # a re-run with the same files measures nothing again (rows reused by their weights' hash)
    mtime = (tmp_path / "abl" / "ablation.json").stat().st_mtime_ns
    assert mod.main(["--base", str(tmp_path / "base.pth"), "--from-weights", str(tmp_path / "stvo.pth"),
                     "--config", str(tmp_path / "cfg.yaml"), "--out", str(tmp_path / "abl"), "--skip-vo", "--quiet"]) == 0
    again = json.loads((tmp_path / "abl" / "ablation.json").read_text())["rows"]
    assert [r["val"] for r in again] == [rows[k]["val"] for k in ("base", "stvo_droid", "tpm", "sam", "stvo")]
    assert (tmp_path / "abl" / "ablation.json").stat().st_mtime_ns > mtime


def test_eval_layout_feeds_select_matcher(tmp_path):
    """The ablation's real runs in eval_real_val's layout give select_matcher's verdict."""
    mod = _script()
    real = [{"name": "p000", "kind": "tartanair", "path": "P000", "train": [0, 60], "val": [60, 100]},
            {"name": "k06", "kind": "kitti", "path": "06", "val": [0, 51]}]
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump({"data": {"real": real, "real_root": str(tmp_path)}}))
    run = lambda ate, posed: {"ate": ate, "frames": 40, "posed": posed, "fps": 1.0, "peak_mb": 700.0}
    results = [{"key": "stvo", "vo_real": {"p000": run(0.03, 40), "k06": run(0.5, 40)}},
               {"key": "dis", "vo_real": {"p000": run(0.04, 40), "k06": run(0.6, 40)}}]
    lay = mod.eval_layout(results, str(tmp_path / "cfg.yaml"))
    assert lay["p000"]["frames"] == [60, 100] and lay["k06"]["kind"] == "kitti" and lay["k06"]["dis"]["ate"] == 0.6
    spec = importlib.util.spec_from_file_location("select_matcher_script", REPO / "scripts" / "select_matcher.py")
    sel_mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sel_mod)
    sel = sel_mod.verdict(lay, "stvo", "160x120", "test")
    assert sel["stvo_wins"] == 2 and sel["use_stvo"] is True
    results[0]["vo_real"]["k06"]["posed"] = 39  # a lost frame: dis stays
    assert sel_mod.verdict(mod.eval_layout(results, str(tmp_path / "cfg.yaml")), "stvo", "160x120", "test")["use_stvo"] is False
