#!/usr/bin/env python
"""Benchmark of the synthetic RGB-D generator (``stvo.data.synthetic``) at 320x240.

For each scene / trajectory / option set it measures

* ``build``: scene layout + textures + renderer tables (once per sequence),
* ``frames/s``: rendering (RGB + depth + poses), end to end minus ``build``, with 1 and with
  ``RENDER_THREADS`` worker threads,
* ``cpu ms/frame``: process CPU time per frame (all threads, single-worker run; less sensitive
  to other load than wall time) and ``1000 / cpu ms`` = frames/s one idle core would give,
* the baseline in the same process: Open3D ``cast_rays`` alone on the same rays (the floor any
  ray-casting renderer pays), and the ratio render time / ray-casting time.

Timings are the best of ``--repeats`` runs (robust to other load on a shared CPU). The target
is >= 20 frames/s on the 2-core development machine.

Usage:
    .venv/bin/python scripts/bench_synth.py                # full table, outputs/bench_synth.json
    .venv/bin/python scripts/bench_synth.py --quick        # one config, 1 repeat
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stvo.data.synthetic import RENDER_THREADS, SynthConfig, build, render_sequence  # noqa: E402
from stvo.utils.atomic import write_text_atomic  # noqa: E402

TARGET_FPS = 20.0  # the generator's target: at least 20 frames/s at 320x240 on 2 cores
CONFIGS = [  # (label, SynthConfig overrides)
    ("room handheld", dict(scene="room", trajectory="handheld")),
    ("corridor forward", dict(scene="corridor", trajectory="forward")),
    ("room rotation", dict(scene="room", trajectory="rotation")),
    ("room pause", dict(scene="room", trajectory="pause")),
    ("room handheld, no noise/exposure", dict(noise_sigma=0.0, exposure_variation=0.0)),
    ("room handheld, motion blur 3", dict(motion_blur=3)),
]


def best_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def raycast_only(cfg: SynthConfig, repeats: int) -> float:
    """Seconds per frame of ``cast_rays`` alone for the sequence's poses (same scene and rays)."""
    _, renderer, traj, _ = build(cfg)
    T = traj(np.arange(cfg.frames) / cfg.fps)
    rays = []
    for P in T:
        r = np.empty((len(renderer.dirs_cam), 6), np.float32)
        r[:, :3] = P[:3, 3]
        R = P[:3, :3].astype(np.float32)
        r[:, 3:] = renderer._dx[:, None] * R[:, 0] + renderer._dy[:, None] * R[:, 1] + R[:, 2]
        rays.append(o3d.core.Tensor(r))

    def run():
        for r in rays:
            renderer.rc.cast_rays(r)

    return best_of(run, repeats) / cfg.frames


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="first config only, 1 repeat, 30 frames")
    ap.add_argument("--out", default="outputs/bench_synth.json", help="JSON output path")
    args = ap.parse_args()
    configs = CONFIGS[:1] if args.quick else CONFIGS
    repeats = 1 if args.quick else args.repeats
    frames = 30 if args.quick else args.frames
    rows = []
    for label, over in configs:
        cfg = SynthConfig(frames=frames, height=240, width=320, seed=0, **over)
        render_sequence(SynthConfig(**{**cfg.__dict__, "frames": 2}))  # warm-up (imports, caches)
        t_build = best_of(lambda: build(cfg), repeats)
        res = {"config": label, "build_s": t_build}
        for w in sorted({1, RENDER_THREADS}):
            total = best_of(lambda: render_sequence(cfg, workers=w), repeats)
            res[f"fps_{w}thread"] = frames / max(total - t_build, 1e-9)
        c0 = time.process_time()
        build(cfg)
        c1 = time.process_time()
        render_sequence(cfg, workers=1)
        res["cpu_ms_per_frame"] = 1000 * (time.process_time() - c1 - (c1 - c0)) / frames  # without build
        res["fps_per_idle_core"] = 1000.0 / res["cpu_ms_per_frame"]  # CPU-bound rate on one free core
        t_cast = raycast_only(cfg, repeats)
        res["raycast_fps"] = 1.0 / t_cast
        res["render_over_raycast"] = res["raycast_fps"] / res[f"fps_{RENDER_THREADS}thread"]
        rows.append(res)
    head = (f"{'config':36s} {'build s':>8s} {'fps 1 thr':>10s} {f'fps {RENDER_THREADS} thr':>10s} "
            f"{'cpu ms/frame':>13s} {'raycast fps':>12s} {'x raycast':>10s}")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['config']:36s} {r['build_s']:8.2f} {r['fps_1thread']:10.1f} {r[f'fps_{RENDER_THREADS}thread']:10.1f} "
              f"{r['cpu_ms_per_frame']:13.1f} {r['raycast_fps']:12.1f} {r['render_over_raycast']:10.2f}")
    best = max(rows[0]["fps_1thread"], rows[0][f"fps_{RENDER_THREADS}thread"])
    per_core = rows[0]["fps_per_idle_core"]
    print(f"\nroom handheld 320x240: {best:.1f} frames/s measured (target >= {TARGET_FPS:.0f}: "
          f"{'met' if best >= TARGET_FPS else 'NOT met'}) with load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} CPUs; CPU time {rows[0]['cpu_ms_per_frame']:.1f} ms/frame = {per_core:.1f} frames/s "
          f"per idle core")
    result = {
        "benchmark": "synthetic generator 320x240",
        "frames": frames,
        "repeats": repeats,
        "target_fps": TARGET_FPS,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "load_average": os.getloadavg()},
        "rows": rows,
    }
    write_text_atomic(args.out, json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
