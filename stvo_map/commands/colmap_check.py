"""``stvo-map colmap-check RUN_DIR``: cross-check a VO trajectory against COLMAP structure-from-motion.

Runs COLMAP (pycolmap, CPU: SIFT, sequential matching, incremental mapping) with the run's camera
KNOWN and FIXED on the frames the run used (same input, frame selection and working resolution, read
from RUN_DIR/run.json; --stride N keeps every N-th of them), then compares: fraction of frames
COLMAP registered, Sim(3) ATE of the VO trajectory against COLMAP's on the frames both have, and,
with ground truth, the ATE of each against it.

Writes into --out (default RUN_DIR), each atomically:

  colmap_check.json           status, COLMAP statistics, the comparison, settings, seconds
  colmap_trajectory_tum.txt   COLMAP's camera-to-world poses of the registered frames (its own scale)
  colmap_sfm/                 the COLMAP model (cameras.bin images.bin points3D.bin ...)

With --input PATH instead of RUN_DIR, COLMAP runs on any sequence open_input reads (video, image
folder, dataset) for reference numbers (against its ground truth, if any); --out is then required.

Exit codes: 0 compared; 1 COLMAP registered fewer than 3 frames (colmap_check.json says so);
2 bad input; 130 / 143 stopped by Ctrl-C / SIGTERM (stvo.utils.interrupt: between COLMAP's steps,
colmap_check.json says "status": "stopped", "partial": true; an earlier model is left as it was).
"""
from __future__ import annotations

import argparse
import sys

from stvo.errors import InputError
from stvo.io.run_dir import RUN_JSON, TRAJECTORY_FILE
from stvo_map.commands.args import parse_intrinsics, parse_resize

EPILOG = """examples:
  stvo-map colmap-check outputs/run
  stvo-map colmap-check out/kitti07 --stride 2
  stvo-map colmap-check out/room --max-frames 60 --out out/room/check
  stvo-map colmap-check --input datasets/tartanair/P000 --out out/p000_colmap
  stvo-map colmap-check --input video.mp4 --intrinsics 525,525,319.5,239.5 --resize 320x240 --out out/v
"""


def add_parser(sub) -> None:
    from stvo_map.colmap.check import DEFAULT_MAX_FEATURES, DEFAULT_OVERLAP

    p = sub.add_parser(
        "colmap-check",
        help="cross-check a run's trajectory against COLMAP structure-from-motion (pycolmap)",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", metavar="RUN_DIR", nargs="?", default=None,
                   help=f"output folder of 'stvo-map run' ({RUN_JSON}, {TRAJECTORY_FILE})")
    p.add_argument("--input", metavar="PATH", default=None,
                   help="without RUN_DIR: run COLMAP on this video / image folder / sequence; with RUN_DIR: "
                        f"the run's input when the path recorded in {RUN_JSON} does not resolve from here")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--calib", metavar="FILE", help="calibration file 'fx fy cx cy [k1 k2 p1 p2 [k3]]' of the raw images")
    cam.add_argument("--intrinsics", metavar="fx,fy,cx,cy", help="pinhole intrinsics of the raw images")
    p.add_argument("--resize", metavar="WxH", help="with --input only: resize frames (a run's own size is reused)")
    p.add_argument("--stride", type=int, default=1, metavar="N", help="use every N-th frame (of the run's frames)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="use at most N frames (after --stride)")
    p.add_argument("--out", metavar="DIR", default=None, help="output folder (default RUN_DIR)")
    p.add_argument("--overlap", type=int, default=DEFAULT_OVERLAP, metavar="N",
                   help=f"sequential matching: match each frame with the next N (default {DEFAULT_OVERLAP})")
    p.add_argument("--max-features", type=int, default=DEFAULT_MAX_FEATURES, metavar="N",
                   help=f"SIFT features per image (default {DEFAULT_MAX_FEATURES})")
    p.add_argument("--threads", type=int, default=-1, metavar="N", help="CPU threads for COLMAP (default all)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def _fmt_ate(d: dict | None, unit: str = "") -> str:
    if not d:
        return "n/a"
    if "error" in d:
        return f"n/a ({d['error']})"
    rel = d.get("rmse_relative")
    return f"{d['rmse']:.4g}{unit}" + (f" ({100 * rel:.2f}% of path)" if rel is not None else "")


def check_options(args: argparse.Namespace):
    """The :class:`stvo_map.pipeline.CheckOptions` of ``colmap-check``'s arguments."""
    from stvo_map.pipeline import CheckOptions

    return CheckOptions(out=args.out, input=args.input, calib=args.calib, intrinsics=args.intrinsics,
                        stride=args.stride, max_frames=args.max_frames, overlap=args.overlap,
                        max_features=args.max_features, threads=args.threads, progress=not args.quiet)


def run(args: argparse.Namespace) -> int:
    opts = check_options(args)
    opts.check()
    if args.run_dir is None and args.input is None:
        raise InputError("give a RUN_DIR (output of 'stvo-map run') or --input PATH")
    if args.run_dir is None and args.out is None:
        raise InputError("--input without RUN_DIR needs --out DIR")
    if args.run_dir is not None and args.resize is not None:
        raise InputError("--resize is for --input without RUN_DIR; a run's frames keep the run's size")
    if args.run_dir is not None:
        return check(args.run_dir, opts)
    from stvo.utils.interrupt import current as current_stop
    from stvo_map.colmap.check import colmap_check_input

    current_stop().enter("COLMAP step")  # Ctrl-C / SIGTERM: stop between features, matching and mapping
    report = colmap_check_input(args.input, args.out, calib=args.calib, intrinsics=parse_intrinsics(args.intrinsics),
                                resize=parse_resize(args.resize), stride=args.stride, max_frames=args.max_frames,
                                config=opts.sfm_config(), progress=opts.progress)
    return _print_report(report, args.out)


def check(run_dir: str, opts) -> int:
    """The checks stage on ``run_dir`` (:func:`stvo_map.pipeline.checks`) and what ``colmap-check``
    prints; 0, 1 (too few frames registered: colmap_check.json says so) or the stop's exit code."""
    from stvo.io.run_dir import RunDir
    from stvo_map.pipeline import checks

    return _print_report(checks(RunDir(run_dir), opts), opts.out or run_dir)


def _print_report(report: dict, out) -> int:
    from stvo.io.run_dir import RunDir
    from stvo.utils.interrupt import current as current_stop

    c = report["colmap"]
    if report["status"] == "stopped":
        print(f"stvo-map colmap-check: {report['message']} -> {RunDir(out).colmap_check} (partial)", file=sys.stderr)
        return current_stop().exit_code
    if report["status"] != "ok":
        print(f"stvo-map colmap-check: {report['message']} -> {RunDir(out).colmap_check}", file=sys.stderr)
        return 1
    msg = f"stvo-map colmap-check: COLMAP registered {c['registered']}/{c['frames']} frames"
    cmp = report["comparison"] or {}
    if "vo_vs_colmap" in cmp:
        msg += f"; VO vs COLMAP ATE {_fmt_ate(cmp['vo_vs_colmap'])} on {cmp['common_frames']} frames"
    if "vo_vs_colmap_metric" in cmp:
        m = cmp["vo_vs_colmap_metric"]
        if "rmse" in m:
            msg += f" = {m['rmse']:.4g} m with COLMAP aligned to ground truth"
    if "colmap_vs_gt" in cmp:
        msg += f"; vs ground truth: COLMAP {_fmt_ate(cmp['colmap_vs_gt'], ' m')}"
    if "vo_vs_gt_common" in cmp:
        msg += f", VO {_fmt_ate(cmp['vo_vs_gt_common'], ' m')}"
    print(msg + f" -> {out}", file=sys.stderr)
    return 0
