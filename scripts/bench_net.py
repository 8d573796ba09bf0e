#!/usr/bin/env python
"""Benchmark of one STVONet update iteration: base (DROID-VO), +TPM, +SAM, full STVO.

For each resolution (240x320, 384x512) and edge count (24, 48) the script builds a keyframe window
of random images, extracts features once (shared by the variants, whose base weights are identical)
and times one update iteration = correlation lookup + ``STVONet.update`` (TPM states carried, SAM
on the per-frame inverse depth, gates opened as in a trained model), inference mode. Variants are
interleaved and the best of ``--repeats`` runs is kept (robust to other load on a shared CPU); on
CUDA one warm-up iteration precedes. It reports the time ratio against the base in the same process
(the paper: STVO 7.3 vs DROID-VO 9.8 FPS, i.e. +34% time per frame), and the
peak memory of the iteration above what was allocated before it (CUDA: ``max_memory_allocated``;
CPU: peak resident set size after ``malloc_trim``, reset through ``/proc/self/clear_refs``).

Usage:
    .venv/bin/python scripts/bench_net.py                 # full table, outputs/bench_net.json
    .venv/bin/python scripts/bench_net.py --quick         # 240x320, 24 edges, 1 repeat
    .venv/bin/python scripts/bench_net.py --device cuda --out outputs/bench_net_cuda.json
"""
from __future__ import annotations

import argparse
import ctypes
import json
import platform
import re
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stvo.net.corr import coords_grid  # noqa: E402
from stvo.net.stvonet import STVOConfig, STVONet, motion_input  # noqa: E402
from stvo.utils.atomic import write_text_atomic  # noqa: E402
from stvo.utils.device import pick_device  # noqa: E402

VARIANTS = {  # name -> (tpm, sam)
    "base": (False, False),
    "+TPM": (True, False),
    "+SAM": (False, True),
    "full": (True, True),
}
RESOLUTIONS = ((240, 320), (384, 512))
EDGE_COUNTS = (24, 48)
OUTGOING_PER_FRAME = 4  # DROID frontend: radius-2 proximity edges in both directions ~ 4 per keyframe
MAX_FRAME_GAP = 3
GATE_VALUE = 0.1  # opened SAM alphas / TPM rows: a trained model's cost, not the zero-gate shortcut
SEED = 0


def edge_list(num_edges: int):
    """``num_edges`` proximity edges over ``num_edges / 4 + 1`` frames (nearest first)."""
    n = num_edges // OUTGOING_PER_FRAME + 1
    pairs = sorted(((abs(i - j), i, j) for i in range(n) for j in range(n) if 0 < abs(i - j) <= MAX_FRAME_GAP))
    pairs = pairs[:num_edges]
    ii = torch.tensor([p[1] for p in pairs])
    jj = torch.tensor([p[2] for p in pairs])
    return n, ii, jj


def _load_libc():
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


_LIBC = _load_libc()


def _rss_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        return int(re.search(field + r":\s+(\d+)", f.read()).group(1))


class PeakMemory:
    """Peak memory (MB) used above the level at entry."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.peak_mb = float("nan")

    def __enter__(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self.base = torch.cuda.memory_allocated(self.device)
        elif Path("/proc/self/clear_refs").exists():
            if _LIBC is not None:
                _LIBC.malloc_trim(0)  # give cached free heap back, so RSS = live memory at entry
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")  # resets VmHWM to the current RSS
            self.base = _rss_kb("VmRSS") * 1024
        else:
            self.base = None
        return self

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.peak_mb = (torch.cuda.max_memory_allocated(self.device) - self.base) / 2**20
        elif self.base is not None:
            self.peak_mb = (_rss_kb("VmHWM") * 1024 - self.base) / 2**20
        return False


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _models(device: torch.device) -> dict[str, STVONet]:
    """The four variants; the same seed gives them identical base (DROID) parameters."""
    models = {}
    for name, (tpm, sam) in VARIANTS.items():
        torch.manual_seed(SEED)
        m = STVONet(STVOConfig(tpm=tpm, sam=sam)).to(device).eval()
        with torch.no_grad():
            if m.sam is not None:
                m.sam.alpha_c.fill_(GATE_VALUE)
                m.sam.alpha_f.fill_(GATE_VALUE)
            if m.tpm is not None:
                m.tpm.encoder.conv2.weight.normal_(0, GATE_VALUE / 10)
        models[name] = m
    return models


def bench_config(models: dict[str, STVONet], hw: tuple[int, int], num_edges: int, device: torch.device,
                 repeats: int, warmup: bool, memory_light: bool) -> list[dict]:
    """Time one update iteration of every variant on the same window, variants interleaved."""
    n, ii, jj = edge_list(num_edges)
    ii, jj = ii.to(device), jj.to(device)
    H, W = hw
    h, w = H // 8, W // 8
    g = torch.Generator().manual_seed(SEED)
    images = (torch.rand(n, 3, H, W, generator=g) * 255).to(device)
    disps = (torch.rand(n, h, w, generator=g) + 0.5).to(device)
    base = models["base"]
    with torch.no_grad():
        feats = base.extract_features(images)  # shared by all variants (identical base weights)
        corr_fn = base.correlation(feats.fmaps, memory_light=memory_light)
        coords0 = coords_grid(h, w, device=device)
        coords1 = coords0 + torch.randn(num_edges, h, w, 2, generator=g).to(device)
        target = coords1 + 0.5 * torch.randn(num_edges, h, w, 2, generator=g).to(device)
        motion = motion_input(coords0, coords1, target)
        net, inp = feats.net[ii], feats.inp[ii]
        corr_fn(coords1, ii, jj)  # build the pyramid of this edge set outside the timing
        states = {name: m.empty_states(h, w, device=device) for name, m in models.items()}
        if warmup:  # one untimed iteration per variant (kernel selection; fills the TPM states)
            for name, m in models.items():
                states[name] = m.update(net, inp, corr_fn(coords1, ii, jj), motion, ii, jj, states=states[name],
                                        sam_disps=disps, num_frames=n).states
        times = {k: [] for k in models}
        times_update = {k: [] for k in models}
        cpu = {k: [] for k in models}
        cpu_update = {k: [] for k in models}
        peak = {}
        for _ in range(repeats):
            for name, m in models.items():
                with PeakMemory(device) as mem:
                    _sync(device)
                    t0, c0 = time.perf_counter(), time.process_time()
                    corr = corr_fn(coords1, ii, jj)
                    _sync(device)
                    t1, c1 = time.perf_counter(), time.process_time()
                    out = m.update(net, inp, corr, motion, ii, jj, states=states[name], sam_disps=disps, num_frames=n)
                    _sync(device)
                    t2, c2 = time.perf_counter(), time.process_time()
                    del out, corr
                times[name].append(t2 - t0)
                times_update[name].append(t2 - t1)
                cpu[name].append(c2 - c0)
                cpu_update[name].append(c2 - c1)
                peak[name] = max(peak.get(name, 0.0), mem.peak_mb)
    rows = []
    for name, m in models.items():
        rows.append({
            "variant": name, "height": H, "width": W, "edges": num_edges, "frames": n,
            "iter_ms": 1000 * min(times[name]), "iter_ms_median": 1000 * statistics.median(times[name]),
            "update_ms": 1000 * min(times_update[name]), "peak_step_mb": peak[name],
            "iter_cpu_ms": 1000 * min(cpu[name]), "update_cpu_ms": 1000 * min(cpu_update[name]),
            "params_m": sum(p.numel() for p in m.parameters()) / 1e6,
        })
    # ratios: wall time on CUDA; process CPU time on CPU (insensitive to other processes on a shared machine)
    key, ukey = ("iter_ms", "update_ms") if device.type == "cuda" else ("iter_cpu_ms", "update_cpu_ms")
    for r in rows:
        r["time_vs_base"] = r[key] / rows[0][key]
        r["update_vs_base"] = r[ukey] / rows[0][ukey]
        r["ratio_basis"] = "wall" if device.type == "cuda" else "process_cpu_time"
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None, help="cpu | cuda | auto (default: CUDA when present)")
    ap.add_argument("--out", default="outputs/bench_net.json", help="JSON output path")
    ap.add_argument("--quick", action="store_true", help="240x320, 24 edges, 1 repeat")
    ap.add_argument("--repeats", type=int, default=None, help="timed repeats per variant, interleaved (default 5 CUDA / 1 CPU)")
    ap.add_argument("--warmup", action="store_true", help="an untimed warm-up iteration per variant on CPU too (always on CUDA)")
    ap.add_argument("--memory-light", action="store_true", help="on-demand correlation instead of the pyramid")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = ap.parse_args(argv)
    device = pick_device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    repeats = args.repeats or (5 if device.type == "cuda" else 1)
    resolutions = RESOLUTIONS[:1] if args.quick else RESOLUTIONS
    edge_counts = EDGE_COUNTS[:1] if args.quick else EDGE_COUNTS
    warmup = device.type == "cuda" or args.warmup
    models = _models(device)
    rows = []
    for hw in resolutions:
        for e in edge_counts:
            for r in bench_config(models, hw, e, device, repeats, warmup, args.memory_light):
                rows.append(r)
                print(f"{hw[0]}x{hw[1]} E={e:2d} {r['variant']:5s}: iter {r['iter_ms']:8.1f} ms wall, {r['iter_cpu_ms']:8.1f} ms cpu "
                      f"(x{r['time_vs_base']:.2f})  update x{r['update_vs_base']:.2f}  peak {r['peak_step_mb']:7.1f} MB", flush=True)
    print()
    basis = rows[0]["ratio_basis"]
    print(f"ratios vs base by {basis}; peak = memory of one iteration above the level before it")
    print(f"{'res':>8} {'edges':>5} {'variant':>7} {'wall ms':>9} {'cpu ms':>9} {'iter/base':>9} {'update/base':>11} {'peak MB':>8}")
    for r in rows:
        print(f"{r['height']}x{r['width']:<4} {r['edges']:5d} {r['variant']:>7} {r['iter_ms']:9.1f} {r['iter_cpu_ms']:9.1f} "
              f"{r['time_vs_base']:9.2f} {r['update_vs_base']:11.2f} {r['peak_step_mb']:8.1f}")
    full = [r["time_vs_base"] for r in rows if r["variant"] == "full"]
    print(f"\nTPM+SAM overhead over base per update iteration: {100 * (statistics.mean(full) - 1):+.0f}% "
          f"(range {100 * (min(full) - 1):+.0f}% .. {100 * (max(full) - 1):+.0f}%); paper: 9.8 -> 7.3 FPS = +34% time per frame")
    result = {
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or platform.machine(),
        "torch": torch.__version__, "threads": torch.get_num_threads(), "repeats": repeats,
        "memory_light_corr": args.memory_light, "rows": rows,
        "full_overhead_mean": statistics.mean(full) - 1,
    }
    write_text_atomic(args.out, json.dumps(result, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
