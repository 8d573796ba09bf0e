"""``stvo-map all INPUT --out DIR``: video to mesh in one command (run + fuse + render + report).

Runs, in order, the stages of the subcommands (stvo_map.pipeline), with the options of ``run`` (the VO)
and ``fuse`` (the map) and their defaults:

1. ``run``: visual odometry on INPUT -> DIR (trajectory_tum.txt, keyframes.npz, run.json, ate.json);
2. ``fuse``: TSDF mesh and point cloud -> DIR/map (mesh.ply/.glb/.obj, points.ply, cameras.glb);
3. ``colmap-check`` (with --colmap): COLMAP structure-from-motion on the same frames, compared;
4. ``render``: figures -> DIR/render (map, trajectory against the ground truth, depth; --video:
   the fly-through MP4);
5. ``report.html`` in DIR: everything above on one page (its path is printed last), after a
   summary (stvo_map.summary): wall time of each stage, frames posed, tracking breaks, warnings,
   the files written.

The frames run at the automatic working size (``--resize auto``: DROID's 384x512 pixel budget,
aspect ratio kept, never upscaled), the map at its own budget (``--mvs-size``, 320x240 pixels);
docs/working_size.md.

With --rerun FILE.rrd, run and fuse log into one Rerun recording (``rerun FILE.rrd`` to look).
With ``--depth-prior dav2 --depth-weights PATH`` the monocular prior fills the map as in ``fuse``, and
with ``--matcher stvo`` it is the SAM's depth too, as in ``run`` (one model for both).

Ctrl-C / SIGTERM (stvo.utils.interrupt) stops the stage running at its next unit of work (it writes
what is complete, "partial": true); the later stages are not started; ``report.html`` shows what
there is; exit code 130 (SIGINT) or 143 (SIGTERM).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from stvo.errors import InputError
from stvo.utils.interrupt import current as current_stop
from stvo.utils.interrupt import is_stop_code
from stvo.io.run_dir import MAP_DIR, RENDER_DIR, REPORT_FILE, VIDEO_FILE, RunDir
from stvo_map.commands.args import calib_file_of, add_input_arg, add_rerun_arg, add_vo_args, parse_exports
from stvo_map.commands.depth_args import add_depth_prior_args
from stvo_map.commands.fuse import DEPTH_PRIOR_USE, add_map_args

EPILOG = """examples:
  stvo-map all outputs/scene/video.mkv --out outputs/all --calib outputs/scene/calib.txt \
      --gt outputs/scene/groundtruth.txt --video
  stvo-map all my_video.mp4 --out runs/v1 --intrinsics 525,525,319.5,239.5
  stvo-map all frames/ --out runs/f --calib calib.txt --colmap --video --rerun runs/f/run.rrd
  stvo-map all ../data/kitti/sequences/07 --out runs/k07 --preset kitti --resize 613x185 --max-frames 200
  stvo-map all my_video.mp4 --out runs/v2 --depth-prior dav2 --depth-weights depth_anything_v2_vits.pth
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "all",
        help=f"video -> trajectory, mesh, figures and {REPORT_FILE} in one command (run + fuse + render)",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_input_arg(p)
    p.add_argument("--out", required=True, metavar="DIR", help="run folder (created if needed)")
    # the option groups of `run` (the VO) and `fuse` (the map): the same definitions
    p.set_defaults(func=run, run_actions=add_vo_args(p), map_actions=add_map_args(p))
    p.add_argument("--exports", type=parse_exports, default=[], metavar="colmap,nerfstudio",
                   help=f"also export the keyframes as a COLMAP model / nerfstudio dataset (DIR/{MAP_DIR}/...)")
    p.add_argument("--colmap", action="store_true", help="also cross-check the trajectory with COLMAP SfM (colmap-check)")
    p.add_argument("--video", action="store_true", help=f"also render the fly-through video DIR/{RENDER_DIR}/{VIDEO_FILE}")
    add_rerun_arg(p, "frames, cameras, depths, trajectory and map")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_depth_prior_args(p, DEPTH_PRIOR_USE, description="the map's monocular prior, as fuse --depth-prior; "
                         "with --matcher stvo also the SAM's depth, as run --depth-prior (one model for both)")


STAGE_SECONDS: dict[str, float] = {}  # wall time of each stage chain of the latest `all`, for its summary


def _stage(name: str, what: str, call) -> int:
    """Run one command's chain of stages (``call()``, its exit code) unless a stop came before it;
    its wall time goes to :data:`STAGE_SECONDS`."""
    import time

    print(f"[all] stvo-map {name} {what}", flush=True)
    stop = current_stop()
    if stop.requested:  # stopped between stages: the next one is not started
        return stop.exit_code
    t = time.perf_counter()
    try:
        return int(call() or 0)
    finally:
        STAGE_SECONDS[name] = time.perf_counter() - t


def _print_summary(out: Path, quiet: bool) -> None:
    """The closing summary (stvo_map.summary): stages, frames, breaks, warnings, files."""
    import json

    from stvo_map.summary import all_end_lines, print_lines

    rd = RunDir(out)
    info = rd.read_info() or {}
    md = rd.map_dir()
    map_info = json.loads(md.summary.read_text()) if md.summary.is_file() else None
    files = [str(out / n) for n in info.get("outputs", [])]
    files += [str(md.path / n) for n in (map_info or {}).get("outputs", [])]
    files += [str(rd.render_dir().path) + "/", str(rd.report)]
    if not quiet:
        print_lines(all_end_lines(info, map_info, dict(STAGE_SECONDS), files), file=sys.stdout)


def run(args: argparse.Namespace) -> int:
    from stvo_map.commands import colmap_check, fuse, render
    from stvo_map.commands.run import run_options
    from stvo_map.pipeline import CheckOptions, ReportOptions, run_vo
    from viewers.run_render import RenderOptions

    out = Path(args.out)
    # every stage's options from the one command line; a bad value fails now, not after the VO
    map_opts = fuse.map_options(args, out=None, device=args.device, colmap="colmap" in args.exports,
                                nerfstudio="nerfstudio" in args.exports, progress=not args.quiet)
    map_opts.check()
    fr, cam, vo = run_options(args, rerun=None)
    if args.depth_prior != "none" or args.depth_weights is not None:  # a bad weights file fails now
        from stvo.utils.device import pick_device
        from stvo_map.commands.depth_args import load_depth_prior

        map_opts.depth_prior = load_depth_prior(args, pick_device(None if args.device == "auto" else args.device))
        vo.depth_prior.model, vo.depth_prior.only_stvo = map_opts.depth_prior, True
    STAGE_SECONDS.clear()
    rlog = None
    if args.rerun:
        from viewers.rerun_log import RerunLog

        rlog = RerunLog(args.rerun)  # a missing rerun-sdk fails before anything runs
    vo.rerun_log = rlog
    try:
        rc = _stage("run", f"{args.input} --out {out}", lambda: run_vo(fr, cam, vo).exit_code)
        if is_stop_code(rc):
            from viewers.report import write_report

            if not RunDir(out).info.is_file():  # stopped before the run wrote anything
                print("[all] stopped before the run wrote anything", flush=True)
                return rc
            print(f"[all] the run was interrupted: its partial result is in {out}; stopping", flush=True)
            print(f"[all] report of the partial run: {write_report(out).resolve()}")
            return rc
        if rc != 0:
            raise InputError(f"'stvo-map run' failed with exit code {rc}")
        rc = _stage("fuse", str(out), lambda: fuse.fuse(str(out), map_opts, rlog))
        if is_stop_code(rc):
            print(f"[all] stopped in fuse: the run and what fuse completed are in {out}", flush=True)
            return rc
        if rc != 0:
            raise InputError("'stvo-map fuse' failed")
        if args.colmap:
            # a self-calibrated run's camera is in its run.json (inputs.intrinsics_arg), which colmap-check reads;
            # otherwise the raw camera (run.json keeps the working one)
            calib = calib_file_of(args)
            check = CheckOptions(calib=calib, intrinsics=None if calib else args.intrinsics, progress=not args.quiet)
            rc = _stage("colmap-check", str(out), lambda: colmap_check.check(str(out), check))
            if is_stop_code(rc):
                print(f"[all] stopped in colmap-check: the run and the map are in {out}", flush=True)
                return rc
            if rc not in (0, 1):  # 1: too few frames registered; colmap_check.json says so, the report shows it
                raise InputError(f"'stvo-map colmap-check' failed with exit code {rc}")
    finally:
        if rlog is not None:
            rlog.close()
    images = ReportOptions(render=RenderOptions(video=args.video, progress=not args.quiet))
    rc = _stage("render", str(out), lambda: render.render(str(out), images))
    if is_stop_code(rc):
        return rc
    if rc != 0:
        raise InputError("'stvo-map render' failed")
    if rlog is not None:
        print(f"[all] Rerun recording: {rlog.path}  (look: rerun {rlog.path})")
    _print_summary(out, args.quiet)
    print(f"[all] report: {RunDir(out).report.resolve()}")
    return 0
