#!/usr/bin/env python
"""Benchmark of the mapping stage (stvo_map.fusion.tsdf): time per keyframe of each step, and map quality.

A synthetic room (:mod:`stvo.data.synthetic`) is rendered with ground-truth depth; every
``--stride``-th frame becomes a keyframe. For each configuration the script times (best of
``--repeats`` after one warm-up, robust to other load on a shared CPU) the consistency filter, the
TSDF integration + mesh extraction, and the whole :func:`stvo_map.fusion.tsdf.fuse_keyframes`, and measures
the F-score at 1 % of the scene extent against the generator's mesh (completeness on its observed part).

Configurations (speed is reported as a ratio to the first, in the same process):

* ``default``: derived voxel (median depth / 64), filter on;
* ``no-filter``: the consistency filter skipped;
* ``fine-voxel``: half the derived voxel size;
* ``2x-res``: the same scene rendered at twice the resolution.

Usage:
    .venv/bin/python scripts/bench_fusion.py               # 160x120 and 320x240, outputs/bench_fusion.json
    .venv/bin/python scripts/bench_fusion.py --quick       # small, 1 repeat
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stvo.data.synthetic import SynthConfig, render_sequence  # noqa: E402
from stvo.utils.atomic import write_text_atomic  # noqa: E402
from stvo.vo.keyframe_set import KeyframeSet  # noqa: E402
from stvo_map.fusion.tsdf import (  # noqa: E402
    VOXEL_PER_MEDIAN_DEPTH,
    FusionConfig,
    consistency_filter,
    extract_mesh,
    fuse_keyframes,
    integrate_tsdf,
    keyframe_depths,
)
from stvo.geom.mesh_types import Mesh  # noqa: E402
from stvo_map.quality.map_metrics import evaluate_map, observed_mesh_samples, scene_extent  # noqa: E402


def keyframes(frames: int, height: int, width: int, stride: int):
    seq = render_sequence(SynthConfig(frames=frames, height=height, width=width, seed=0, noise_sigma=0.0, exposure_variation=0.0))
    idx = np.arange(0, frames, stride)
    d = seq.depths[idx]
    disp = np.where(d > 0, 1.0 / np.maximum(d, 1e-6), 0.0).astype(np.float32)
    kfs = KeyframeSet(
        timestamps=seq.timestamps[idx], frame_index=idx, T_wc=seq.T_wc[idx],
        intrinsics=np.tile(seq.intrinsics, (len(idx), 1)), disps=disp[:, ::8, ::8], disps_up=disp,
        confidence=np.ones_like(disp), images=seq.images[idx],
    )
    return seq, kfs, d


def best_of(fn, repeats: int) -> tuple[float, object]:
    out = fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench(name: str, seq, kfs, depths_gt, cfg: FusionConfig, repeats: int) -> dict:
    depths, valid = keyframe_depths(kfs)
    t_filter, masks = best_of(lambda: consistency_filter(depths, valid, kfs.T_wc, kfs.intrinsics), repeats)
    voxel = cfg.voxel_size or float(np.median(depths[valid])) * VOXEL_PER_MEDIAN_DEPTH
    dmax = float(np.percentile(depths[valid], 98))
    t_tsdf, _ = best_of(
        lambda: extract_mesh(integrate_tsdf(depths, masks, kfs.T_wc, kfs.intrinsics, kfs.images, voxel, cfg.trunc_voxels * voxel, dmax)),
        repeats,
    )
    t_total, result = best_of(lambda: fuse_keyframes(kfs, cfg), repeats)
    gt = Mesh(seq.mesh_vertices, seq.mesh_faces)
    seen = observed_mesh_samples(gt, kfs.T_wc, seq.intrinsics, depths_gt, n=100_000)
    m = evaluate_map(result.mesh, reference_mesh=gt, reference_points=seen, threshold=0.01 * scene_extent(gt.vertices), n_samples=50_000)
    K = len(kfs)
    H, W = kfs.image_size
    return {
        "config": name, "keyframes": K, "size": f"{W}x{H}", "voxel_m": result.voxel_size,
        "filter_ms_per_kf": 1e3 * t_filter / K, "tsdf_ms_per_kf": 1e3 * t_tsdf / K, "total_ms_per_kf": 1e3 * t_total / K,
        "faces": result.stats["faces"], "fscore": m.fscore, "precision": m.precision, "recall": m.recall,
        "accuracy_m": m.accuracy,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="20 frames, 1 repeat")
    ap.add_argument("--out", default="outputs/bench_fusion.json")
    args = ap.parse_args()
    if args.quick:
        args.frames, args.repeats = 20, 1
    quiet = dict(progress=False)
    seq, kfs, d = keyframes(args.frames, 120, 160, args.stride)
    rows = [bench("default", seq, kfs, d, FusionConfig(**quiet), args.repeats)]
    rows.append(bench("no-filter", seq, kfs, d, FusionConfig(filter=False, **quiet), args.repeats))
    rows.append(bench("fine-voxel", seq, kfs, d, FusionConfig(voxel_size=rows[0]["voxel_m"] / 2, **quiet), args.repeats))
    seq2, kfs2, d2 = keyframes(args.frames, 240, 320, args.stride)
    rows.append(bench("2x-res", seq2, kfs2, d2, FusionConfig(**quiet), args.repeats))
    base = rows[0]["total_ms_per_kf"]
    for r in rows:
        r["time_ratio_vs_default"] = r["total_ms_per_kf"] / base
    cols = ["config", "size", "keyframes", "voxel_m", "filter_ms_per_kf", "tsdf_ms_per_kf", "total_ms_per_kf",
            "time_ratio_vs_default", "faces", "fscore", "accuracy_m"]
    print(" | ".join(f"{c:>14s}" for c in cols))
    for r in rows:
        print(" | ".join(f"{r[c]:>14.4g}" if isinstance(r[c], float) else f"{r[c]!s:>14s}" for c in cols))
    write_text_atomic(args.out, json.dumps({"rows": rows, "frames": args.frames, "stride": args.stride}, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
