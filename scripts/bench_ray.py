#!/usr/bin/env python
"""``stvo-map bench`` sequential against the same benchmark through a local Ray: wall time and tables.

Default: the suite ``configs/bench/clips.yaml`` (the shared KITTI 06 + 07, TartanAir P000 and the
7-Scenes clip through the TUM protocol) as ONE command each way, in this order:

1. ``stvo-map bench --suite SUITE --root DATA --out OUT/sequential`` (every VO run in one process,
   one after another, torch's default threads);
2. the same with ``--ray --jobs JOBS --out OUT/ray`` (one local Ray for every run of every
   benchmark, each run a Ray task of one CPU in a Ray worker's interpreter, the longest first);

each as its own ``python -m stvo_map.cli bench`` process (start-up, imports and, for Ray, the local
Ray's start-up and shutdown all counted), with the same environment; then whether every
benchmark's ``bench.md`` (and ``suite.md``) is byte-identical, and the wall-time ratio.
``--separate`` runs one ``stvo-map bench DATASET ROOT`` per benchmark instead (each its own Ray:
what this script measured before the suite existed). The load average before and after each
command is recorded: compare only on an otherwise idle machine. ``--ray-first`` swaps the order.

From the Ray side's ``logs/ray_tasks.json`` it also prints where the wall time went: when Ray was up
and the first run started, the runs' span, their summed seconds, and the CPU-seconds left idle.
Writes ``OUT/bench_ray.json`` and prints the tables.

Usage (on an otherwise idle machine; --runs 3: about 7 minutes on 2 cores, both sides):
    .venv/bin/python scripts/bench_ray.py --runs 3 --out /tmp/bench_ray
    .venv/bin/python scripts/bench_ray.py --separate --only kitti tartanair --runs 3 --out /tmp/bench_ray_sep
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

from stvo.utils.atomic import write_json_atomic  # noqa: E402
from stvo_map.bench.suite import load_suite  # noqa: E402

SHARED = Path(os.environ.get("STVO_SHARED_DATA", REPO.parent / "shared" / "data"))
DEFAULT_SUITE = REPO / "configs" / "bench" / "clips.yaml"
DEFAULT_JOBS = 2  # this machine's cores


def timed(argv: list[str]) -> dict:
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    p = subprocess.run(argv, capture_output=True, text=True, cwd=REPO)
    seconds = time.perf_counter() - t0
    return {"argv": argv, "rc": p.returncode, "seconds": round(seconds, 2), "load_before": [round(v, 2) for v in load0],
            "load_after": [round(v, 2) for v in os.getloadavg()], "stderr_tail": p.stderr[-2000:]}


def timeline(ray_out: Path, jobs: int, wall: float) -> dict | None:
    """Where the Ray side's wall time went, from its logs/ray_tasks.json (seconds from the driver's start)."""
    path = ray_out / "logs" / "ray_tasks.json"
    if not path.is_file():
        return None
    rec = json.loads(path.read_text())
    tasks = [t for t in rec["tasks"] if t.get("started") is not None]
    if not tasks:
        return None
    first = min(t["started"] for t in tasks)
    last_end = max(t["started"] + t["seconds"] for t in tasks)
    busy = sum(t["seconds"] for t in tasks)
    span = last_end - first
    return {"ray_up_s": rec["ray_up"], "first_run_started_s": round(first, 2), "runs_span_s": round(span, 2),
            "runs_done_s": rec["runs_done"], "task_seconds_sum": round(busy, 2),
            "idle_cpu_s_in_span": round(jobs * span - busy, 2), "after_runs_s": round(wall - rec["runs_done"], 2),
            "tasks": [(t["name"], t["started"], t["seconds"]) for t in sorted(tasks, key=lambda t: t["started"])]}


def same_tables(a: Path, b: Path, names: list[str]) -> dict[str, bool]:
    files = [f"{n}/bench.md" for n in names] + (["suite.md"] if (a / "suite.md").exists() else [])
    return {f: (a / f).is_file() and (b / f).is_file() and (a / f).read_bytes() == (b / f).read_bytes() for f in files}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--suite", type=Path, default=DEFAULT_SUITE, help="the benchmarks (default configs/bench/clips.yaml)")
    ap.add_argument("--root", type=Path, default=SHARED, help="the suite's data root (default: the shared data)")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="with --separate: these benchmarks of the suite only")
    ap.add_argument("--separate", action="store_true", help="one stvo-map bench per benchmark (each its own Ray)")
    ap.add_argument("--runs", type=int, default=None, help="runs per sequence (default: the bench default)")
    ap.add_argument("--jobs", type=int, default=DEFAULT_JOBS, help=f"CPUs of the local Ray (default {DEFAULT_JOBS})")
    ap.add_argument("--ray-first", action="store_true", help="run the Ray side before the sequential one")
    ap.add_argument("--bench-args", nargs=argparse.REMAINDER, default=[],
                    help="options added to both stvo-map bench commands (last)")
    args = ap.parse_args()
    entries = load_suite(args.suite, args.root)
    if args.only:
        entries = [e for e in entries if e.name in args.only]
    common = ["--quiet"] + (["--runs", str(args.runs)] if args.runs is not None else []) + list(args.bench_args)
    bench = [sys.executable, "-m", "stvo_map.cli", "bench"]
    if args.separate:  # name -> argv without --out
        groups = {e.name: [*bench, e.dataset, str(e.root), *(["--sequences", *e.sequences] if e.sequences else []),
                           *common] for e in entries}
    else:
        groups = {"suite": [*bench, "--suite", str(args.suite), "--root", str(args.root), *common]}
    rows = []
    for name, argv in groups.items():
        base = args.out / name
        sides = {"sequential": argv + ["--out", str(base / "sequential")],
                 "ray": argv + ["--out", str(base / "ray"), "--ray", "--jobs", str(args.jobs)]}
        got = {}
        for side in (["ray", "sequential"] if args.ray_first else ["sequential", "ray"]):
            print(f"bench_ray: {name} {side}: {' '.join(sides[side])}", file=sys.stderr, flush=True)
            got[side] = timed(sides[side])
            print(f"bench_ray: {name} {side}: exit {got[side]['rc']}, {got[side]['seconds']:.1f} s "
                  f"(load {got[side]['load_before'][0]:.1f} -> {got[side]['load_after'][0]:.1f})", file=sys.stderr,
                  flush=True)
        if args.separate:
            same = {"bench.md": (base / "sequential" / "bench.md").is_file() and
                    (base / "sequential" / "bench.md").read_bytes() == (base / "ray" / "bench.md").read_bytes()}
        else:
            same = same_tables(base / "sequential", base / "ray", [e.name for e in entries])
        rows.append({"name": name, "sequential": got["sequential"], "ray": got["ray"], "same_tables": same,
                     "same_table": all(same.values()),
                     "ratio": round(got["ray"]["seconds"] / got["sequential"]["seconds"], 3),
                     "ray_timeline": timeline(base / "ray", args.jobs, got["ray"]["seconds"])})
    total_seq = sum(r["sequential"]["seconds"] for r in rows)
    total_ray = sum(r["ray"]["seconds"] for r in rows)
    record = {"command": " ".join(sys.argv), "jobs": args.jobs, "rows": rows, "total_sequential_s": round(total_seq, 2),
              "total_ray_s": round(total_ray, 2), "ratio": round(total_ray / total_seq, 3) if total_seq else None,
              "cpus": os.cpu_count()}
    args.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out / "bench_ray.json", record)
    print("| benchmark | sequential s | Ray s | Ray / sequential | same tables | load avg (1 min) seq / Ray |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['name']} | {r['sequential']['seconds']:.1f} | {r['ray']['seconds']:.1f} | {r['ratio']:.2f} | "
              f"{'yes' if r['same_table'] else 'NO: ' + ', '.join(k for k, v in r['same_tables'].items() if not v)} | "
              f"{r['sequential']['load_before'][0]:.1f} / {r['ray']['load_before'][0]:.1f} |")
    if len(rows) > 1 and total_seq:
        print(f"| all | {total_seq:.1f} | {total_ray:.1f} | {total_ray / total_seq:.2f} | "
              f"{'yes' if all(r['same_table'] for r in rows) else 'NO'} | |")
    for r in rows:
        tl = r["ray_timeline"]
        if tl:
            print(f"\n{r['name']} through Ray: up at {tl['ray_up_s']:.1f} s, first run at {tl['first_run_started_s']:.1f} s, "
                  f"runs over {tl['runs_span_s']:.1f} s ({tl['task_seconds_sum']:.1f} task-s, "
                  f"{tl['idle_cpu_s_in_span']:.1f} CPU-s idle in that span), {tl['after_runs_s']:.1f} s after them")
            for n, start, secs in tl["tasks"]:
                print(f"  {start:7.1f} s  {secs:6.1f} s  {n}")
    return 0 if all(r["same_table"] and r["sequential"]["rc"] == 0 == r["ray"]["rc"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
