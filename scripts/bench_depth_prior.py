#!/usr/bin/env python
"""What a monocular depth prior adds to the maps, with a stand-in prior (no network weights needed).

The real Depth Anything V2 weights are not available to the project's CI, so the prior is simulated
from ground truth the way a monocular network errs: per keyframe a random affine change of the
true inverse depth (``a / z + b``, ``a`` in [0.5, 5], ``b`` in [-0.3, 0.3] x the mean inverse depth:
the scale and shift a relative-depth network leaves open) plus Gaussian noise of ``--noise`` times
the map's standard deviation. Steps:

1. ``stvo-map run INPUT --matcher dis`` (CPU) unless ``--run-dir`` already holds ``keyframes.npz``;
2. ground-truth depth of every keyframe from the input (TartanAir / TUM / ETH3D / synthetic);
3. ``fuse`` without the prior, and with the stand-in prior at each noise level
   (:func:`stvo_map.fusion.tsdf.fuse_keyframes` with ``prior_inv_depth``: robust scale / shift fit to the
   confident BA depth, fill where the BA confidence is below 0.5, then the consistency filter);
4. map metrics against the input's ground-truth depth and poses
   (:func:`stvo_map.quality.map_reference.evaluate_against_source`, metres after the Sim(3) alignment of the
   keyframe trajectory): accuracy, completeness, precision / recall / F-score (mesh and points).

Usage:
    .venv/bin/python scripts/bench_depth_prior.py                 # TartanAir P000, outputs/bench_depth_prior.json
    .venv/bin/python scripts/bench_depth_prior.py --noise 0.02,0.05,0.1,0.2 --run-dir runs/p000
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stvo.io.run_dir import KEYFRAMES_FILE, RunDir  # noqa: E402
from stvo.utils.atomic import write_text_atomic  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULT_INPUT = REPO.parent / "shared" / "data" / "tartanair" / "P000_320x240"
SEED = 0
SCALE_RANGE = (0.5, 5.0)  # stand-in network: inverse-depth scale a
SHIFT_RANGE = (-0.3, 0.3)  # ... and shift b, as a fraction of the mean inverse depth


def stand_in_prior(depths: np.ndarray, noise: float, rng: np.random.Generator) -> np.ndarray:
    """``(K, H, W)`` relative inverse depth: per keyframe ``a / z + b`` plus noise (0 where z is unknown)."""
    K = len(depths)
    ok = np.isfinite(depths) & (depths > 0)
    inv = np.where(ok, 1.0 / np.where(ok, depths, 1.0), 0.0)
    a = rng.uniform(*SCALE_RANGE, (K, 1, 1))
    b = rng.uniform(*SHIFT_RANGE, (K, 1, 1)) * inv.mean(axis=(1, 2), keepdims=True)
    p = a * inv + b
    return p + noise * p.std(axis=(1, 2), keepdims=True) * rng.standard_normal(p.shape)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--input", default=str(DEFAULT_INPUT), help="sequence with GT depth + poses (default TartanAir P000)")
    ap.add_argument("--run-dir", default="outputs/bench_depth_prior/run", help=f"run folder (made if it has no {KEYFRAMES_FILE})")
    ap.add_argument("--noise", default="0.05,0.2", help="noise levels of the stand-in prior, comma separated")
    ap.add_argument("--out", default="outputs/bench_depth_prior.json")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from stvo.data import open_input
    from stvo_map.cli import main as cli
    from stvo_map.fusion.depth_prior import MIN_CONFIDENCE
    from stvo_map.fusion.tsdf import FusionConfig, fuse_keyframes
    from stvo_map.quality.map_reference import evaluate_against_source, open_reference

    run = Path(args.run_dir)
    t = time.perf_counter()
    if not RunDir(run).keyframes.is_file():
        rc = cli(["run", args.input, "--out", str(run), "--matcher", "dis", "--device", "cpu", "--quiet"])
        if rc != 0:
            return rc
    run_s = time.perf_counter() - t
    kfs = RunDir(run).load_keyframes()
    run_info = RunDir(run).read_info() or {}
    stride = int(run_info.get("inputs", {}).get("stride", 1))
    src = open_input(args.input, stride=stride)
    gt = np.stack([src[int(i)].depth for i in kfs.frame_index])
    if gt.shape != kfs.disps_up.shape:
        raise SystemExit(f"ground-truth depth {gt.shape} does not match the keyframes {kfs.disps_up.shape}")
    ref_src = open_reference(args.input)

    valid = (kfs.disps_up > 0) & (kfs.confidence > 0)
    low = valid & (kfs.confidence < MIN_CONFIDENCE)
    info = {"input": str(args.input), "run_dir": str(run), "keyframes": len(kfs), "run_seconds": run_s,
            "low_confidence_fraction": float(low.sum() / max(valid.sum(), 1)), "min_confidence": MIN_CONFIDENCE,
            "scale_range": SCALE_RANGE, "shift_range": SHIFT_RANGE, "seed": SEED}
    rows = []
    rng = np.random.default_rng(SEED)
    levels = [None] + [float(v) for v in args.noise.split(",") if v.strip()]
    for noise in levels:
        prior = None if noise is None else stand_in_prior(gt, noise, rng)
        t = time.perf_counter()
        res = fuse_keyframes(kfs, FusionConfig(progress=False), prior_inv_depth=prior)
        fuse_s = time.perf_counter() - t
        t = time.perf_counter()
        m = evaluate_against_source(res, kfs, ref_src)
        eval_s = time.perf_counter() - t
        dp = res.stats.get("depth_prior", {})
        print(f"  {'no prior' if noise is None else f'noise {noise:g}'}: fuse {fuse_s:.1f} s, metrics {eval_s:.1f} s, "
              f"mesh F {m['mesh']['fscore']:.3f}, completeness {m['mesh']['completeness']:.4f} m, "
              f"{dp.get('pixels_fused_from_prior', 0)} prior pixels fused", flush=True)
        rows.append({
            "prior": "none" if noise is None else f"stand-in, noise {noise:g}",
            "noise": noise,
            "pixels_fused": res.stats["pixels_fused"],
            "pixels_from_prior": dp.get("pixels_from_prior", 0),
            "pixels_fused_from_prior": dp.get("pixels_fused_from_prior", 0),
            "fuse_seconds": fuse_s,
            "mesh": m["mesh"], "points": m["points"], "threshold_m": m["threshold"],
        })
        _write(args.out, info | {"rows": rows})  # after every row: long runs keep what they measured
    print(f"{args.input}: {len(kfs)} keyframes {kfs.image_size[1]}x{kfs.image_size[0]}; "
          f"{low.sum() / max(valid.sum(), 1):.1%} of the valid BA pixels have confidence < {MIN_CONFIDENCE}")
    print(f"metrics in metres, threshold {rows[0]['threshold_m']:.4f} m; mesh | points")
    hdr = f"{'prior':<24} {'fused px':>9} {'from prior':>10} {'acc':>7} {'comp':>7} {'prec':>6} {'rec':>6} {'F':>6} | {'comp':>7} {'F':>6}"
    print(hdr)
    for r in rows:
        me, pt = r["mesh"], r["points"]
        print(f"{r['prior']:<24} {r['pixels_fused']:>9} {r['pixels_fused_from_prior']:>10} {me['accuracy']:>7.4f} "
              f"{me['completeness']:>7.4f} {me['precision']:>6.3f} {me['recall']:>6.3f} {me['fscore']:>6.3f} | "
              f"{pt['completeness']:>7.4f} {pt['fscore']:>6.3f}")
    print(f"wrote {_write(args.out, info | {'rows': rows})}")
    return 0


def _write(path: str, info: dict) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out, json.dumps(info, indent=2) + "\n")
    return out


if __name__ == "__main__":
    raise SystemExit(main())
