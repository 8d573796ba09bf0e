"""``--matcher auto``: which matcher a run uses, from the checkpoint and its record."""
from __future__ import annotations

import json

from stvo.net.checkpoint_record import auto_verdict, read_checkpoint_record, record_path
from stvo.vo.config import VOConfig
from stvo_map.commands.run import _choose_matcher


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
