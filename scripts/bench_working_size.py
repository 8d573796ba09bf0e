#!/usr/bin/env python
"""The VO's working size: accuracy and cost at two pixel budgets, dense (default) and sparse frontend.

For each sequence, frontend and budget, one ``stvo-map run`` in a fresh subprocess with one thread
(``OMP_NUM_THREADS=1``), at the size ``--resize auto`` picks for that budget
(:class:`stvo.data.preprocess.AutoResize`; the budget of ``auto`` is DROID's 196,608 pixels).
Reported: working size, Sim(3) ATE (m and % of the extent of the reference camera centres), the
frames per CPU-second of the whole command (user + system time of the subprocess: on a shared
machine wall time depends on the other load, CPU time much less) and its peak resident memory (run.json).

Sequences (under ``../shared/data`` next to the project, skipped when absent):

* ``7scenes``: 7-Scenes seq_0000_0399 (640x480, TUM layout), the first ``--max-frames`` frames;
* ``iphone_box``: 64 frames 1920x1080 of a phone video, the camera COLMAP estimated for it
  (:data:`IPHONE_INTRINSICS`), reference poses COLMAP's.

Usage:
    .venv/bin/python scripts/bench_working_size.py                       # table + outputs/bench_working_size.json
    .venv/bin/python scripts/bench_working_size.py --budgets 196608 76800 --only 7scenes
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stvo.data.preprocess import DROID_PIXEL_BUDGET, AutoResize  # noqa: E402
from stvo.io.run_dir import RunDir  # noqa: E402
from stvo.utils.atomic import write_json_atomic  # noqa: E402

SHARED = Path(os.environ.get("STVO_SHARED_DATA", REPO.parent / "shared" / "data"))
# The iPhone capture's camera as COLMAP estimated it (SIMPLE_PINHOLE f ~1128.5, cx 960, cy 540 in
# COLMAP's +0.5 pixel convention), so that the working size is the only thing that changes.
IPHONE_INTRINSICS = "1128.5,1128.5,959.5,539.5"
# Budgets compared: DROID's (the auto default) and a 320x240 frame's (2.56 times fewer pixels).
DEFAULT_BUDGETS = (DROID_PIXEL_BUDGET, 320 * 240)
FRONTENDS = ("dense", "sparse")


def sequences(max_frames: int) -> dict[str, dict]:
    cap = SHARED / "captures" / "iphone_box"
    return {
        "7scenes": dict(input=SHARED / "7scenes" / "seq_0000_0399", native=(640, 480),
                        args=["--max-frames", str(max_frames)], gt=SHARED / "7scenes" / "seq_0000_0399" / "groundtruth.txt"),
        "iphone_box": dict(input=cap / "images", native=(1920, 1080),
                           args=["--intrinsics", IPHONE_INTRINSICS, "--gt", str(cap / "groundtruth.txt")],
                           gt=cap / "groundtruth.txt"),
    }


def extent(gt_file: Path, timestamps) -> float:
    """Bounding-box diagonal of the reference camera centres at ``timestamps`` (the frames scored)."""
    from stvo.data import read_trajectory
    from stvo_map.quality.map_metrics import scene_extent

    t, T = read_trajectory(gt_file)
    idx = np.abs(t[:, None] - np.asarray(timestamps)[None, :]).argmin(0)
    return scene_extent(T[idx, :3, 3])


def run_one(seq: dict, frontend: str, budget: int, out: Path) -> dict:
    size = AutoResize(budget).size_for(seq["native"])
    resize = "native" if size is None else f"{size[0]}x{size[1]}"
    argv = [sys.executable, "-m", "stvo_map.cli", "run", str(seq["input"]), *seq["args"], "--out", str(out),
            "--resize", resize, "--frontend", frontend, "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run(argv, env=env, cwd=str(REPO), capture_output=True, text=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    rec = {"command": " ".join(argv[2:]), "rc": proc.returncode, "cpu_s": cpu, "resize": resize}
    if proc.returncode != 0:
        rec["error"] = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit {proc.returncode}"
        return rec
    run = RunDir(out)
    info, ate = run.read_info(), run.read_ate()
    t, _ = run.read_trajectory()
    ext = extent(seq["gt"], t)
    rec.update(working_size=info["inputs"]["working_size"], frames=info["frames"], keyframes=info["keyframes"],
               wall_s=info["seconds"]["total"], frames_per_cpu_s=info["frames"] / cpu, peak_rss_mb=info["peak_memory_mb"],
               ate_m=None if ate is None else ate["rmse"], extent_m=ext,
               ate_pct_extent=None if ate is None else 100 * ate["rmse"] / ext,
               breaks=len(info.get("tracking_breaks", [])))
    return rec


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budgets", type=int, nargs="+", default=list(DEFAULT_BUDGETS), help="pixel budgets")
    ap.add_argument("--max-frames", type=int, default=150, help="7-Scenes frames (default 150)")
    ap.add_argument("--only", nargs="+", help="sequences (7scenes, iphone_box)")
    ap.add_argument("--frontends", nargs="+", default=list(FRONTENDS), choices=FRONTENDS)
    ap.add_argument("--out", default=str(REPO / "outputs" / "bench_working_size.json"))
    a = ap.parse_args()
    records = []
    with tempfile.TemporaryDirectory(prefix="stvo-wsize-") as tmp:
        for name, seq in sequences(a.max_frames).items():
            if a.only and name not in a.only:
                continue
            if not Path(seq["input"]).exists():
                print(f"{name}: skipped ({seq['input']} absent)", file=sys.stderr)
                continue
            for frontend in a.frontends:
                for budget in a.budgets:
                    rec = {"sequence": name, "frontend": frontend, "budget": budget,
                           **run_one(seq, frontend, budget, Path(tmp) / f"{name}_{frontend}_{budget}")}
                    print(json.dumps(rec), file=sys.stderr, flush=True)
                    records.append(rec)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(Path(a.out), {"records": records})
    print("| sequence | frontend | budget px | working size | frames/CPU-s | peak RSS MB | ATE m | ATE % extent | breaks |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in records:
        if "error" in r:
            print(f"| {r['sequence']} | {r['frontend']} | {r['budget']} | {r['resize']} | {r['error']} | | | | |")
            continue
        w, h = r["working_size"]
        print(f"| {r['sequence']} | {r['frontend']} | {r['budget']} | {w}x{h} | {r['frames_per_cpu_s']:.2f} | "
              f"{r['peak_rss_mb']:.0f} | {r['ate_m']:.4f} | {r['ate_pct_extent']:.2f} | {r['breaks']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
