#!/usr/bin/env python
"""Speed of the ``stvo`` matcher's VO on CPU, and where its time goes, against a baseline revision.

Runs the dense VO with ``--matcher stvo`` (the shipped checkpoint, the ``default`` preset with
DROID's flow thresholds scaled from its 384x512 working size, ``thresh_ref_pixels=196608``, as
``scripts/eval_real_val.py``) on short real clips at 160x120:

* ``p000``: TartanAir P000 frames 60-99 (40 frames, 10 Hz);
* ``7scenes``: the 7-Scenes clip, frames 240-319 at stride 2 (40 frames, 15 Hz).

Both codes load the working tree's ``checkpoints/stvo.pth``.

Each run is a fresh subprocess (``--child``) with ``torch.set_num_threads(T)`` for each ``--threads``
value; with ``--baseline-rev REV`` the same runs of the code at git revision ``REV`` (extracted
with ``git archive`` into a temporary folder, the compiled extensions copied in) are interleaved
with those of the working tree, so that both see the same machine load; the ratios are the
result, the absolute frames/s depend on the load (``uptime`` is recorded before and after).

Per run: wall and CPU seconds of ``track`` + ``finish`` (frames read beforehand), frames/s (wall)
and frames per CPU second, keyframes, network updates and edge-updates (frontend and trajectory
filler apart), the Sim(3) ATE, and (``--profile``) a cProfile breakdown with a CPU-time clock:
encoders, correlation build, correlation lookup, the update operator's GRU / TPM / SAM /
aggregation / rest, dense BA, the rest of the VO. The best of ``--repeats`` runs (lowest CPU time)
is kept per variant.

``--compare-lookup`` (working tree only) also computes every correlation-window lookup of the run
by both implementations of ``stvo.net.corr.window_lookup`` (torch and the compiled loop),
alternating, each on the CPU clock: their CPU seconds on the same inputs within one process, a
comparison that other jobs' load affects alike (the run's own CPU s then include both).

Prints a table and writes JSON (``--json``, default ``outputs/bench_stvo_speed.json``).

Usage::

    .venv/bin/python scripts/bench_stvo_speed.py --baseline-rev c69034f --threads 1,2 --profile
    .venv/bin/python scripts/bench_stvo_speed.py --sequences p000 --threads 2 --repeats 3
    .venv/bin/python scripts/bench_stvo_speed.py --sequences p000,7scenes --threads 1 --compare-lookup
"""
from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("STVO_SHARED_DATA", str(REPO.parent / "shared" / "data")))
SIZE = (160, 120)  # the working size the network is measured at (docs/training.md's VO evaluation)
VO_SET = ("thresh_ref_pixels=196608",)  # DROID's 384x512 working size (scripts/eval_real_val.py)
# name -> (folder under the shared data, open_input selection): 40 frames each
SEQUENCES = {
    "p000": ("tartanair/P000_320x240", dict(start=60, end=100)),
    "7scenes": ("7scenes/seq_0000_0399", dict(start=240, end=320, stride=2)),
}
# cProfile categories: (label, path suffix, function name); cumulative CPU time of each
CATEGORIES = (
    ("encoders", "net/stvonet.py", "extract_features"),
    ("corr build", "net/corr.py", "__init__"),
    ("corr lookup", "matchers/stvo.py", "_lookup"),
    ("update operator", "net/stvonet.py", "update"),
    ("  GRU", "net/update.py", "forward|forward_shared:ConvGRU"),
    ("  TPM", "net/tpm.py", "forward:TemporalPropagation"),
    ("  SAM", "net/sam.py", "forward:SpatialActivation"),
    ("  aggregation", "net/update.py", "forward:GraphAgg"),
    ("dense BA", "geom/ba.py", "dense_ba"),
    ("motion-only BA", "geom/ba.py", "motion_only_ba"),
)


# ----------------------------------------------------------------------------------------- child
def _function_lines(src: Path) -> dict[tuple[str, str], int]:
    """``(path suffix, 'f|g:Class', f)`` -> first line of method ``f`` of that class (cProfile keys
    functions by file and line; several classes of one file have a ``forward``)."""
    import ast

    out = {}
    for _, suffix, name in CATEGORIES:
        if ":" not in name:
            continue
        fns, cls = name.split(":")
        tree = ast.parse((src / "stvo" / suffix).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef) and node.name == cls:
                for item in node.body:
                    if isinstance(item, ast.FunctionDef) and item.name in fns.split("|"):
                        out[(suffix, name, item.name)] = item.lineno
    return out


def _categories(prof: cProfile.Profile, src: Path) -> dict[str, float]:
    lines = _function_lines(src)
    stats = pstats.Stats(prof).stats  # {(file, line, name): (cc, nc, tt, ct, callers)}
    out = {}
    for label, suffix, name in CATEGORIES:
        total = 0.0
        for (file, line, fname), (_, _, _, ct, _) in stats.items():
            if not file.endswith(suffix):
                continue
            if ":" in name:
                if line == lines.get((suffix, name, fname)):
                    total += ct
            elif fname == name and (name != "__init__" or _is_pyramid_init(file, line, src)):
                total += ct
        out[label.strip() if not label.startswith("  ") else label] = round(total, 3)
    return out


def _is_pyramid_init(file: str, line: int, src: Path) -> bool:
    """Whether ``corr.py:line`` is ``CorrPyramid.__init__`` (the all-pairs volume build)."""
    import ast

    tree = ast.parse((src / "stvo" / "net" / "corr.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef) and node.name == "CorrPyramid":
            return any(isinstance(i, ast.FunctionDef) and i.name == "__init__" and i.lineno == line for i in node.body)
    return False


def _compare_lookups() -> dict:
    """Every correlation-window lookup of the run computed by both implementations of
    ``stvo.net.corr.window_lookup`` (``"torch"`` and the compiled ``"c"``), in alternating order,
    each timed with the CPU clock (the run goes on with the C result): the two implementations'
    CPU seconds on the same inputs, in one process, so other jobs' load affects both alike.
    Returns the (updated in place) totals ``{"calls", "torch_cpu_s", "c_cpu_s", "equal"}``."""
    import torch

    from stvo.net import corr as corr_mod

    acc = {"calls": 0, "torch_cpu_s": 0.0, "c_cpu_s": 0.0, "equal": True}
    lookup = corr_mod.window_lookup

    def both(volume, sizes, coords, radius, impl="auto"):
        outs = {}
        for k in (("c", "torch") if acc["calls"] % 2 else ("torch", "c")):
            t = time.process_time()
            outs[k] = lookup(volume, sizes, coords, radius, impl=k)
            acc[f"{k}_cpu_s"] += time.process_time() - t
        acc["calls"] += 1
        acc["equal"] = acc["equal"] and torch.equal(outs["c"], outs["torch"])
        return outs["c"]

    corr_mod.window_lookup = both
    return acc


def child(args) -> int:
    src_root = Path(args.src).resolve()
    sys.path.insert(0, str(src_root))
    import torch

    torch.set_num_threads(args.threads)
    from stvo.data import open_input
    from stvo.vo.config import load_preset
    from stvo.vo.matchers import build_matcher
    try:
        from stvo.vo.factory import make_odometry
    except ImportError:  # revisions before the dense / sparse split
        from stvo.vo.odometry import make_odometry

    folder, sel = SEQUENCES[args.sequence]
    src = open_input(str(DATA / folder), resize=SIZE, **sel)
    cfg = load_preset("default", list(VO_SET) + list(args.set))
    torch.manual_seed(cfg.seed)
    torch.use_deterministic_algorithms(True, warn_only=True)  # as stvo-map run on CPU
    matcher = build_matcher("stvo", cfg, device="cpu", weights=str(REPO / "checkpoints" / "stvo.pth"))  # one checkpoint for every code
    counts = {"frontend": [0, 0], "filler": [0, 0]}  # [updates, edge-updates]
    step = matcher.step

    def counted_step(state, data, ii, *a, **k):
        caller = sys._getframe(1).f_code.co_filename
        c = counts["filler" if caller.endswith("filler.py") else "frontend"]
        c[0] += 1
        c[1] += int(ii.numel())
        return step(state, data, ii, *a, **k)

    matcher.step = counted_step
    lookups = _compare_lookups() if args.compare_lookup else None
    vo = make_odometry(cfg, matcher, "cpu", intrinsics=src.intrinsics)
    frames = list(src)
    prof = cProfile.Profile(time.process_time) if args.profile else None
    import resource

    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    t, c = time.perf_counter(), time.process_time()
    if prof:
        prof.enable()
    for fr in frames:
        vo.track(fr)
    res = vo.finish() if hasattr(vo, "finish") else vo.terminate()
    if prof:
        prof.disable()
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    gt = src.ground_truth()
    ate = None
    if gt:
        from stvo.eval.ate import ate as ate_fn

        ate = float(ate_fn(res.timestamps, res.T_wc, gt[0], gt[1], align="sim3").rmse)
    out = {"sequence": args.sequence, "threads": args.threads, "frames": len(frames), "posed": int(len(res.timestamps)),
           "keyframes": len(res.keyframes), "wall_s": wall, "cpu_s": cpu, "fps": len(frames) / wall,
           "frames_per_cpu_s": len(frames) / cpu, "ate": ate,
           "updates": {k: v[0] for k, v in counts.items()}, "edge_updates": {k: v[1] for k, v in counts.items()},
           "precision": str(matcher.amp_dtype), "system_cpu_s": ru1.ru_stime - ru0.ru_stime,
           "minor_page_faults": ru1.ru_minflt - ru0.ru_minflt}
    if prof:
        out["profile"] = _categories(prof, src_root)
    if lookups is not None:
        out["lookup_compare"] = lookups
    print("RESULT " + json.dumps(out))
    return 0


# ---------------------------------------------------------------------------------------- parent
def extract_revision(rev: str, dest: Path) -> Path:
    """The tree of ``rev`` in ``dest`` (``git archive``), with this tree's compiled extensions and
    checkpoints (ignored or large files a revision's archive may lack)."""
    dest.mkdir(parents=True, exist_ok=True)
    arch = subprocess.run(["git", "archive", rev], cwd=REPO, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=arch, check=True)
    for so in REPO.glob("stvo/**/*.so"):
        target = dest / so.relative_to(REPO)
        if target.parent.is_dir() and not target.exists():
            shutil.copy2(so, target)
    return dest


def run_child(src: Path, sequence: str, threads: int, profile: bool, overrides: list[str],
              compare_lookup: bool = False) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--src", str(src), "--sequence", sequence,
           "--threads", str(threads)] + (["--profile"] if profile else []) + (["--compare-lookup"] if compare_lookup else [])
    for kv in overrides:
        cmd += ["--set", kv]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), PYTHONPATH=str(src))
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=src)
    for line in r.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT "):])
    raise RuntimeError(f"child run failed ({src}, {sequence}, {threads} threads):\n{r.stderr[-3000:]}")


def _load() -> str:
    return Path("/proc/loadavg").read_text().split()[0] if Path("/proc/loadavg").exists() else "?"


def table(rows: list[dict], base_label: str | None) -> str:
    head = "| sequence | code | threads | frames/s (wall) | frames per CPU s | CPU s | ratio (CPU) | ATE (m) | posed | keyframes | updates (frontend + filler) | edge-updates |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    best: dict = {}
    for r in rows:
        key = (r["sequence"], r["code"], r["threads"])
        if key not in best or r["cpu_s"] < best[key]["cpu_s"]:
            best[key] = r
    for (seq, code, thr), r in sorted(best.items(), key=lambda kv: (kv[0][0], kv[0][2], kv[0][1] != base_label)):
        b = best.get((seq, base_label, thr)) if base_label else None
        ratio = f"{b['cpu_s'] / r['cpu_s']:.2f}x" if b else "-"
        u, eu = r["updates"], r["edge_updates"]
        lines.append(f"| {seq} | {code} | {thr} | {r['fps']:.2f} | {r['frames_per_cpu_s']:.2f} | {r['cpu_s']:.1f} | {ratio} | "
                     f"{r['ate']:.4f} | {r['posed']}/{r['frames']} | {r['keyframes']} | {u['frontend']} + {u['filler']} | "
                     f"{eu['frontend']} + {eu['filler']} |")
    return "\n".join(lines) + "\n"


def profile_table(rows: list[dict]) -> str:
    prof = {}
    for r in rows:
        if "profile" in r:
            key = (r["sequence"], r["code"], r["threads"])
            if key not in prof or r["cpu_s"] < prof[key]["cpu_s"]:
                prof[key] = r
    if not prof:
        return ""
    keys = sorted(prof)
    labels = list(next(iter(prof.values()))["profile"])
    lines = ["| CPU s (cProfile, CPU clock) | " + " | ".join(f"{s} {c} ({t} thr)" for s, c, t in keys) + " |",
             "|---|" + "---|" * len(keys)]
    for lb in labels:
        lines.append(f"| {lb} | " + " | ".join(f"{prof[k]['profile'].get(lb, 0.0):.1f}" for k in keys) + " |")
    lines.append("| whole run (track + finish) | " + " | ".join(f"{prof[k]['cpu_s']:.1f}" for k in keys) + " |")
    return "\n".join(lines) + "\n"


def lookup_table(rows: list[dict]) -> str:
    """The ``--compare-lookup`` totals per run: CPU seconds of both lookup implementations."""
    rows = [r for r in rows if "lookup_compare" in r]
    if not rows:
        return ""
    lines = ["| sequence | code | threads | lookups | torch lookup (CPU s) | compiled lookup (CPU s) | ratio | same bits |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lc = r["lookup_compare"]
        lines.append(f"| {r['sequence']} | {r['code']} | {r['threads']} | {lc['calls']} | {lc['torch_cpu_s']:.2f} | "
                     f"{lc['c_cpu_s']:.2f} | {lc['torch_cpu_s'] / max(lc['c_cpu_s'], 1e-9):.1f}x | "
                     f"{'yes' if lc['equal'] else 'no'} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", default="p000,7scenes", help=f"comma list of {', '.join(SEQUENCES)}")
    ap.add_argument("--threads", default="1,2", help="comma list of torch thread counts")
    ap.add_argument("--repeats", type=int, default=1, help="runs per variant (the lowest CPU time is kept)")
    ap.add_argument("--baseline-rev", help="git revision to compare with (interleaved runs)")
    ap.add_argument("--profile", action="store_true", help="cProfile breakdown (CPU clock; adds ~5%% overhead)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra VO override (both codes)")
    ap.add_argument("--compare-lookup", action="store_true",
                    help="also time every correlation lookup by both implementations (torch and compiled), in the run "
                         "itself (working-tree code only; its CPU s then include the extra lookups)")
    ap.add_argument("--json", default=str(REPO / "outputs" / "bench_stvo_speed.json"))
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--src", default=str(REPO), help=argparse.SUPPRESS)
    ap.add_argument("--sequence", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        args.threads = int(args.threads)
        return child(args)
    seqs = [s for s in args.sequences.split(",") if s]
    bad = [s for s in seqs if s not in SEQUENCES]
    if bad:
        ap.error(f"unknown sequence(s) {bad}; known: {', '.join(SEQUENCES)}")
    threads = [int(t) for t in args.threads.split(",") if t]
    rows, load = [], {"before": _load()}
    with tempfile.TemporaryDirectory(prefix="stvo-bench-rev-") as tmp:
        codes = [("working tree", REPO)]
        if args.baseline_rev:
            codes.insert(0, (args.baseline_rev, extract_revision(args.baseline_rev, Path(tmp) / "rev")))
        for rep in range(args.repeats):
            for seq in seqs:
                for thr in threads:
                    for label, src in codes:
                        r = run_child(src, seq, thr, args.profile, args.set,
                                      compare_lookup=args.compare_lookup and src == REPO)
                        r["code"], r["repeat"], r["load"] = label, rep, _load()
                        rows.append(r)
                        print(f"{seq} {label} {thr} thr: {r['fps']:.2f} frames/s wall, {r['frames_per_cpu_s']:.2f} per CPU s, "
                              f"ATE {r['ate']:.4f} m, load {r['load']}", flush=True)
    load["after"] = _load()
    text = table(rows, args.baseline_rev)
    ptext = profile_table(rows)
    ltext = lookup_table(rows)
    print(f"\nload average (1 min) before {load['before']}, after {load['after']}\n")
    print(text)
    if ptext:
        print(ptext)
    if ltext:
        print(ltext)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    from stvo.utils.atomic import write_text_atomic

    write_text_atomic(Path(args.json), json.dumps({"rows": rows, "load": load, "baseline_rev": args.baseline_rev,
                                                    "table": text, "profile_table": ptext,
                                                    "lookup_table": ltext}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main())
