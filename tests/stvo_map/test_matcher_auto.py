"""``--matcher auto``: which matcher a run uses, from the checkpoint and its record."""
from __future__ import annotations

import json

from stvo.net.checkpoint_record import auto_verdict, read_checkpoint_record, record_path
from stvo.vo.config import VOConfig
from stvo_map.pipeline import choose_matcher as _choose_matcher


def _cfg(weights):
    cfg = VOConfig()
    cfg.stvo.weights = str(weights)
    return cfg


def test_no_weights_means_dis(tmp_path):
    name, why = _choose_matcher("auto", _cfg(tmp_path / "stvo.pth"), None)
    assert name == "dis" and "no STVO weights" in why


def test_explicit_matcher_is_kept(tmp_path):
    assert _choose_matcher("stvo", _cfg(tmp_path / "missing.pth"), None) == ("stvo", "requested")


def test_project_checkpoint_is_used_only_when_its_record_shows_it_beats_dis(tmp_path):
    w = tmp_path / "stvo.pth"
    w.write_bytes(b"weights")
    assert record_path(w) == tmp_path / "stvo.json"
    assert _choose_matcher("auto", _cfg(w), None)[0] == "stvo"  # no record: used when present
    rec = {"steps": 10000, "auto_select": {"sequence": "TartanAir P000", "stvo_ate_m": 0.31, "dis_ate_m": 0.258}}
    (tmp_path / "stvo.json").write_text(json.dumps(rec))
    assert read_checkpoint_record(w)["steps"] == 10000
    name, why = _choose_matcher("auto", _cfg(w), None)
    assert name == "dis" and "0.310 vs 0.258" in why and "--matcher stvo" in why
    rec["auto_select"]["stvo_ate_m"] = 0.2
    (tmp_path / "stvo.json").write_text(json.dumps(rec))
    name, why = _choose_matcher("auto", _cfg(w), None)
    assert name == "stvo" and "beat dis" in why
    # weights given by the user: their choice, whatever the project record says
    rec["auto_select"]["stvo_ate_m"] = 9.0
    (tmp_path / "stvo.json").write_text(json.dumps(rec))
    assert _choose_matcher("auto", _cfg(w), str(w))[0] == "stvo"


def test_malformed_records_are_ignored(tmp_path):
    w = tmp_path / "stvo.pth"
    (tmp_path / "stvo.json").write_text("not json")
    assert read_checkpoint_record(w) is None
    assert auto_verdict({"auto_select": {"stvo_ate_m": "x"}}) is None
    assert auto_verdict({}) is None


def _select_script():
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "scripts" / "select_matcher.py"
    spec = importlib.util.spec_from_file_location("select_matcher_script", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["select_matcher_script"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_select_matcher_verdict_from_several_real_sequences(tmp_path):
    """The network is chosen only when it wins on a majority of the sequences with every frame posed
    and is nowhere more than AUTO_MAX_ATE_RATIO x dis's ATE; run's reason names each sequence's ATE."""
    mod = _select_script()
    run = lambda ate, posed=40: {"ate": ate, "frames": 40, "posed": posed, "fps": 1.0, "peak_mb": 1.0}
    res = {"p000": {"frames": [60, 100], "new": run(0.03), "dis": run(0.04)},
           "7scenes": {"frames": [240, 400], "new": run(0.05), "dis": run(0.03)},
           "kitti_06": {"frames": [0, 51], "new": run(0.50), "dis": run(0.56)}}
    sel = mod.verdict(res, "new", "160x120", "cmd")
    assert sel["use_stvo"] and sel["stvo_wins"] == 2 and sel["sequences"] == 3
    w = tmp_path / "stvo.pth"
    w.write_bytes(b"weights")
    (tmp_path / "stvo.json").write_text(json.dumps({"steps": 1, "auto_select": sel}))
    name, why = _choose_matcher("auto", _cfg(w), None)
    assert name == "stvo" and "2 of 3" in why and "p000 0.030 vs 0.040 m" in why
    res["kitti_06"]["new"] = run(0.50, posed=39)  # a frame lost: never the network
    sel = mod.verdict(res, "new", "160x120", "cmd")
    assert not sel["use_stvo"]
    (tmp_path / "stvo.json").write_text(json.dumps({"steps": 1, "auto_select": sel}))
    name, why = _choose_matcher("auto", _cfg(w), None)
    assert name == "dis" and "--matcher stvo" in why and "lost frames on kitti_06" in why
    res["7scenes"]["new"] = run(0.02)
    res["kitti_06"]["new"] = run(1.13)  # every frame posed, 2 of 3 won, but 2.02x dis's ATE on one: dis
    sel = mod.verdict(res, "new", "160x120", "cmd")
    assert sel["stvo_wins"] == 2 and not sel["use_stvo"] and abs(sel["worst_ate_ratio"] - 1.13 / 0.56) < 1e-3
    (tmp_path / "stvo.json").write_text(json.dumps({"steps": 1, "auto_select": sel}))
    name, why = _choose_matcher("auto", _cfg(w), None)
    assert name == "dis" and "2x dis's ATE on kitti_06 (2.0x)" in why
    res["kitti_06"]["new"] = run(1.10)  # 1.96x: within the bound
    assert mod.verdict(res, "new", "160x120", "cmd")["use_stvo"]
