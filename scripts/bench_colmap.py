#!/usr/bin/env python
"""Reference numbers of COLMAP SfM (pycolmap, CPU) on the shared sequences, for the VO cross-check.

For each sequence COLMAP runs as ``stvo-map colmap-check --input`` does (known fixed PINHOLE
camera, SIFT, sequential matching with overlap 10, incremental mapping, largest model kept):

* KITTI 07 frames 0-159, half resolution (613x185 -> 608x184 after the crop to multiples of 8),
  stride 2 (80 frames);
* TartanAir P000 (320x240), 100 frames.

Reported: frames registered, Sim(3) ATE of COLMAP against ground truth (metres and % of the GT
path length over the registered frames), seconds per stage. Where a finished ``stvo-map run`` of
the same sequence is found under ``--runs`` (its run.json input resolves to the same folder),
its trajectory is compared too (VO vs COLMAP, VO vs GT on the same frames) and the speed ratio
of the VO run to COLMAP (both wall seconds on this machine, ``--runs`` timings as recorded).

Usage:
    .venv/bin/python scripts/bench_colmap.py                  # table + outputs/bench_colmap.json
    .venv/bin/python scripts/bench_colmap.py --only kitti07 --threads 2
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stvo.data import open_input  # noqa: E402
from stvo.errors import STVOError  # noqa: E402
from stvo.io.run_dir import RUN_JSON, RunDir  # noqa: E402
from stvo.utils.atomic import write_json_atomic  # noqa: E402
from stvo_map.colmap.check import ColmapSfmConfig, ate_summary, compare_trajectories, path_length, run_sfm  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("STVO_SHARED_DATA", REPO.parent / "shared" / "data"))
# (name, path under shared/data, open_input keyword arguments, reference numbers from LIBRARY_NOTES)
SEQUENCES = [
    ("kitti07", "kitti/sequences/07", dict(resize=(613, 185), stride=2, end=160),
     "LIBRARY_NOTES: ATE 0.44 m over ~90 m, half width, stride 2"),
    ("tartanair_p000", "tartanair/P000_320x240", dict(end=100),
     "LIBRARY_NOTES: 34 of 100 frames registered"),
]


def find_runs(runs_dir: Path, seq_path: Path) -> list[Path]:
    """Run folders under ``runs_dir`` whose run.json input is ``seq_path``."""
    out = []
    if not runs_dir.is_dir():
        return out
    for rj in sorted(runs_dir.glob(f"**/{RUN_JSON}")):
        try:
            inp = Path(json.loads(rj.read_text())["inputs"]["input"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
        for cand in (inp, REPO / inp, rj.parent / inp):
            if cand.exists() and cand.resolve() == seq_path.resolve():
                if RunDir(rj.parent).trajectory.is_file():
                    out.append(rj.parent)
                break
    return out


def bench_one(name: str, rel: str, kw: dict, note: str, cfg: ColmapSfmConfig, runs_dir: Path, progress: bool) -> dict:
    path = SHARED / rel
    if not path.exists():
        return {"sequence": name, "skipped": f"{path} not found"}
    t0 = time.perf_counter()
    src = open_input(path, **kw)
    gt = src.ground_truth()
    sfm = run_sfm(src, cfg, progress=progress)
    total_s = time.perf_counter() - t0
    row = {"sequence": name, "path": str(path), "selection": {k: v for k, v in kw.items()},
           "working_size": list(sfm.image_size), "reference": note, "colmap": sfm.summary(),
           "seconds_total": round(total_s, 2)}
    row["colmap"].pop("unregistered_names", None)
    row["gt_path_length_all"] = path_length(gt[1]) if gt else None
    if sfm.ok and gt is not None:
        c_t, c_T = sfm.registered_trajectory()
        row["colmap_vs_gt"] = ate_summary(c_t, c_T, gt[0], gt[1], "gt")
        row["vo_runs"] = []
        for run in find_runs(runs_dir, path):
            try:
                vo_t, vo_T = RunDir(run).read_trajectory()
                cmp = compare_trajectories(vo_t, vo_T, c_t, c_T, gt=gt, n_frames=sfm.n_frames)
            except STVOError as e:
                row["vo_runs"].append({"run": str(run), "error": str(e)})
                continue
            info = RunDir(run).read_info()
            vo_s = (info.get("seconds") or {}).get("total")
            cmp.update(run=str(run), vo_seconds=vo_s,
                       colmap_over_vo_seconds=(total_s / vo_s) if vo_s else None)
            row["vo_runs"].append(cmp)
    return row


def _f(d: dict | None, key: str, fmt: str) -> str:
    if not d or key not in d or d[key] is None:
        return "-"
    return format(d[key], fmt)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=[s[0] for s in SEQUENCES], action="append", help="run only these sequences")
    ap.add_argument("--threads", type=int, default=-1, help="COLMAP CPU threads (default all)")
    ap.add_argument("--runs", default=str(REPO / "outputs"), help="folder searched for finished VO runs")
    ap.add_argument("--out", default=str(REPO / "outputs" / "bench_colmap.json"))
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    cfg = ColmapSfmConfig(num_threads=args.threads)
    rows = []
    for name, rel, kw, note in SEQUENCES:
        if args.only and name not in args.only:
            continue
        print(f"== {name}", file=sys.stderr)
        rows.append(bench_one(name, rel, kw, note, cfg, Path(args.runs), not args.quiet))

    print(f"\n{'sequence':<16}{'size':>10}{'registered':>12}{'ATE m':>9}{'% path':>8}{'path m':>8}"
          f"{'feat s':>8}{'match s':>8}{'map s':>8}{'total s':>9}")
    for r in rows:
        if "skipped" in r:
            print(f"{r['sequence']:<16} skipped: {r['skipped']}")
            continue
        c, g = r["colmap"], r.get("colmap_vs_gt")
        rel = g.get("rmse_relative") if g else None
        print(f"{r['sequence']:<16}{'x'.join(map(str, r['working_size'])):>10}"
              f"{str(c['registered']) + '/' + str(c['frames']):>12}{_f(g, 'rmse', '.3f'):>9}"
              f"{(format(100 * rel, '.2f') if rel is not None else '-'):>8}{_f(g, 'reference_path_length', '.1f'):>8}"
              f"{c['seconds'].get('features', 0):>8.1f}{c['seconds'].get('matching', 0):>8.1f}"
              f"{c['seconds'].get('mapping', 0):>8.1f}{r['seconds_total']:>9.1f}")
        for v in r.get("vo_runs", []):
            if "error" in v:
                print(f"   VO run {v['run']}: {v['error']}")
                continue
            print(f"   VO run {v['run']}: VO vs COLMAP {_f(v['vo_vs_colmap'], 'rmse_relative', '.4f')} rel, "
                  f"VO vs GT (common frames) {_f(v.get('vo_vs_gt_common'), 'rmse', '.3f')} m, "
                  f"COLMAP/VO seconds {_f(v, 'colmap_over_vo_seconds', '.2f')}")
    result = {"benchmark": "bench_colmap", "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
              "config": cfg.__dict__, "results": rows, "time": time.strftime("%Y-%m-%d %H:%M:%S")}
    write_json_atomic(args.out, result)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
