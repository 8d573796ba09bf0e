#!/usr/bin/env python
"""Benchmark of the keyframe depth stage (stvo_map.mvs): BA depth vs multi-view stereo depth.

On a TartanAir sequence (default: P000 at 320x240) the ``dis`` VO is run once (``stvo-map run
--matcher dis``; the run folder is reused when it exists), then for each pose source

* ``vo``: the VO's keyframe poses (monocular units), and
* ``gt``: the ground-truth poses of the same keyframes (the BA depth rescaled to metres by the
  Sim(3) scale of the VO trajectory), so that depth error and pose error are told apart,

and each depth (``ba``: the VO's BA depth; ``mvs``: :func:`stvo_map.mvs.refine_keyframe_depths`)
it reports

* keyframe depth AbsRel and delta < 1.25 against the dataset's depth after a per-keyframe median
  scale, averaged over keyframes (:mod:`stvo_map.mvs.metrics`), on every pixel with a depth
  (``dense``: MVS plus the BA-prior fill) and on the confident pixels only (``conf``, with their
  share of the image);
* map F-score (mesh / points, 1 % of the reference extent) of ``fuse_keyframes`` on that depth
  against the ground-truth cloud (:func:`stvo_map.quality.map_reference.evaluate_against_source`);
* seconds per keyframe of the MVS sweeps: wall time and process CPU time (the latter is what an
  idle core would take; the wall time depends on the load of a shared machine).

Usage:
    .venv/bin/python scripts/bench_depth.py --sequence PATH/TO/P000_320x240 --run /tmp/p000_run
    .venv/bin/python scripts/bench_depth.py --poses gt    # only the ground-truth-pose rows
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stvo.io.run_dir import RunDir  # noqa: E402
from stvo.utils.atomic import write_text_atomic  # noqa: E402
from stvo.vo.keyframe_set import KeyframeSet  # noqa: E402


def _gt_keyframes(kfs: KeyframeSet, src) -> tuple[KeyframeSet, float]:
    """The keyframes with ground-truth poses and the BA depth in metres (Sim(3) scale of the VO)."""
    from stvo.data.poses import associate_poses
    from stvo_map.fusion.tsdf import scale_from_trajectory

    gt_t, gt_T = src.ground_truth()
    T_gt, ok = associate_poses(kfs.timestamps, gt_t, gt_T, 0.02)
    if not ok.all():
        raise SystemExit(f"only {int(ok.sum())} of {len(kfs)} keyframes have a ground-truth pose")
    s = scale_from_trajectory(kfs.T_wc, T_gt)
    return replace(kfs, T_wc=T_gt, disps=kfs.disps / s, disps_up=kfs.disps_up / s), s


def _depth_rows(kd, gt_depths) -> dict:
    from stvo_map.mvs.metrics import depth_errors

    dense = [depth_errors(kd.depth[i], gt_depths[i]) for i in range(len(gt_depths))]
    conf = [depth_errors(kd.depth[i], gt_depths[i], kd.confidence[i] > 0) for i in range(len(gt_depths))]
    return {
        "abs_rel": float(np.nanmean([r["abs_rel"] for r in dense])),
        "delta1": float(np.nanmean([r["delta1"] for r in dense])),
        "abs_rel_conf": float(np.nanmean([r["abs_rel"] for r in conf])),
        "delta1_conf": float(np.nanmean([r["delta1"] for r in conf])),
        "confident_fraction": float(np.mean(kd.confidence > 0)),
        "per_keyframe": [{"dense": d, "conf": c} for d, c in zip(dense, conf)],
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sequence", default=str(REPO.parent / "shared" / "data" / "tartanair" / "P000_320x240"),
                   help="TartanAir sequence folder with depth and poses")
    p.add_argument("--run", default=str(REPO / "outputs" / "bench_depth_run"),
                   help="run folder of `stvo-map run --matcher dis` on it (made when missing)")
    p.add_argument("--poses", choices=["vo", "gt", "both"], default="both")
    p.add_argument("--depth", choices=["ba", "mvs", "both"], default="both")
    p.add_argument("--no-map", action="store_true", help="depth metrics only (no fusion / F-score)")
    p.add_argument("--views", type=int, default=None, help="MVS source views (default: MVSConfig's)")
    p.add_argument("--planes", type=int, default=None, help="MVS depth planes (default: MVSConfig's)")
    p.add_argument("--sigma-tol", type=float, default=None,
                   help="fusion's agreement tolerance in standard deviations of MVS depth (0: the relative "
                        "tolerance only; default: FusionConfig's)")
    p.add_argument("--trunc-voxels", type=float, default=None,
                   help="TSDF truncation in voxels (default: FusionConfig's)")
    p.add_argument("--no-slanted", action="store_true",
                   help="MVS: fronto-parallel planes only (no ground / slanted plane family)")
    p.add_argument("--device", default=None, help="torch device for the MVS (default: CUDA when present)")
    p.add_argument("--json", default=str(REPO / "outputs" / "bench_depth.json"))
    args = p.parse_args()

    import torch

    torch.set_num_threads(1)
    from stvo.data import open_input
    from stvo_map.cli import main as cli_main
    from stvo_map.fusion.tsdf import FusionConfig, fuse_keyframes
    from stvo_map.quality.map_reference import evaluate_against_source
    from stvo_map.mvs import MVSConfig, apply_depths, ba_keyframe_depths, refine_keyframe_depths
    from stvo_map.mvs.config import FUSION_MIN_CONSISTENT

    run = Path(args.run)
    if not RunDir(run).keyframes.is_file():
        print(f"running the dis VO on {args.sequence} -> {run}")
        rc = cli_main(["run", args.sequence, "--out", str(run), "--matcher", "dis", "--quiet"])
        if rc != 0:
            return rc
    kfs_vo = RunDir(run).load_keyframes()
    src = open_input(args.sequence)
    frames = [src[int(i)] for i in kfs_vo.source_index]  # the whole sequence: index = raw frame number
    if any(fr.source_index != i or fr.depth is None for fr, i in zip(frames, kfs_vo.source_index)):
        raise SystemExit(f"{args.sequence}: the run's keyframes are not its frames, or it has no depth")
    gt_depths = np.stack([fr.depth for fr in frames])
    kfs_gt, vo_scale = _gt_keyframes(kfs_vo, src)
    sets = {"vo": kfs_vo, "gt": kfs_gt}
    pose_names = ["vo", "gt"] if args.poses == "both" else [args.poses]
    depth_names = ["ba", "mvs"] if args.depth == "both" else [args.depth]

    rows = []
    for pn in pose_names:
        kfs = sets[pn]
        for dn in depth_names:
            row = {"poses": pn, "depth": dn, "keyframes": len(kfs)}
            if dn == "mvs":
                c0 = time.process_time()
                mcfg = MVSConfig(device=args.device, progress=True)
                if args.views is not None:
                    mcfg.num_views = args.views
                if args.planes is not None:
                    mcfg.num_planes = args.planes
                mcfg.slanted_sweep = not args.no_slanted
                row["mvs_views"], row["mvs_planes"] = mcfg.num_views, mcfg.num_planes
                kd = refine_keyframe_depths(kfs, mcfg)
                row["seconds_per_keyframe"] = kd.seconds_per_keyframe
                row["cpu_seconds_per_keyframe"] = (time.process_time() - c0) / len(kfs)
                row["seconds_total"] = kd.seconds
                row["warnings"] = kd.warnings
                row["slanted_keyframes"] = kd.slanted_keyframes
            else:
                kd = ba_keyframe_depths(kfs)
            row.update(_depth_rows(kd, gt_depths))
            if not args.no_map:
                fcfg = FusionConfig(progress=False)
                if dn == "mvs":  # as `fuse --depth mvs`: the MVS depth is cross-checked already
                    fcfg.min_consistent = FUSION_MIN_CONSISTENT
                if args.sigma_tol is not None:
                    fcfg.sigma_tol = args.sigma_tol
                if args.trunc_voxels is not None:
                    fcfg.trunc_voxels = args.trunc_voxels
                result = fuse_keyframes(apply_depths(kfs, kd), fcfg, inv_sigma=kd.inv_sigma)
                m = evaluate_against_source(result, kfs, src)
                row["map_fscore_mesh"] = m["mesh"]["fscore"]
                row["map_fscore_points"] = m["points"]["fscore"]
                row["map"] = {k: m[k] for k in ("threshold", "mesh", "points", "alignment")}
                row["pixels_fused"] = result.stats["pixels_fused"]
            rows.append(row)
            print(_fmt(row), flush=True)

    print()
    print(f"{'poses':5s} {'depth':5s} {'AbsRel':>7s} {'d<1.25':>7s} {'AbsRel*':>8s} {'d<1.25*':>8s} {'conf%':>6s} "
          f"{'F mesh':>7s} {'F pts':>7s} {'s/kf':>6s} {'cpu/kf':>6s}")
    for row in rows:
        print(_fmt(row))
    print("(* on confident pixels; conf% = their share; s/kf wall, cpu/kf process CPU time)")
    out = {"sequence": args.sequence, "run": str(run), "vo_to_gt_scale": vo_scale, "rows": rows,
           "torch_threads": torch.get_num_threads()}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.json, json.dumps(out, indent=2))
    print(f"wrote {args.json}")
    return 0


def _fmt(row: dict) -> str:
    def f(key, w, fmt=".3f"):
        v = row.get(key)
        return f"{v:{w}{fmt}}" if isinstance(v, (int, float)) else " " * (w - 1) + "-"

    return (f"{row['poses']:5s} {row['depth']:5s} {f('abs_rel', 7)} {f('delta1', 7)} {f('abs_rel_conf', 8)} "
            f"{f('delta1_conf', 8)} {100 * row['confident_fraction']:6.1f} {f('map_fscore_mesh', 7)} "
            f"{f('map_fscore_points', 7)} {f('seconds_per_keyframe', 6, '.2f')} {f('cpu_seconds_per_keyframe', 6, '.2f')}")


if __name__ == "__main__":
    sys.exit(main())
