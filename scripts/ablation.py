"""The paper's ablation at CPU scale: fine-tune every variant from one DROID-VO base, then evaluate.

Rows (same recipe, data, seed and number of fine-tuning steps for every row, all starting from the
base weights ``--base``; a fresh TPM / SAM starts exactly as DROID-VO, so every row starts equal):

    DROID-VO (base continued)   tpm off, sam off
    + TPM                       tpm on
    + SAM (BA depth)            sam on, embedding attention on the BA inverse depth
    + SAM (literal formula)     sam on, the paper's rank-one q k^T formula
    STVO                        tpm + sam on (BA depth)
    STVO (GT depth in SAM)      tpm + sam on, ground-truth depth as the SAM's external depth:
                                the upper bound of a perfect monocular prior (held-out clips only)

Each row is evaluated on held-out synthetic clips (flow EPE, Sim(3) ATE; the trainer's validation)
and, unless ``--skip-vo``, by ``stvo-map run --matcher stvo`` on a real TartanAir sequence never
trained on (ATE, frames posed, frames/s, peak memory). Fine-tuning runs are resumable: re-running the
script continues where it stopped and skips finished rows.

Writes ``--out/ablation.json`` and ``--out/ablation.md`` (the paper's layout: one row per method).

Usage::

    .venv/bin/python scripts/ablation.py --base runs/train_base/checkpoints/weights.pth \\
        --config configs/train/cpu.yaml --steps 1000 --out runs/ablation \\
        --tartanair ../shared/data/tartanair/P000_320x240
    # on the real validation frames of a split (rows fine-tuned on the real recipe's data):
    .venv/bin/python scripts/ablation.py --base checkpoints/stvo_base.pth --config configs/train/real.yaml \
        --steps 250 --out runs/ablation_real --real-val configs/train/real.yaml --vo-size 160x120

With ``--real-val`` the table has the real validation flow EPE (the trainer's real held-out clips)
and the ATE of every real validation sequence.

Without fine-tuning (``--from-weights STVO_WEIGHTS``): the rows are the trained checkpoints as the
architecture allows, evaluated on the same held-out clips and VO runs:

    DROID-VO      ``--base`` as it is (TPM and SAM off)
    DROID-VO part the STVO weights with the TPM and the SAM left out
    + TPM         the STVO weights with the SAM left out (its parameters dropped, the context
                  features reach the update operator unchanged, as in DROID-VO)
    + SAM         the STVO weights with the TPM left out (the correlation features reach the GRU
                  unchanged)
    STVO          the STVO weights as they are
    ``--weights LABEL=PATH`` adds a row per further checkpoint (its network flags from the file)::

    OMP_NUM_THREADS=1 .venv/bin/python scripts/ablation.py --base checkpoints/stvo_base.pth \
        --from-weights checkpoints/stvo.pth --config configs/train/real.yaml --real-val configs/train/real.yaml \
        --vo-size 160x120 --out runs/ablation_real
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

DEFAULT_VO_SIZE = "128x96"  # the training resolution's scale: the stvo matcher's CPU cost grows with pixels
# VO parameters of the evaluation: DROID's flow distances scaled from its 384x512 working size to
# the evaluation size (VOConfig.thresh_ref_pixels); at 128x96 DROID's raw values keep only 8 of 100
# TartanAir P000 frames as keyframes (dis: ATE 1.36 m raw, 0.33 m scaled, measured).
VO_SET = ("thresh_ref_pixels=196608",)


@dataclass(frozen=True)
class Row:
    key: str
    label: str
    tpm: bool
    sam: bool
    sam_mode: str = "embedding"
    sam_depth: str = "ba"


ROWS = (
    Row("base", "DROID-VO (base continued)", False, False),
    Row("tpm", "+ TPM", True, False),
    Row("sam", "+ SAM (BA depth)", False, True),
    Row("sam_literal", "+ SAM (literal formula)", False, True, sam_mode="literal"),
    Row("stvo", "STVO", True, True),
    Row("stvo_gt", "STVO (GT depth in SAM)", True, True, sam_depth="gt"),
)


def finetune(row: Row, args) -> dict:
    from stvo.train.config import load_config
    from stvo.train.trainer import Trainer

    cfg = load_config(args.config)
    cfg.model.tpm, cfg.model.sam = row.tpm, row.sam
    cfg.model.sam_mode, cfg.model.sam_depth = row.sam_mode, row.sam_depth
    cfg.model.init = str(args.base)
    cfg.optim.steps = args.steps
    cfg.run.out = str(Path(args.out) / row.key)
    cfg.run.val_every = max(cfg.run.val_every, args.steps)  # validate at the end (same clips for every row)
    cfg.run.progress = not args.quiet
    if args.cache_dir:
        cfg.data.cache_dir = args.cache_dir
    cfg.run.max_steps = 0
    cfg.validate()
    summary_path = Path(cfg.run.out) / "summary.json"
    if summary_path.is_file():
        done = json.loads(summary_path.read_text())
        if done.get("step") == args.steps and done.get("val"):
            return done
    return Trainer(cfg, log=(lambda m: None) if args.quiet else print).run()


# Rows of --from-weights: which modules of the STVO checkpoint each keeps (None: the --base file as it is)
FROM_WEIGHTS_MODULES = {"base": None, "stvo_droid": (False, False), "tpm": (True, False), "sam": (False, True),
                        "stvo": (True, True)}
# the row only --from-weights has: the STVO file's DROID-VO part (what its TPM and SAM add, in the same weights)
STVO_DROID_ROW = Row("stvo_droid", "DROID-VO part of STVO (TPM and SAM left out)", False, False)


def weights_path(row: Row, args) -> Path:
    """The checkpoint a row evaluates: its fine-tuned weights, or a checkpoint evaluated as it is
    (``args.row_weights``: ``--weights`` rows, ``--base`` for the base row of ``--from-weights``)."""
    given = getattr(args, "row_weights", {})
    return Path(given[row.key]) if row.key in given else Path(args.out) / row.key / "checkpoints" / "weights.pth"


def derive_weights(row: Row, args) -> dict:
    """Write the ``--from-weights`` checkpoint of a row: the STVO weights loaded into the network
    with the row's modules (a module left out drops its parameters); ``{"what": ...}``."""
    from stvo.net.checkpoint import load_checkpoint, read_checkpoint, read_checkpoint_extra, save_checkpoint
    from stvo.net.stvonet import STVOConfig

    mods = FROM_WEIGHTS_MODULES[row.key]
    if mods is None:
        return {"what": f"{args.base} as it is", "weights": str(args.base)}
    _, _, stored = read_checkpoint(args.from_weights)  # the STVO file's network config, modules switched below
    cfg = STVOConfig.from_dict(stored) if stored else STVOConfig()
    if (mods[0] and not cfg.tpm) or (mods[1] and not cfg.sam):
        from stvo.errors import InputError
        raise InputError(f"{args.from_weights} has no {'TPM' if mods[0] and not cfg.tpm else 'SAM'} for the row {row.label!r}")
    cfg.tpm, cfg.sam = mods
    model, report = load_checkpoint(args.from_weights, config=cfg)
    out = weights_path(row, args)
    out.parent.mkdir(parents=True, exist_ok=True)
    left = [m for m, on in (("SAM", mods[1]), ("TPM", mods[0])) if not on]
    # the source's training record goes along: the VO starts each row from the state the weights
    # were trained from (stvo.warm_start auto reads it)
    train = read_checkpoint_extra(args.from_weights).get("train")
    save_checkpoint(out, model, extra={"derived_from": str(args.from_weights), "left_out": left,
                                       "dropped_parameters": len(report.unexpected),
                                       **({"train": train} if train is not None else {})})
    return {"what": f"{args.from_weights}" + (f" with the {' and '.join(left)} left out" if left else " as it is"),
            "weights": str(out), "source": str(args.from_weights)}


def validate_weights(path: Path, args) -> dict:
    """The trainer's validation of a checkpoint (no training): held-out synthetic clips and the real
    validation clips of ``--config`` (flow EPE, ATE), as :meth:`stvo.train.trainer.Trainer.validate`."""
    from stvo.net.checkpoint import load_checkpoint
    from stvo.train.config import load_config
    from stvo.train.trainer import Trainer, load_val_scenes, validation_clips

    cfg = load_config(args.config)
    if args.cache_dir:
        cfg.data.cache_dir = args.cache_dir
    model, _ = load_checkpoint(path)
    cfg.model.tpm, cfg.model.sam = model.config.tpm, model.config.sam
    cfg.model.sam_depth = "gt" if model.config.sam_depth == "external" else "ba"
    tr = Trainer(cfg, log=lambda m: None)
    val, real = validation_clips(cfg, *load_val_scenes(cfg), tr.device)
    return tr.validate(model.to(tr.device), val, real)


def _sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _previous_rows(out: Path) -> dict:
    """Rows of an earlier ``ablation.json`` in ``out`` by key (a checkpoint row with the same file
    hash is not measured again); ``{}`` when there is none."""
    try:
        return {r["key"]: r for r in json.loads((out / "ablation.json").read_text())["rows"] if "sha256" in r}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def _vo_complete(row: dict) -> bool:
    """Whether a row's VO runs all gave an ATE (a failed run is measured again)."""
    runs = list((row.get("vo_real") or {}).values()) or ([row["vo"]] if row.get("vo") else [])
    return bool(runs) and all(r.get("ate") is not None for r in runs)


def run_vo(row: Row | None, args) -> dict:
    """``stvo-map run`` on the real sequence with the row's fine-tuned weights (``None``: the
    classical ``dis`` matcher with the same VO parameters, the reference row)."""
    if row is None:
        out, matcher = Path(args.out) / "dis" / "vo_tartanair", ["--matcher", "dis"]
    else:
        out = Path(args.out) / row.key / "vo_tartanair"
        matcher = ["--matcher", "stvo", "--weights", str(weights_path(row, args))]
    cmd = [sys.executable, "-m", "stvo_map.cli", "run", str(args.tartanair), *matcher, "--resize", args.vo_size,
           "--out", str(out), "--quiet", "--device", args.device]
    for kv in VO_SET:
        cmd += ["--set", kv]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        return {"error": (r.stderr.strip().splitlines() or ["failed"])[-1]}
    from stvo.io.run_dir import RunDir

    info = RunDir(out).read_info() or {}
    ate = RunDir(out).read_ate() or {}
    return {"ate": ate.get("rmse"), "frames": info.get("frames"), "posed": info.get("frames_posed", info.get("frames")),
            "fps": info.get("frames_per_second"), "peak_mb": info.get("peak_memory_mb")}


def run_vo_real(row: Row | None, args, done: dict | None = None) -> dict:
    """The VO on the real validation frames of ``args.real_val`` (``scripts/eval_real_val.py``):
    ``{sequence: {ate, frames, posed, fps, peak_mb, command}}``; ``None`` row: the ``dis`` reference.
    ``done``: runs of the same weights measured before, by sequence (those with an ATE are kept)."""
    sys.path.insert(0, str(REPO / "scripts"))
    import eval_real_val
    from stvo.train.config import load_config
    from stvo.train.real_scenes import parse_entries

    if row is None:
        label, matcher, weights = "dis", "dis", None
    else:
        label, matcher = row.key, "stvo"
        weights = str(weights_path(row, args))
    cfg = load_config(args.real_val)
    names = [e.name for e in parse_entries(cfg.data.real, cfg.data.real_root) if e.val]
    kept = {k: v for k, v in (done or {}).items() if k in names and v.get("ate") is not None}
    todo = [n for n in names if n not in kept]
    res = eval_real_val.evaluate(args.real_val, [(label, matcher, weights)], Path(args.out) / "vo_real",
                                 size=args.vo_size, device=args.device, sequences=todo,
                                 log=(lambda m: None) if args.quiet else print) if todo else {}
    return {name: kept[name] if name in kept else res[name][label] for name in names}


def eval_layout(results: list[dict], config: str) -> dict:
    """The rows' real validation runs as :func:`eval_real_val.evaluate` returns them,
    ``{sequence: {"frames": [a, b], "kind": KIND, row key: run}}``."""
    from stvo.train.config import load_config
    from stvo.train.real_scenes import parse_entries

    cfg = load_config(config)
    out = {e.name: {"frames": list(e.val), "kind": e.kind} for e in parse_entries(cfg.data.real, cfg.data.real_root) if e.val}
    for r in results:
        for name, run in (r.get("vo_real") or {}).items():
            out.setdefault(name, {})[r["key"]] = run
    return out


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def table_real(results: list[dict]) -> str:
    """The table of rows evaluated on real validation frames (``vo_real``): ATE per sequence."""
    seqs = list(dict.fromkeys(k for r in results for k in (r.get("vo_real") or {})))
    lines = ["| Method | synthetic val flow EPE (px) | real val flow EPE (px) | " + " | ".join(f"{s} ATE (m)" for s in seqs)
             + " | frames posed | FPS (mean) | peak memory (MB) |", "|---|---|---|" + "---|" * len(seqs) + "---|---|---|"]
    for r in results:
        v, vo = r.get("val") or {}, r.get("vo_real") or {}
        runs = [vo[s] for s in seqs if s in vo and vo[s].get("ate") is not None]
        posed = f"{sum(x['posed'] or 0 for x in runs)}/{sum(x['frames'] or 0 for x in runs)}" if runs else "-"
        fps = sum(x["fps"] for x in runs) / len(runs) if runs else None
        peak = max(x["peak_mb"] for x in runs) if runs else None
        ates = " | ".join(_fmt((vo.get(s) or {}).get("ate"), ".3f") for s in seqs)
        lines.append(f"| {r['label']} | {_fmt(v.get('flow_epe'), '.3f')} | {_fmt(v.get('real_flow_epe'), '.3f')} | {ates} "
                     f"| {posed} | {_fmt(fps, '.2f')} | {_fmt(peak, '.0f')} |")
    return "\n".join(lines) + "\n"


def table(results: list[dict]) -> str:
    if any(r.get("vo_real") for r in results):
        return table_real(results)
    lines = ["| Method | val flow EPE (px) | val ATE (% of path) | TartanAir ATE (m) | frames posed | FPS | peak memory (MB) |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        v, vo = r.get("val") or {}, r.get("vo") or {}
        posed = "-" if not vo.get("frames") else f"{vo.get('posed')}/{vo.get('frames')}"
        lines.append(f"| {r['label']} | {_fmt(v.get('flow_epe'), '.3f')} | {_fmt(None if v.get('ate_rel') is None else 100 * v['ate_rel'], '.2f')} "
                     f"| {_fmt(vo.get('ate'), '.3f')} | {posed} | {_fmt(vo.get('fps'), '.2f')} | {_fmt(vo.get('peak_mb'), '.0f')} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", required=True, help="DROID-VO base weights (an STVO checkpoint with tpm/sam off)")
    p.add_argument("--config", default=str(REPO / "configs" / "train" / "cpu.yaml"), help="training recipe (YAML)")
    p.add_argument("--steps", type=int, default=1000, help="fine-tuning steps per row")
    p.add_argument("--rows", default=",".join(r.key for r in ROWS), help="comma-separated row keys")
    p.add_argument("--out", default="runs/ablation")
    p.add_argument("--cache-dir", default=None, help="override data.cache_dir (rendered scenes)")
    p.add_argument("--tartanair", default=str(REPO.parent / "shared" / "data" / "tartanair" / "P000_320x240"),
                   help="real TartanAir sequence for the VO evaluation")
    p.add_argument("--vo-size", default=DEFAULT_VO_SIZE, help="WxH of the VO evaluation")
    p.add_argument("--device", default="auto")
    p.add_argument("--skip-vo", action="store_true", help="only the held-out synthetic validation")
    p.add_argument("--real-val", default="", metavar="CONFIG",
                   help="evaluate the VO on the real validation frames of this training config's data.real "
                        "(e.g. configs/train/real.yaml; scripts/eval_real_val.py) instead of --tartanair; "
                        "use --vo-size 160x120 there")
    p.add_argument("--from-weights", default="", metavar="STVO_WEIGHTS",
                   help="no fine-tuning: the rows are --base and these STVO weights with the TPM / SAM left out "
                        "(rows base, stvo_droid, tpm, sam, stvo)")
    p.add_argument("--weights", action="append", default=[], metavar="LABEL=PATH",
                   help="a further row: a checkpoint evaluated as it is (repeatable)")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    if args.from_weights and not Path(args.from_weights).is_file():
        print(f"ablation: STVO weights not found: {args.from_weights}", file=sys.stderr)
        return 2
    if args.from_weights and args.rows == p.get_default("rows"):
        args.rows = ",".join(FROM_WEIGHTS_MODULES)
    extra_rows = []
    args.row_weights = {}
    for w in args.weights:
        label, sep, path = w.partition("=")
        if not sep or not label or not Path(path).is_file():
            print(f"ablation: --weights wants LABEL=PATH of an existing file, got {w!r}", file=sys.stderr)
            return 2
        key = "w_" + "".join(ch if ch.isalnum() else "_" for ch in label.lower())
        extra_rows.append(Row(key, label, True, True))
        args.row_weights[key] = path
    if args.from_weights:
        args.row_weights["base"] = args.base
    from stvo.errors import InputError
    from stvo.utils.atomic import write_text_atomic

    keys = [k.strip() for k in args.rows.split(",") if k.strip()]
    known = list(FROM_WEIGHTS_MODULES) if args.from_weights else [r.key for r in ROWS]
    unknown = [k for k in keys if k not in known]
    if unknown:
        print(f"ablation: unknown rows {unknown}; known{' with --from-weights' if args.from_weights else ''}: {known}",
              file=sys.stderr)
        return 2
    if not Path(args.base).is_file():
        print(f"ablation: base weights not found: {args.base}", file=sys.stderr)
        return 2
    results = []
    try:
        prev = _previous_rows(Path(args.out))
        table_rows = [r for r in (*ROWS[:1], STVO_DROID_ROW, *ROWS[1:]) if r.key in keys
                      and (args.from_weights or r is not STVO_DROID_ROW)]
        for row in table_rows + extra_rows:
            old = {}  # this row's measurements of an earlier run with the same weights
            if args.from_weights and row.key == "base":  # not continued: the base file as it is
                row = dataclasses.replace(row, label="DROID-VO")
            if args.from_weights or row in extra_rows:  # a trained checkpoint, evaluated as it is
                if row.key in args.row_weights:
                    what = {"what": f"{args.row_weights[row.key]} as it is", "weights": str(args.row_weights[row.key])}
                else:
                    what = derive_weights(row, args)
                path = Path(what["weights"])
                what["sha256"] = _sha256(what.get("source", path))  # the measured weights' origin (same key, same file)
                old = prev.get(row.key, {})
                if old.get("sha256") != what["sha256"]:
                    old = {}
                if old.get("val") and (args.skip_vo or _vo_complete(old)):
                    results.append({**old, **what, "label": row.label})  # the same weights measured before: reused
                    print(f"{row.label}: reused from {Path(args.out) / 'ablation.json'}")
                    continue
                from stvo.net.checkpoint import read_checkpoint_extra
                steps = (read_checkpoint_extra(path).get("train") or {}).get("step")
                res = {"key": row.key, "label": row.label, "steps": steps,
                       "val": old.get("val") or validate_weights(path, args), **what}
            else:
                s = finetune(row, args)
                res = {"key": row.key, "label": row.label, "steps": s.get("step"), "val": s.get("val")}
            if not args.skip_vo and row.sam_depth == "ba" and args.real_val:
                res["vo_real"] = run_vo_real(row, args, old.get("vo_real"))
            elif not args.skip_vo and row.sam_depth == "ba" and Path(args.tartanair).is_dir():
                res["vo"] = run_vo(row, args)
            results.append(res)
            print(f"{row.label}: {res['val']}" + (f", VO {res.get('vo')}" if res.get("vo") else ""))
        if not args.skip_vo and args.real_val:
            results.append({"key": "dis", "label": "classical dis matcher (reference, no training)", "steps": 0,
                            "val": None, "vo_real": run_vo_real(None, args)})
        elif not args.skip_vo and Path(args.tartanair).is_dir():
            results.append({"key": "dis", "label": "classical dis matcher (reference, no training)", "steps": 0,
                            "val": None, "vo": run_vo(None, args)})
    except InputError as e:
        print(f"ablation: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = table(results)
    write_text_atomic(out / "ablation.json", json.dumps({"base": str(args.base), "steps": None if args.from_weights else args.steps,
                                                         "config": str(args.config), "rows": results}, indent=2) + "\n")
    write_text_atomic(out / "ablation.md", md)
    if any(r.get("vo_real") for r in results):  # the runs in eval_real_val's layout (select_matcher.py --from-eval)
        write_text_atomic(out / "vo_real" / "eval.json", json.dumps(eval_layout(results, args.real_val), indent=2) + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
