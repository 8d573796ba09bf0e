#!/usr/bin/env python
"""Captures as users bring them: ``stvo-map all`` with default settings against COLMAP, one table.

For every capture folder given (default: every folder under ``../shared/data/captures/`` and
``../shared/data/7scenes/`` next to the project), in one process on this machine:

1. ``stvo-map all INPUT --out OUT/<name>/stvo`` with default settings (``--all-args`` adds options);
   wall time of each stage (run, fuse, render; ``global_opt``: the global optimization's share of
   run), frames posed, tracking breaks (run.json); when the global optimization ran, a second row
   scores the VO's own poses (``trajectory_vo_tum.txt``, what ``--no-global-opt`` gives);
2. COLMAP on the same frames at their native size (pycolmap, CPU, SIFT, sequential matching with
   overlap 10): the incremental mapper and, where this pycolmap has it, the global mapper
   (``pycolmap.global_mapping``, GLOMAP), each from the camera the run started from, refined as
   COLMAP does by default (SIMPLE_RADIAL, focal length and k1 refined); wall time of its stages;
3. scored against the capture's reference poses with evo (stvo.eval): Sim(3) ATE in metres and in %
   of the reference trajectory's extent (the diagonal of its camera centres' bounding box, over the
   frames scored), the median rotation error of consecutive frames' relative poses (degrees), and,
   where the capture has depth ground truth (7-Scenes, synthetic), the accuracy of the fused mesh
   (stvo_map.quality.map_reference: Sim(3)-aligned by the keyframes, mean distance to the reference cloud
   and F-score at 1 % of its extent).

A capture folder is either ``images/`` + ``groundtruth.txt`` (TUM poses, one row per image in
capture order; rows may end in a comment) or a dataset folder that ``stvo-map run`` reads with
its own ground truth (TUM RGB-D layout, TartanAir layout as ``stvo-map synth`` writes it).

Writes ``OUT/bench_captures.json`` (every number, the commands) and prints one table.

Usage:
    .venv/bin/python scripts/bench_captures.py                               # the shared captures
    .venv/bin/python scripts/bench_captures.py --only iphone_box --mappers incremental
    .venv/bin/python scripts/bench_captures.py DIR1 DIR2 --max-frames 150 --skip-colmap
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stvo.errors import InputError, STVOError  # noqa: E402
from stvo.io.run_dir import RunDir  # noqa: E402
from stvo.utils.atomic import write_json_atomic  # noqa: E402

SHARED = Path(os.environ.get("STVO_SHARED_DATA", REPO.parent / "shared" / "data"))
DEFAULT_GROUPS = ("captures", "7scenes")  # folders of capture folders under the shared data
GT_FILE = "groundtruth.txt"  # reference poses of an images/ capture (TUM)
IMAGES_DIR = "images"
MAPPERS = ("incremental", "global")
# Relative rotation error: consecutive frames of the trajectory (evo RPE, delta 1 frame, every pair).
RRE_DELTA_FRAMES = 1


# ----------------------------------------------------------------------------------------------
def capture_folders(paths: list[str]) -> list[Path]:
    """The capture folders: the given ones, or every folder of :data:`DEFAULT_GROUPS` in the shared data."""
    if paths:
        missing = [p for p in paths if not Path(p).is_dir()]
        if missing:
            raise InputError(f"capture folder(s) not found: {', '.join(missing)}")
        return [Path(p) for p in paths]
    found = [c for g in DEFAULT_GROUPS if (SHARED / g).is_dir() for c in sorted((SHARED / g).iterdir()) if c.is_dir()]
    if not found:
        raise InputError(f"no capture folders: {SHARED} has no {' or '.join(DEFAULT_GROUPS)} folder "
                         "(pass capture folders, or set STVO_SHARED_DATA)")
    return found


def capture_input(folder: Path) -> tuple[Path, Path | None]:
    """``(input of stvo-map all, reference pose file or None: the dataset's own)``."""
    if (folder / IMAGES_DIR).is_dir():
        gt = folder / GT_FILE
        if not gt.is_file():
            raise InputError(f"{folder}: {IMAGES_DIR}/ without {GT_FILE}: no reference poses to score against")
        return folder / IMAGES_DIR, gt
    return folder, None


def reference(inp: Path, gt_file: Path | None, max_frames: int | None):
    """``(timestamps (M,), T_wc (M, 4, 4))`` of the reference poses of the frames selected."""
    from stvo.data import open_input, read_trajectory

    if gt_file is not None:
        return read_trajectory(gt_file)
    src = open_input(inp, end=max_frames, intrinsics=[1.0, 1.0, 0.0, 0.0])  # intrinsics unused here
    gt = src.ground_truth() if src.has_ground_truth else None
    if gt is None:
        raise InputError(f"{inp}: no ground-truth poses")
    return gt


# ----------------------------------------------------------------------------------------------
def trajectory_scores(t, T, ref_t, ref_T) -> dict:
    """ATE (Sim(3), m and % of the reference extent), median relative rotation error (deg), frames scored."""
    from stvo.eval.ate import ate
    from stvo.eval.rpe import rpe
    from stvo_map.quality.map_metrics import scene_extent

    try:
        a = ate(t, T, ref_t, ref_T, align="sim3")
        r = rpe(t, T, ref_t, ref_T, delta=RRE_DELTA_FRAMES, delta_unit="frames", align="sim3", all_pairs=True)
    except STVOError as e:
        return {"error": str(e)}
    idx = np.searchsorted(ref_t, a.timestamps).clip(0, len(ref_t) - 1)
    extent = scene_extent(ref_T[idx, :3, 3])
    return {"ate_m": float(a.rmse), "ate_pct_extent": 100.0 * float(a.rmse) / extent if extent > 0 else None,
            "extent_m": extent, "rre_median_deg": float(r.rot_median_deg), "frames_scored": int(a.n_matched)}


def map_scores(run_dir: Path, inp: Path) -> dict | None:
    """Accuracy of the fused mesh against the input's depth ground truth (None without depth)."""
    from stvo.data import open_input
    from stvo.geom.mesh_types import Mesh, Points
    from stvo_map.quality.map_reference import evaluate_against_source
    import open3d as o3d

    try:
        src = open_input(inp)
    except STVOError:
        return None
    if not (getattr(src, "has_depth", False) and src.has_ground_truth):
        return None
    rd = RunDir(run_dir)
    md = rd.map_dir()
    info = json.loads(md.summary.read_text())
    om = o3d.io.read_triangle_mesh(str(md.find_mesh()))
    pc = o3d.io.read_point_cloud(str(md.find_points()))
    colors = (np.asarray(pc.colors) * 255).round().astype(np.uint8) if pc.has_colors() else None
    result = SimpleNamespace(mesh=Mesh(np.asarray(om.vertices), np.asarray(om.triangles)),
                             points=Points(np.asarray(pc.points), colors), depth_max=float(info["depth_max"]))
    m = evaluate_against_source(result, rd.load_keyframes(), src)
    return {"accuracy_m": m["mesh"]["accuracy"], "completeness_m": m["mesh"]["completeness"],
            "fscore": m["mesh"]["fscore"], "threshold_m": m["threshold"],
            "keyframe_rmse_m": m["alignment"]["keyframe_rmse"]}


# ----------------------------------------------------------------------------------------------
def run_stvo(inp: Path, gt_file: Path | None, out: Path, max_frames: int | None, extra: list[str], quiet: bool) -> dict:
    from stvo.data import read_trajectory
    from stvo_map.cli import main
    from stvo_map.commands import all as all_cmd

    argv = ["all", str(inp), "--out", str(out)] + (["--gt", str(gt_file)] if gt_file else [])
    argv += (["--max-frames", str(max_frames)] if max_frames else []) + extra + (["--quiet"] if quiet else [])
    t0 = time.perf_counter()
    rc = main(argv)
    wall = time.perf_counter() - t0
    rec = {"command": "stvo-map " + shlex.join(argv), "rc": rc, "wall_s": wall,
           "stages_s": dict(all_cmd.STAGE_SECONDS)}
    info = RunDir(out).read_info()
    if rc != 0 or info is None:
        rec["error"] = f"exit code {rc}"
        return rec
    if info.get("global_opt"):  # the global optimization's share of run (stvo.globalopt)
        rec["stages_s"]["global_opt"] = info["seconds"]["global_opt"]
    t, T = read_trajectory(RunDir(out).trajectory)
    rec.update(frames=info["inputs"]["frames_selected"], posed=int(np.isfinite(T[:, 0, 3]).sum()),
               keyframes=info["keyframes"], working_size=info["inputs"]["working_size"],
               resize=info["inputs"]["resize"], breaks=len(info.get("tracking_breaks", [])),
               tracking_breaks=info.get("tracking_breaks", []), native_intrinsics=info["inputs"]["native_intrinsics"],
               intrinsics_source=info["inputs"].get("intrinsics_source"), trajectory=(t, T))
    return rec


def run_colmap(inp: Path, intrinsics, max_frames: int | None, mapper: str, quiet: bool) -> dict:
    from stvo.data import open_input
    from stvo_map.colmap.sfm import ColmapSfmConfig, run_sfm

    src = open_input(inp, intrinsics=list(intrinsics), end=max_frames)  # native size, the run's starting camera
    cfg = ColmapSfmConfig(camera_model="SIMPLE_RADIAL", refine_intrinsics=True, mapper=mapper)
    t0 = time.perf_counter()
    sfm = run_sfm(src, cfg, progress=not quiet)
    wall = time.perf_counter() - t0
    t, T = sfm.registered_trajectory()
    return {"wall_s": wall, "stages_s": dict(sfm.seconds), "frames": sfm.n_frames, "posed": sfm.n_registered,
            "models": sfm.n_models, "model_sizes": sfm.model_sizes, "image_size": list(sfm.image_size),
            "camera_params": None if sfm.camera_params is None else [float(v) for v in sfm.camera_params],
            "trajectory": (t, T)}


def has_global_mapper() -> bool:
    import pycolmap

    return hasattr(pycolmap, "global_mapping")


# ----------------------------------------------------------------------------------------------
def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def table(records: list[dict]) -> str:
    head = ("| capture | method | frames posed | breaks | wall s | stages s | ATE m | ATE % extent | "
            "RRE median deg | map acc m (F) |")
    lines = [head, "|" + "---|" * 10]
    for r in records:
        s = r.get("scores", {})
        stages = ", ".join(f"{k} {v:.0f}" for k, v in r.get("stages_s", {}).items())
        mp = r.get("map")
        mtxt = f"{mp['accuracy_m']:.3f} ({mp['fscore']:.2f})" if mp else "-"
        posed = f"{r['posed']}/{r['frames']}" if "posed" in r else r.get("error", "-")
        lines.append(f"| {r['capture']} | {r['method']} | {posed} | {_fmt(r.get('breaks'), 'd')} | "
                     f"{_fmt(r.get('wall_s'), '.0f')} | {stages} | {_fmt(s.get('ate_m'), '.4f')} | "
                     f"{_fmt(s.get('ate_pct_extent'), '.2f')} | {_fmt(s.get('rre_median_deg'), '.3f')} | {mtxt} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folders", nargs="*", metavar="FOLDER", help="capture folders (default: the shared captures)")
    ap.add_argument("--out", default=str(REPO / "outputs" / "bench_captures"), help="output folder")
    ap.add_argument("--max-frames", type=int, metavar="N", help="first N frames of each capture")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="captures to run (folder names)")
    ap.add_argument("--skip-colmap", action="store_true", help="stvo-map all only")
    ap.add_argument("--mappers", default=",".join(MAPPERS),
                    help="COLMAP mappers, comma separated (default incremental,global; global where pycolmap has it)")
    ap.add_argument("--all-args", default="", metavar="'ARGS'", help="extra options of stvo-map all (quoted)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    a = ap.parse_args(argv)
    try:
        folders = capture_folders(a.folders)
        if a.only:
            folders = [f for f in folders if f.name in a.only]
            if not folders:
                raise InputError(f"--only {' '.join(a.only)}: no such capture folder")
        mappers = [m.strip() for m in a.mappers.split(",") if m.strip()]
        bad = [m for m in mappers if m not in MAPPERS]
        if bad:
            raise InputError(f"--mappers: unknown {bad}; choose from {', '.join(MAPPERS)}")
        if "global" in mappers and not has_global_mapper():
            print("bench_captures: this pycolmap has no global mapper (pycolmap.global_mapping): skipped", file=sys.stderr)
            mappers.remove("global")
    except InputError as e:
        print(f"bench_captures: {e}", file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    records = []
    for folder in folders:
        name = folder.name
        inp, gt_file = capture_input(folder)
        ref_t, ref_T = reference(inp, gt_file, a.max_frames)
        print(f"bench_captures: {name}: stvo-map all", file=sys.stderr, flush=True)
        rec = {"capture": name, "method": "stvo-map all", "input": str(inp)}
        rec.update(run_stvo(inp, gt_file, out / name / "stvo", a.max_frames, shlex.split(a.all_args), a.quiet))
        if "trajectory" in rec:
            rec["scores"] = trajectory_scores(*rec.pop("trajectory"), ref_t, ref_T)
            rec["map"] = map_scores(out / name / "stvo", inp)
        records.append(rec)
        vo_file = RunDir(out / name / "stvo").trajectory_vo
        if "scores" in rec and vo_file.is_file():  # the VO's poses before the global optimization: what
            # --no-global-opt writes (the same VO, the stage left out)
            from stvo.data import read_trajectory

            t_vo, T_vo = read_trajectory(vo_file)
            records.append({"capture": name, "method": "VO poses before global opt", "frames": rec["frames"],
                            "posed": rec["posed"], "breaks": rec["breaks"],
                            "scores": trajectory_scores(t_vo, T_vo, ref_t, ref_T)})
        if a.skip_colmap or "native_intrinsics" not in rec:
            continue
        for mapper in mappers:
            print(f"bench_captures: {name}: COLMAP {mapper}", file=sys.stderr, flush=True)
            c = {"capture": name, "method": f"COLMAP {mapper}", "input": str(inp)}
            try:
                c.update(run_colmap(inp, rec["native_intrinsics"], a.max_frames, mapper, a.quiet))
                t, T = c.pop("trajectory")
                c["scores"] = trajectory_scores(t, T, ref_t, ref_T) if len(t) >= 3 else {"error": "under 3 registered"}
            except STVOError as e:
                c["error"] = str(e)
            records.append(c)
    import pycolmap

    doc = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                       "pycolmap": pycolmap.__version__},
           "options": {"max_frames": a.max_frames, "all_args": a.all_args, "mappers": mappers,
                       "skip_colmap": a.skip_colmap},
           "records": records}
    write_json_atomic(out / "bench_captures.json", doc)
    print(table(records))
    print(f"bench_captures: {out / 'bench_captures.json'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
