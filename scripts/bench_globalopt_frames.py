#!/usr/bin/env python
"""The global bundle adjustment with and without the ordinary frames, on one finished run folder.

Reads what ``stvo-map run`` wrote (``trajectory_vo_tum.txt``, ``keyframes_vo.npz``, run.json: the
VO's result, its lost frames and its input), runs the global optimization (stvo.globalopt) again in
this process for each setting of the BA's images (``GlobalOptConfig.ba_all_frames`` off; 2 and 3
ordinary frames per keyframe step, ``ba_frames_per_gap``; every frame), scores each against the
reference poses as ``scripts/bench_captures.py`` does (Sim(3) ATE in metres and in % of the
reference's extent, median relative rotation error; the keyframes' ATE alone), and prints one
table with the BA's points and observations and the stage's CPU seconds (``time.process_time``:
comparable under load). Writes nothing into the run folder.

Usage:
    .venv/bin/python scripts/bench_globalopt_frames.py outputs/bench_captures/iphone_box/stvo
    .venv/bin/python scripts/bench_globalopt_frames.py outputs/bench_captures/seq_0000_0399/stvo --focal-rows

(the run folders of ``scripts/bench_captures.py``; the reference: ``--gt FILE``, else a capture
folder's ``groundtruth.txt`` beside the ``images/`` the run read, else the input dataset's own).
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_captures import GT_FILE, IMAGES_DIR, reference, trajectory_scores  # noqa: E402

from stvo.errors import InputError  # noqa: E402
from stvo.io.run_dir import RUN_JSON, RunDir  # noqa: E402

# (row label, GlobalOptConfig overrides); "every frame": more per step than any run has frames
EVERY = 10 ** 9
VARIANTS = [("the keyframes", {"ba_all_frames": False}),
            ("+ 2 frames per keyframe step", {"ba_frames_per_gap": 2}),
            ("+ 3 frames per keyframe step (default)", {}),
            ("+ every frame", {"ba_frames_per_gap": EVERY})]
FOCAL_VARIANTS = [("the keyframes, focal length refined", {"ba_all_frames": False}),
                  ("+ 3 frames per keyframe step, focal length refined", {})]


def run_variant(run: RunDir, cfg_over: dict, refine_focal: bool | None, ref) -> dict:
    """One setting: the stage on the run folder's VO result, scored."""
    from stvo.globalopt import GlobalOptConfig, global_optimize
    from stvo.globalopt.segments import cut_frames
    from stvo_map.pipeline import _ba_frames

    info = run.read_info()
    if info.get("frame_order"):
        raise InputError(f"{run.path}: tracked in another order (--order retrieval): not measured here")
    t, T_vo = run.read_trajectory(vo=True)
    kfs = run.load_keyframes(vo=True)
    cfg = replace(GlobalOptConfig(), **cfg_over)
    frames, refine = _ba_frames(info.get("inputs"), cfg.ba_pixels)
    c0 = time.process_time()
    go = global_optimize(kfs, T_vo, cut_frames(info.get("tracking_quality")), cfg, frames=frames,
                         refine_focal=refine if refine_focal is None else refine_focal)
    cpu = time.process_time() - c0
    s = trajectory_scores(t, go.T_wc, *ref)
    kf = np.asarray(kfs.frame_index)
    s_kf = trajectory_scores(t[kf], go.T_wc[kf], *ref)
    ba = go.record.get("bundle_adjustment") or {}
    return {"ate_m": s["ate_m"], "ate_pct": s["ate_pct_extent"], "rre": s["rre_median_deg"],
            "kf_pct": s_kf["ate_pct_extent"], "images": len(kf) + int(ba.get("frames_registered", 0)),
            "points": ba.get("points", 0), "observations": ba.get("observations", 0), "cpu_s": cpu}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", help="folder of 'stvo-map run' (or all)")
    ap.add_argument("--gt", help="reference poses (TUM); default: the input dataset's own")
    ap.add_argument("--focal-rows", action="store_true", help="also the keyframes and the default with the "
                    "focal length refined (a given camera's is otherwise held)")
    args = ap.parse_args(argv)
    run = RunDir(Path(args.run_dir))
    info = run.read_info()
    if info is None:
        raise SystemExit(f"{args.run_dir}: no {RUN_JSON}")
    from stvo.data import read_trajectory

    if args.gt:
        ref = read_trajectory(args.gt)
    else:  # a capture folder's groundtruth.txt beside its images/ (bench_captures' layout), else the dataset's
        inp = Path(info["inputs"]["input"])
        gt = inp.parent / GT_FILE if inp.name == IMAGES_DIR else None
        ref = read_trajectory(gt) if gt is not None and gt.is_file() else reference(inp, None, None)
    rows = [(name, over, None) for name, over in VARIANTS]
    if args.focal_rows:
        rows += [(name, over, True) for name, over in FOCAL_VARIANTS]
    print("| BA images | images | ATE m | ATE % extent | RRE median deg | keyframes' ATE % | points | observations "
          "| stage CPU s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, over, focal in rows:
        r = run_variant(run, over, focal, ref)
        print(f"| {name} | {r['images']} | {r['ate_m']:.4f} | {r['ate_pct']:.3f} | {r['rre']:.3f} | "
              f"{r['kf_pct']:.3f} | {r['points']} | {r['observations']} | {r['cpu_s']:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
