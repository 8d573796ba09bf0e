#!/usr/bin/env python
"""``stvo-map bench`` sequential against the same benchmark through a local Ray: wall time and tables.

For every benchmark below (default: the shared KITTI 06 + 07, TartanAir P000 and the 7-Scenes clip
through the TUM protocol), in one process on this machine, one after the other:

1. ``stvo-map bench DATASET ROOT [--sequences ...] --out OUT/<name>/sequential`` (every VO run in
   one process, one after another);
2. the same with ``--ray --jobs JOBS --out OUT/<name>/ray`` (every VO run a Ray task of one CPU,
   run in the Ray worker's interpreter);

each as its own ``python -m stvo_map.cli bench`` process (start-up, imports and, for Ray, the local
Ray's start-up and shutdown all counted), with the same environment; then whether ``bench.md`` is
byte-identical and the wall-time ratio. The load average before and after each command is recorded:
compare only on an otherwise idle machine. Order: sequential then Ray per benchmark (``--ray-first``
swaps it). Writes ``OUT/bench_ray.json`` and prints one table.

Usage:
    .venv/bin/python scripts/bench_ray.py --out /tmp/bench_ray
    .venv/bin/python scripts/bench_ray.py --only kitti tartanair --runs 3 --out /tmp/bench_ray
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

SHARED = Path(os.environ.get("STVO_SHARED_DATA", REPO.parent / "shared" / "data"))
# name -> (dataset protocol, root under the shared data, sequences (None: the protocol's default list))
BENCHMARKS = {
    "kitti": ("kitti", "kitti", ["06", "07"]),
    "tartanair": ("tartanair", "tartanair", None),
    "7scenes": ("tum", "7scenes", ["seq_0000_0399"]),
}
DEFAULT_JOBS = 2  # this machine's cores


def bench_argv(name: str, out: Path, args) -> list[str]:
    dataset, root, seqs = BENCHMARKS[name]
    argv = [sys.executable, "-m", "stvo_map.cli", "bench", dataset, str(SHARED / root), "--quiet", "--out", str(out)]
    if seqs:
        argv += ["--sequences", *seqs]
    if args.runs is not None:
        argv += ["--runs", str(args.runs)]
    return argv + list(args.bench_args)


def timed(argv: list[str]) -> dict:
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    p = subprocess.run(argv, capture_output=True, text=True, cwd=REPO)
    seconds = time.perf_counter() - t0
    return {"argv": argv, "rc": p.returncode, "seconds": round(seconds, 2), "load_before": [round(v, 2) for v in load0],
            "load_after": [round(v, 2) for v in os.getloadavg()], "stderr_tail": p.stderr[-2000:]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--only", nargs="+", choices=list(BENCHMARKS), default=list(BENCHMARKS))
    ap.add_argument("--runs", type=int, default=None, help="runs per sequence (default: the bench default)")
    ap.add_argument("--jobs", type=int, default=DEFAULT_JOBS, help=f"CPUs of the local Ray (default {DEFAULT_JOBS})")
    ap.add_argument("--ray-first", action="store_true", help="run the Ray side before the sequential one")
    ap.add_argument("--bench-args", nargs=argparse.REMAINDER, default=[],
                    help="options added to both stvo-map bench commands (last)")
    args = ap.parse_args()
    rows = []
    for name in args.only:
        base = args.out / name
        seq_argv = bench_argv(name, base / "sequential", args)
        ray_argv = bench_argv(name, base / "ray", args) + ["--ray", "--jobs", str(args.jobs)]
        order = [("ray", ray_argv), ("sequential", seq_argv)] if args.ray_first else \
            [("sequential", seq_argv), ("ray", ray_argv)]
        got = {}
        for side, argv in order:
            print(f"bench_ray: {name} {side}: {' '.join(argv)}", file=sys.stderr, flush=True)
            got[side] = timed(argv)
            print(f"bench_ray: {name} {side}: exit {got[side]['rc']}, {got[side]['seconds']:.1f} s "
                  f"(load {got[side]['load_before'][0]:.1f} -> {got[side]['load_after'][0]:.1f})", file=sys.stderr,
                  flush=True)
        md = [(base / side / "bench.md") for side in ("sequential", "ray")]
        same = all(p.is_file() for p in md) and md[0].read_bytes() == md[1].read_bytes()
        rows.append({"name": name, "sequential": got["sequential"], "ray": got["ray"], "same_table": same,
                     "ratio": round(got["ray"]["seconds"] / got["sequential"]["seconds"], 3)})
    total_seq = sum(r["sequential"]["seconds"] for r in rows)
    total_ray = sum(r["ray"]["seconds"] for r in rows)
    record = {"command": " ".join(sys.argv), "jobs": args.jobs, "rows": rows, "total_sequential_s": round(total_seq, 2),
              "total_ray_s": round(total_ray, 2), "ratio": round(total_ray / total_seq, 3) if total_seq else None,
              "cpus": os.cpu_count()}
    args.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out / "bench_ray.json", record)
    print("| benchmark | sequential s | Ray s | Ray / sequential | same bench.md | load avg (1 min) seq / Ray |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['name']} | {r['sequential']['seconds']:.1f} | {r['ray']['seconds']:.1f} | {r['ratio']:.2f} | "
              f"{'yes' if r['same_table'] else 'NO'} | {r['sequential']['load_before'][0]:.1f} / "
              f"{r['ray']['load_before'][0]:.1f} |")
    if total_seq:
        print(f"| all | {total_seq:.1f} | {total_ray:.1f} | {total_ray / total_seq:.2f} | "
              f"{'yes' if all(r['same_table'] for r in rows) else 'NO'} | |")
    return 0 if all(r["same_table"] and r["sequential"]["rc"] == 0 == r["ray"]["rc"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
