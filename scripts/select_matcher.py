"""Decide ``--matcher auto``: measure ``dis`` and the STVO checkpoint on the real validation split and
write the verdict as ``auto_select`` into the checkpoint's record (``checkpoints/stvo.json``).

Both matchers run through ``stvo-map run`` on the validation frames of every sequence in the
training config's ``data.real`` (``scripts/eval_real_val.py``: same working size, same VO
parameters). The network is chosen when it has the lower ATE on a majority of the sequences,
posed every frame of every sequence and is on none of them more than
:data:`stvo.net.checkpoint_record.AUTO_MAX_ATE_RATIO` times dis's ATE
(:func:`stvo.net.checkpoint_record.auto_verdict` reads it).

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python scripts/select_matcher.py --weights checkpoints/stvo.pth \\
        --config configs/train/real.yaml --out runs/select_matcher
    # or from an evaluation already made with eval_real_val.py (rows "dis" and LABEL):
    .venv/bin/python scripts/select_matcher.py --weights checkpoints/stvo.pth --from-eval runs/eval/eval.json --label new
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))


def verdict(res: dict, label: str, size: str, command: str) -> dict:
    """The ``auto_select`` entry from an :func:`eval_real_val.evaluate` result (rows ``dis`` and ``label``)."""
    from stvo.net.checkpoint_record import AUTO_MAX_ATE_RATIO

    per, all_posed, ranges = {}, True, []
    for name, r in res.items():
        a, d = r.get(label, {}), r.get("dis", {})
        if a.get("ate") is None or d.get("ate") is None:
            raise SystemExit(f"{name}: no ATE for both matchers ({a.get('error') or d.get('error') or 'missing'})")
        posed = a.get("posed") == a.get("frames")
        all_posed &= posed
        per[name] = {"stvo_ate_m": a["ate"], "dis_ate_m": d["ate"], "stvo_posed": posed,
                     "frames": f"{a.get('posed')}/{a.get('frames')}", "stvo_fps": a.get("fps"), "dis_fps": d.get("fps")}
        ranges.append(f"{name} [{r['frames'][0]}, {r['frames'][1]})")
    wins = sum(v["stvo_ate_m"] < v["dis_ate_m"] for v in per.values())
    n = len(per)
    worst = max(v["stvo_ate_m"] / v["dis_ate_m"] if v["dis_ate_m"] > 0 else float("inf") for v in per.values())
    return {
        "sequence": f"the real validation split ({', '.join(ranges)}) at {size}",
        "rule": (f"the network when its ATE is lower on a majority of the sequences, it posed every frame and its ATE "
                 f"is nowhere above {AUTO_MAX_ATE_RATIO:g}x dis's"),
        "use_stvo": bool(wins * 2 > n and all_posed and worst <= AUTO_MAX_ATE_RATIO),
        "stvo_wins": wins,
        "sequences": n,
        "max_ate_ratio": AUTO_MAX_ATE_RATIO,
        "worst_ate_ratio": round(worst, 3),
        "per_sequence": per,
        "stvo_ate_m": sum(v["stvo_ate_m"] for v in per.values()) / n,
        "dis_ate_m": sum(v["dis_ate_m"] for v in per.values()) / n,
        "command": command,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=str(REPO / "checkpoints" / "stvo.pth"), help="the checkpoint (its .json is updated)")
    ap.add_argument("--config", default=str(REPO / "configs" / "train" / "real.yaml"))
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--out", default="runs/select_matcher")
    ap.add_argument("--from-eval", action="append", default=[],
                    help="eval.json of scripts/eval_real_val.py instead of running (repeatable: rows are merged)")
    ap.add_argument("--label", default="stvo", help="the checkpoint's row label in --from-eval")
    ap.add_argument("--dry-run", action="store_true", help="print the entry, do not write the record")
    args = ap.parse_args(argv)

    from stvo.net.checkpoint_record import auto_verdict, record_path
    from stvo.utils.atomic import write_text_atomic

    if args.from_eval:
        res = {}
        for f in args.from_eval:
            for name, r in json.loads(Path(f).read_text()).items():
                res.setdefault(name, {}).update(r)
        label = args.label
        command = f"scripts/eval_real_val.py --size {args.size} (rows dis and {label}: {', '.join(args.from_eval)})"
    else:
        import eval_real_val

        label = "stvo"
        out = Path(args.out)
        res = eval_real_val.evaluate(args.config, [("dis", "dis", None), (label, "stvo", args.weights)], out, args.size)
        command = f"scripts/select_matcher.py --weights {args.weights} --config {args.config} --size {args.size}"
        (out / "eval.json").write_text(json.dumps(res, indent=2) + "\n")
    sel = verdict(res, label, args.size, command)
    rec_path = record_path(args.weights)
    record = json.loads(rec_path.read_text()) if rec_path.is_file() else {}
    record["auto_select"] = sel
    pick, why = auto_verdict(record)
    print(json.dumps(sel, indent=1))
    print(f"--matcher auto -> {'stvo' if pick else 'dis'}: {why}")
    if not args.dry_run:
        write_text_atomic(rec_path, json.dumps(record, indent=1) + "\n")
        print(f"wrote auto_select into {rec_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
