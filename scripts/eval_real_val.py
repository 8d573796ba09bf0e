"""The VO on the real validation frames of a training split: ``dis`` against STVO checkpoints.

For every sequence of the config's ``data.real`` with a ``val`` range, a view folder holding only
those frames (:func:`stvo.train.real_scenes.write_view`) is run through ``stvo-map run`` with each
matcher, at one working size and the same VO parameters; the table has the ATE (Sim(3), metres),
frames posed, frames/s and peak memory of each run.

Per-kind run settings (the same for every matcher):

* working size ``--size`` (default 160x120) for 4:3 sequences; KITTI's 3.3:1 frames get the same
  pixel area with their aspect ratio kept (``--resize 19200``);
* ``--stride 2`` on the 30 Hz Kinect sequences (``tum``): 15 Hz, near the 10 Hz of TartanAir and KITTI;
* ``--set thresh_ref_pixels=196608``: DROID's flow thresholds scaled from its 384x512 working size.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python scripts/eval_real_val.py --config configs/train/real.yaml \\
        --weights old=checkpoints/stvo.pth --weights new=runs/train_real_warm/checkpoints/weights.pth \\
        --out runs/eval_real_val
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

VO_SET = ("thresh_ref_pixels=196608",)  # DROID's 384x512 working size: its flow thresholds scale from it
KIND_STRIDE = {"tartanair": 1, "tum": 2, "kitti": 1}  # 30 Hz Kinect -> 15 Hz; TartanAir / KITTI are 10 Hz


def vo_size(kind: str, size: str) -> str:
    """``--resize`` of a sequence kind: ``size`` for 4:3 frames, its pixel area for KITTI's wide ones."""
    if kind == "kitti":
        w, h = (int(v) for v in size.lower().split("x"))
        return str(w * h)
    return size


def run_one(view: Path, kind: str, matcher: str, weights: str | None, size: str, out: Path, device: str,
            extra_set=()) -> dict:
    cmd = [sys.executable, "-m", "stvo_map.cli", "run", str(view), "--matcher", matcher, "--resize", vo_size(kind, size),
           "--stride", str(KIND_STRIDE[kind]), "--out", str(out), "--quiet", "--device", device]
    if weights:
        cmd += ["--weights", weights]
    for kv in (*VO_SET, *extra_set):
        cmd += ["--set", kv]
    t0 = time.time()
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    row = {"command": " ".join(["stvo-map", *cmd[3:]]), "wall_s": time.time() - t0}
    if r.returncode != 0:
        row["error"] = (r.stderr.strip().splitlines() or ["failed"])[-1]
        return row
    from stvo.io.run_dir import RunDir

    info = RunDir(out).read_info() or {}
    ate = RunDir(out).read_ate() or {}
    row.update(ate=ate.get("rmse"), frames=info.get("frames"), posed=info.get("frames_posed", info.get("frames")),
               fps=info.get("frames_per_second"), peak_mb=info.get("peak_memory_mb"))
    return row


def evaluate(config: str, rows: list[tuple[str, str, str | None]], out: Path, size: str = "160x120",
             device: str = "cpu", sequences: list[str] | None = None, extra_set=(), log=print) -> dict:
    """``{sequence: {row label: run metrics}}`` for ``rows`` = ``[(label, matcher, weights or None)]``."""
    import yaml

    from stvo.train.config import DataConfig
    from stvo.train.real_scenes import parse_entries, write_view

    raw = (yaml.safe_load(Path(config).read_text()) or {}).get("data", {})
    entries = [e for e in parse_entries(raw.get("real", []), raw.get("real_root", DataConfig().real_root)) if e.val]
    if sequences:
        entries = [e for e in entries if e.name in sequences]
    res: dict = {}
    for e in entries:
        view = write_view(e, "val", out / "views" / e.name)
        res[e.name] = {"frames": list(e.val), "kind": e.kind}
        for label, matcher, weights in rows:
            r = run_one(view, e.kind, matcher, weights, size, out / label / e.name, device, extra_set)
            res[e.name][label] = r
            log(f"{e.name} {label}: " + (r.get("error") or f"ATE {r['ate']:.4f} m, {r['posed']}/{r['frames']} posed, "
                                         f"{r['fps']:.2f} fps, {r['peak_mb']:.0f} MB"))
    return res


def table(res: dict, labels: list[str]) -> str:
    lines = ["| sequence (validation frames) | " + " | ".join(f"{lb} ATE (m) / posed / fps" for lb in labels) + " |",
             "|---|" + "---|" * len(labels)]
    for name, r in res.items():
        cells = []
        for lb in labels:
            x = r.get(lb, {})
            cells.append(x.get("error", "-") if "ate" not in x or x["ate"] is None else
                         f"{x['ate']:.3f} / {x['posed']}/{x['frames']} / {x['fps']:.2f}")
        lines.append(f"| {name} [{r['frames'][0]}, {r['frames'][1]}) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def ate_table(res: dict, labels: list[str]) -> str:
    """The ATE of every row per sequence and the frames they posed ("40/40" when every row posed the
    same, else one count per row), the summary docs/training.md shows."""
    lines = ["| sequence (validation frames) | " + " | ".join(f"{lb} ATE (m)" for lb in labels)
             + " | frames posed (all) |",
             "|---|" + "---|" * (len(labels) + 1)]
    for name, r in res.items():
        xs = [r.get(lb, {}) for lb in labels]
        ates = [x.get("error", "-") if x.get("ate") is None else f"{x['ate']:.3f}" for x in xs]
        posed = sorted({f"{x['posed']}/{x['frames']}" for x in xs if "posed" in x})
        posed_cell = posed[0] if len(posed) == 1 else \
            ", ".join(f"{x.get('posed', '-')}/{x.get('frames', '-')}" for x in xs)
        lines.append(f"| {name} [{r['frames'][0]}, {r['frames'][1]}) | " + " | ".join(ates) + f" | {posed_cell} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(REPO / "configs/train/real.yaml"), help="training config with data.real")
    ap.add_argument("--weights", action="append", default=[], metavar="LABEL=PATH", help="STVO weights (repeatable)")
    ap.add_argument("--no-dis", action="store_true", help="leave out the dis row")
    ap.add_argument("--size", default="160x120", help="working size WxH of 4:3 sequences")
    ap.add_argument("--sequences", default="", help="comma list of sequence names (default: all with val frames)")
    ap.add_argument("--set", action="append", default=[], dest="extra_set", help="extra VO --set KEY=VALUE")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default="runs/eval_real_val")
    args = ap.parse_args(argv)
    rows = [] if args.no_dis else [("dis", "dis", None)]
    for w in args.weights:
        label, _, path = w.partition("=")
        rows.append((label, "stvo", path))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = evaluate(args.config, rows, out, args.size, args.device, [s for s in args.sequences.split(",") if s],
                   args.extra_set)
    md = table(res, [r[0] for r in rows])
    print(md)
    print(ate_table(res, [r[0] for r in rows]))
    (out / "eval.json").write_text(json.dumps(res, indent=2) + "\n")
    (out / "eval.md").write_text(md)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    raise SystemExit(main())
