"""The record kept next to a trained checkpoint (``stvo.json`` beside ``stvo.pth``).

Training tools write it (config, steps, data, validation, ablation row). Its ``auto_select``
entry is what ``--matcher auto`` decides by for the project's own checkpoint: the checkpoint's
evaluation against the classical ``dis`` matcher on a real sequence it was never trained on::

    "auto_select": {"sequence": "TartanAir P000 (320x240, 100 frames)",
                    "stvo_ate_m": 0.31, "dis_ate_m": 0.258}

``auto`` uses the network only when it was the more accurate of the two there (lower ATE with
every frame posed); a checkpoint without the entry is used whenever it exists.

``scripts/select_matcher.py`` writes the entry from several real validation sequences: then
``per_sequence`` holds each sequence's ATE and frames posed for both matchers, and ``use_stvo``
is its decision (the network on a majority of the sequences more accurate, every frame posed by
it everywhere, and nowhere more than :data:`AUTO_MAX_ATE_RATIO` times dis's ATE);
``stvo_ate_m`` / ``dis_ate_m`` are the mean ATE over the sequences::

    "auto_select": {"sequence": "real validation split ...", "use_stvo": false, "stvo_wins": 1,
                    "per_sequence": {"kitti_06": {"stvo_ate_m": 0.61, "dis_ate_m": 0.56, "stvo_posed": true}, ...},
                    "stvo_ate_m": 0.25, "dis_ate_m": 0.21}
"""
from __future__ import annotations

import json
from pathlib import Path

RECORD_SUFFIX = ".json"
# ``--matcher auto`` is the default of every run, so the network becomes it only where it is never
# far worse than the classical matcher: on no validation sequence more than this factor above dis's
# ATE. A trajectory at several times dis's error on one kind of footage (say, driving video) is
# lost there, whatever the network gains on the others. Project choice: 2, a margin well above the
# run-to-run spread of these ATEs (fp32 against bfloat16 inference moves them by ~10 %).
AUTO_MAX_ATE_RATIO = 2.0


def record_path(weights: str | Path) -> Path:
    """``stvo.pth`` -> ``stvo.json`` (same folder, same stem)."""
    return Path(weights).with_suffix(RECORD_SUFFIX)


def read_checkpoint_record(weights: str | Path) -> dict | None:
    """The record of ``weights``, or None when there is none or it is not a JSON object."""
    p = record_path(weights)
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def auto_verdict(record: dict | None) -> tuple[bool, str] | None:
    """``(use the network, why)`` from the record's ``auto_select`` entry, or None without one."""
    sel = (record or {}).get("auto_select")
    if not isinstance(sel, dict):
        return None
    try:
        net, dis = float(sel["stvo_ate_m"]), float(sel["dis_ate_m"])
    except (KeyError, TypeError, ValueError):
        return None
    where = sel.get("sequence", "its evaluation sequence")
    per = sel.get("per_sequence")
    if isinstance(sel.get("use_stvo"), bool) and isinstance(per, dict) and per:
        try:
            parts = ", ".join(f"{k} {float(v['stvo_ate_m']):.3f} vs {float(v['dis_ate_m']):.3f} m" for k, v in per.items())
        except (KeyError, TypeError, ValueError):
            return None
        wins = sum(float(v["stvo_ate_m"]) < float(v["dis_ate_m"]) for v in per.values())
        if sel["use_stvo"]:
            return True, f"the project checkpoint beat dis on {wins} of {len(per)} real validation sequences ({parts})"
        lost = [k for k, v in per.items() if v.get("stvo_posed") is False]
        far = [f"{k} ({float(v['stvo_ate_m']) / float(v['dis_ate_m']):.1f}x)" for k, v in per.items()
               if float(v["dis_ate_m"]) > 0 and float(v["stvo_ate_m"]) > AUTO_MAX_ATE_RATIO * float(v["dis_ate_m"])]
        return False, (f"the project checkpoint beat dis on {wins} of {len(per)} real validation sequences ({parts}"
                       + (f"; it lost frames on {', '.join(lost)}" if lost else "")
                       + (f"; more than {AUTO_MAX_ATE_RATIO:g}x dis's ATE on {', '.join(far)}" if far else "")
                       + "; recorded next to it): using dis; --matcher stvo uses the network anyway")
    if net < dis:
        return True, f"the project checkpoint beat dis on {where} (ATE {net:.3f} vs {dis:.3f} m)"
    return False, (f"the project checkpoint is less accurate than dis on {where} (ATE {net:.3f} vs {dis:.3f} m, "
                   "recorded next to it): using dis; --matcher stvo uses the network anyway")
