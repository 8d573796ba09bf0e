#!/usr/bin/env python
"""Benchmark of the dense BA (stvo.geom.ba): Schur-complement solve vs the dense full-system baseline.

For windows of 8 / 16 / 25 keyframes, 24 / 48 / 96 edges and inverse-depth grids 30x40 and 48x64
(the 1/8 resolution of 240x320 and 384x512 images) the script builds a random problem (poses along a
line with small rotations, inverse depths in [0.2, 1], targets = induced coordinates + 0.5 px noise,
weights in [0, 1], eta = 1e-3; first two poses fixed, DROID-style proximity edges nearest first;
float32, one torch thread by default) and
times one BA iteration (linearisation + solve + update), the best of ``--repeats`` runs after one
warm-up (robust to other load on a shared CPU), for:

* ``schur``: :func:`stvo.geom.ba.dense_ba` (reduced camera system, what the VO uses);
* ``dense``: :func:`stvo.geom.ba.dense_ba_full_system`, the full un-reduced normal equations
  (poses + every inverse depth) assembled as one dense matrix and Cholesky-factorised. Its memory
  grows with ``n^2`` and its time with ``n^3`` (``n = 6 P + M h w``); it is skipped, with the reason,
  above ``--dense-max-gb`` (estimated ``2 n^2`` matrix bytes) or ``--dense-max-vars`` (time), and the
  table then shows an ``n^3`` extrapolation from the largest measured dense run, marked ``~``.

Peak memory is the growth of the process during one iteration above what was allocated before it:
CUDA: ``torch.cuda.max_memory_allocated`` minus ``memory_allocated``; CPU: peak resident set size
(``VmHWM``, reset through ``/proc/self/clear_refs``) minus the resident size before the run. On CPU the
script re-executes itself with ``MALLOC_MMAP_THRESHOLD_=65536`` so that large tensors are mmapped and
returned to the OS when freed, which makes the resident size follow torch's live tensors
(``tracemalloc`` does not see torch's allocations). Without ``/proc`` it falls back to ``ru_maxrss``
deltas, which only show growth beyond the earlier peak (noted in the JSON).

Usage:
    .venv/bin/python scripts/bench_ba.py                 # full table, outputs/bench_ba.json
    .venv/bin/python scripts/bench_ba.py --quick         # 2 small configurations, 1 repeat
    .venv/bin/python scripts/bench_ba.py --configs 16:24:30x40 --dense-max-vars 20000   # one row
    .venv/bin/python scripts/bench_ba.py --device cuda --out outputs/bench_ba_cuda.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stvo.geom import ba, lie  # noqa: E402
from stvo.geom import projective  # noqa: E402
from stvo.utils.atomic import write_text_atomic  # noqa: E402
from stvo.utils.device import pick_device  # noqa: E402

WINDOWS = (8, 16, 25)
EDGE_COUNTS = (24, 48, 96)
GRIDS = ((30, 40), (48, 64))
QUICK = [(8, 24, (30, 40)), (16, 48, (30, 40))]
HEADLINE = (25, 48, (48, 64))  # the configuration quoted in the closing note
FIXED_POSES = 2  # DROID training: the first two poses are held (gauge)
ETA = 1e-3  # ~ DROID frontend damping 0.2 * eta + 1e-7
NOISE_PX = 0.5
MMAP_ENV = "MALLOC_MMAP_THRESHOLD_"
MMAP_THRESHOLD = "65536"
SEED = 0


# ----------------------------------------------------------------------------------------------
# problem
# ----------------------------------------------------------------------------------------------
def edge_list(n_frames: int, n_edges: int):
    """The ``n_edges`` nearest directed pairs, as DROID's proximity edges.

    Ordered by ``|i - j|``, forward edges before backward ones, then ``i``: 24 edges over 25 frames
    form a chain that still touches every frame.
    """
    pairs = sorted((abs(i - j), i > j, i, j) for i in range(n_frames) for j in range(n_frames) if i != j)
    pairs = [(p[0], p[2], p[3]) for p in pairs]
    if n_edges > len(pairs):
        return None
    pairs = pairs[:n_edges]
    return torch.tensor([p[1] for p in pairs]), torch.tensor([p[2] for p in pairs])


def make_problem(n_frames, n_edges, hw, dtype, device):
    g = torch.Generator().manual_seed(SEED)
    h, w = hw
    xi = torch.zeros(n_frames, 6, dtype=torch.float64)
    xi[:, 0] = -0.1 * torch.arange(n_frames, dtype=torch.float64)  # sideways motion
    xi[:, 3:] = 0.02 * torch.randn(n_frames, 3, generator=g, dtype=torch.float64)
    poses = lie.exp(xi)
    disps = 0.2 + 0.8 * torch.rand(n_frames, h, w, generator=g, dtype=torch.float64)
    K = torch.tensor([[0.8 * w, 0.8 * w, (w - 1) / 2, (h - 1) / 2]], dtype=torch.float64).expand(n_frames, 4)
    edges = edge_list(n_frames, n_edges)
    if edges is None:
        return None
    ii, jj = edges
    targets = projective.reproject(poses, disps, K, ii, jj).coords
    targets = targets + NOISE_PX * torch.randn(targets.shape, generator=g, dtype=torch.float64)
    weights = torch.rand(targets.shape, generator=g, dtype=torch.float64)
    eta = torch.full((n_frames, h, w), ETA, dtype=torch.float64)
    # start from perturbed depths so that every iteration does real work
    disps0 = disps * (1 + 0.1 * torch.randn(disps.shape, generator=g, dtype=torch.float64)).clamp(min=0.5)

    def to(t):
        return t.to(device=device, dtype=dtype if t.is_floating_point() else t.dtype)

    return dict(poses=to(poses), disps=to(disps0), K=to(K.contiguous()), targets=to(targets),
                weights=to(weights), eta=to(eta), ii=ii.to(device), jj=jj.to(device))


def n_full_vars(n_frames, n_edges, hw) -> int:
    """Unknowns of the un-reduced system: 6 per free pose + one per pixel of each source frame."""
    edges = edge_list(n_frames, n_edges)
    n_sources = int(torch.unique(edges[0]).numel())
    return 6 * (n_frames - FIXED_POSES) + n_sources * hw[0] * hw[1]


# ----------------------------------------------------------------------------------------------
# measurement
# ----------------------------------------------------------------------------------------------
def _proc_kib(field: str):
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


class MemoryMeter:
    """Peak memory growth of one call (see the module docstring for what is measured)."""

    def __init__(self, device: torch.device):
        self.device = device
        self.cpu_method = "VmHWM-VmRSS (clear_refs)" if _reset_peak() else "ru_maxrss delta"

    @property
    def method(self) -> str:
        if self.device.type == "cuda":
            return "torch.cuda.max_memory_allocated - memory_allocated"
        return self.cpu_method

    def measure(self, fn):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            base = torch.cuda.memory_allocated(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            fn()
            torch.cuda.synchronize(self.device)
            return (torch.cuda.max_memory_allocated(self.device) - base) / 2**20
        if self.cpu_method.startswith("VmHWM"):
            _reset_peak()
            base = _proc_kib("VmRSS")
            fn()
            return (_proc_kib("VmHWM") - base) / 1024
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        fn()
        return (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024


def time_iteration(fn, device, repeats: int, warmup: bool) -> float:
    """Best wall time (s) of ``fn`` over ``repeats`` runs."""
    if warmup:
        fn()
    best = float("inf")
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        best = min(best, time.perf_counter() - t)
    return best


def run_config(n_frames, n_edges, hw, args, device, dtype, meter, dense_ref):
    prob = make_problem(n_frames, n_edges, hw, dtype, device)
    row = dict(window=n_frames, edges=n_edges, grid=f"{hw[0]}x{hw[1]}")
    if prob is None:
        row["skipped"] = f"{n_edges} edges > {n_frames * (n_frames - 1)} directed frame pairs"
        return row
    n = n_full_vars(n_frames, n_edges, hw)
    row["n_full"] = n
    call = (prob["poses"], prob["disps"], prob["K"], prob["targets"], prob["weights"], prob["eta"],
            prob["ii"], prob["jj"], FIXED_POSES, n_frames)

    def schur():
        with torch.no_grad():
            ba.dense_ba(*call, iters=1)

    def dense():
        with torch.no_grad():
            ba.dense_ba_full_system(*call, iters=1)

    row["schur_ms"] = 1e3 * time_iteration(schur, device, args.repeats, warmup=True)
    row["schur_peak_mb"] = meter.measure(schur)
    itemsize = torch.finfo(dtype).bits // 8
    dense_gb = 2 * n * n * itemsize / 1e9
    if dense_gb > args.dense_max_gb:
        row["dense_skipped"] = f"full matrix ~{dense_gb:.1f} GB > --dense-max-gb {args.dense_max_gb}"
    elif n > args.dense_max_vars:
        row["dense_skipped"] = f"n = {n} unknowns > --dense-max-vars {args.dense_max_vars} (time ~ n^3)"
    else:
        row["dense_ms"] = 1e3 * time_iteration(dense, device, max(1, args.dense_repeats), warmup=False)
        row["dense_peak_mb"] = meter.measure(dense)
        row["speedup"] = row["dense_ms"] / row["schur_ms"]
        if dense_ref.get("n", 0) < n:
            dense_ref.update(n=n, ms=row["dense_ms"])
    return row


def extrapolate(rows, dense_ref):
    """``n^3`` estimate of skipped dense runs from the largest measured one (marked as estimates)."""
    if not dense_ref:
        return
    for r in rows:
        if "dense_skipped" in r:
            r["dense_ms_estimate_n3"] = dense_ref["ms"] * (r["n_full"] / dense_ref["n"]) ** 3
            r["speedup_estimate_n3"] = r["dense_ms_estimate_n3"] / r["schur_ms"]


def linearity(rows):
    """Schur time per edge for each (window, grid): constant per-edge cost = linear growth."""
    out = []
    for n_frames in WINDOWS:
        for hw in GRIDS:
            g = f"{hw[0]}x{hw[1]}"
            sel = [r for r in rows if r["window"] == n_frames and r["grid"] == g and "schur_ms" in r]
            if len(sel) >= 2:
                sel.sort(key=lambda r: r["edges"])
                out.append(dict(window=n_frames, grid=g, edges=[r["edges"] for r in sel],
                                ms_per_edge=[r["schur_ms"] / r["edges"] for r in sel],
                                time_ratio_vs_fewest=[r["schur_ms"] / sel[0]["schur_ms"] for r in sel],
                                edge_ratio_vs_fewest=[r["edges"] / sel[0]["edges"] for r in sel]))
    return out


def print_table(rows):
    hdr = f"{'kf':>3} {'edges':>5} {'grid':>6} {'n_full':>7} {'schur ms':>9} {'MB':>7} {'dense ms':>11} {'MB':>8} {'dense/schur':>11}"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        if "skipped" in r:
            print(f"{r['window']:>3} {r['edges']:>5} {r['grid']:>6}  skipped: {r['skipped']}")
            continue
        if "dense_ms" in r:
            dense = f"{r['dense_ms']:>11.1f} {r['dense_peak_mb']:>8.1f} {r['speedup']:>10.1f}x"
        elif "dense_ms_estimate_n3" in r:
            dense = f"{'~%.3g' % r['dense_ms_estimate_n3']:>11} {'-':>8} {'~%.3g' % r['speedup_estimate_n3']:>10}x"
        else:
            dense = f"{'-':>11} {'-':>8} {'-':>11}"
        print(f"{r['window']:>3} {r['edges']:>5} {r['grid']:>6} {r['n_full']:>7} {r['schur_ms']:>9.1f} "
              f"{r['schur_peak_mb']:>7.1f} {dense}")
    for r in rows:
        if "dense_skipped" in r:
            print(f"  dense skipped at {r['window']} kf / {r['edges']} edges / {r['grid']}: {r['dense_skipped']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda[:N]")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--out", default="outputs/bench_ba.json", help="JSON output path")
    ap.add_argument("--quick", action="store_true", help="two small configurations, one repeat")
    ap.add_argument("--configs", default=None,
                    help="comma-separated KF:EDGES:HxW list instead of the full table, e.g. 16:24:30x40")
    ap.add_argument("--repeats", type=int, default=3, help="timed Schur iterations (best is kept)")
    ap.add_argument("--dense-repeats", type=int, default=1, help="timed dense-baseline iterations")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads (0: torch's default). 1 by default: on a shared 2-core "
                         "CPU two threads made small BA iterations up to 20x slower here")
    ap.add_argument("--dense-max-gb", type=float, default=3.0, help="skip the dense baseline above this")
    ap.add_argument("--dense-max-vars", type=int, default=10000,
                    help="skip the dense baseline above this many unknowns (time ~ n^3)")
    args = ap.parse_args(argv)
    device = pick_device(args.device)
    if device.type == "cpu" and os.environ.get(MMAP_ENV) != MMAP_THRESHOLD and argv is None:
        # make freed tensors leave the resident set (see the module docstring), then start again
        env = dict(os.environ, **{MMAP_ENV: MMAP_THRESHOLD})
        os.execve(sys.executable, [sys.executable, *sys.argv], env)
    dtype = getattr(torch, args.dtype)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.configs:
        configs = []
        for item in args.configs.split(","):
            kf, e, grid = item.split(":")
            gh, gw = grid.lower().split("x")
            configs.append((int(kf), int(e), (int(gh), int(gw))))
    elif args.quick:
        args.repeats = 1
        configs = QUICK
    else:
        configs = [(n, e, hw) for hw in GRIDS for n in WINDOWS for e in EDGE_COUNTS]
    meter = MemoryMeter(device)
    rows, dense_ref = [], {}
    t_start = time.perf_counter()
    for n_frames, n_edges, hw in configs:
        rows.append(run_config(n_frames, n_edges, hw, args, device, dtype, meter, dense_ref))
        r = rows[-1]
        print(f"  {n_frames} kf / {n_edges} edges / {hw[0]}x{hw[1]}: "
              + (r.get("skipped") or f"schur {r['schur_ms']:.1f} ms" + (f", dense {r['dense_ms']:.0f} ms" if "dense_ms" in r else "")),
              flush=True)
    extrapolate(rows, dense_ref)
    print()
    print_table(rows)
    lin = linearity(rows)
    for entry in lin:
        print(f"  linearity {entry['window']} kf {entry['grid']}: edges x{entry['edge_ratio_vs_fewest'][-1]:.0f} "
              f"-> time x{entry['time_ratio_vs_fewest'][-1]:.2f}; ms/edge "
              + ", ".join(f"{v:.2f}" for v in entry["ms_per_edge"]))
    headline = next((r for r in rows if (r["window"], r["edges"], r["grid"]) ==
                     (HEADLINE[0], HEADLINE[1], f"{HEADLINE[2][0]}x{HEADLINE[2][1]}")), None)
    result = dict(
        benchmark="dense BA: Schur complement vs dense full system, one iteration",
        device=str(device), device_name=torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor(),
        torch=torch.__version__, threads=torch.get_num_threads(), dtype=args.dtype,
        memory_method=meter.method, timing="best of repeats, one warm-up (Schur); dense: best of --dense-repeats",
        fixed_poses=FIXED_POSES, eta=ETA, rows=rows, linearity=lin, headline=headline,
        total_s=time.perf_counter() - t_start,
    )
    write_text_atomic(args.out, json.dumps(result, indent=2))
    print(f"wrote {args.out} ({result['total_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
