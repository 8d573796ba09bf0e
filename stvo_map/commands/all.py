"""``stvo-map all INPUT --out DIR``: video to mesh in one command (run + fuse + render + report).

Runs, in order, the same code as the subcommands, with their default settings:

1. ``run``: visual odometry on INPUT -> DIR (trajectory_tum.txt, keyframes.npz, run.json, ate.json);
2. ``fuse``: TSDF mesh and point cloud -> DIR/map (mesh.ply/.glb/.obj, points.ply, cameras.glb);
3. ``colmap-check`` (with --colmap): COLMAP structure-from-motion on the same frames, compared;
4. ``render``: figures -> DIR/render (map, trajectory against the ground truth, depth; --video:
   the fly-through MP4);
5. ``report.html`` in DIR: everything above on one page (its path is printed last).

With --rerun FILE.rrd, run and fuse log into one Rerun recording (``rerun FILE.rrd`` to look).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from stvo.errors import EXIT_INTERRUPTED, InputError

EPILOG = """examples:
  stvo-map all my_video.mp4 --out runs/v1 --intrinsics 525,525,319.5,239.5
  stvo-map all frames/ --out runs/f --calib calib.txt --colmap --video --rerun runs/f/run.rrd
  stvo-map all ../data/kitti/sequences/07 --out runs/k07 --preset kitti --resize 613x185 --max-frames 200
"""
EXPORTS = ("colmap", "nerfstudio")


def _exports(text: str) -> list[str]:
    items = [w.strip().lower() for w in text.split(",") if w.strip()]
    bad = [w for w in items if w not in EXPORTS]
    if bad or not items:
        raise argparse.ArgumentTypeError(f"unknown export(s) {bad or text!r}; choose from {','.join(EXPORTS)}")
    return items


def add_parser(sub) -> None:
    from stvo.vo.config import PRESET_NAMES

    p = sub.add_parser(
        "all",
        help="video -> trajectory, mesh, figures and report.html in one command (run + fuse + render)",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("input", metavar="INPUT",
                   help="video file, image folder, or a TUM / EuRoC / KITTI / ETH3D / TartanAir sequence folder")
    p.add_argument("--out", required=True, metavar="DIR", help="run folder (created if needed)")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--calib", metavar="FILE", help="calibration file 'fx fy cx cy [k1 k2 p1 p2 [k3]]' (as for run)")
    cam.add_argument("--intrinsics", metavar="fx,fy,cx,cy", help="pinhole intrinsics of the raw images")
    p.add_argument("--matcher", choices=["auto", "dis", "stvo"], default="auto", help="as for run (default auto)")
    p.add_argument("--weights", metavar="PATH", help="STVO / DROID checkpoint for --matcher stvo")
    p.add_argument("--preset", choices=PRESET_NAMES, default="default", help="VO parameters (as for run)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one VO parameter (repeatable)")
    p.add_argument("--stride", type=int, default=1, metavar="N", help="use every N-th frame")
    p.add_argument("--resize", metavar="WxH", help="resize frames before cropping to multiples of 8")
    p.add_argument("--max-frames", type=int, metavar="N", help="process at most N frames")
    p.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default)")
    p.add_argument("--gt", metavar="FILE", help="ground-truth trajectory (TUM, KITTI or EuRoC csv)")
    p.add_argument("--exports", type=_exports, default=[], metavar="colmap,nerfstudio",
                   help="also export the keyframes as a COLMAP model / nerfstudio dataset (DIR/map/...)")
    p.add_argument("--colmap", action="store_true", help="also cross-check the trajectory with COLMAP SfM (colmap-check)")
    p.add_argument("--video", action="store_true", help="also render the fly-through video DIR/render/flythrough.mp4")
    p.add_argument("--rerun", metavar="FILE.rrd", default=None,
                   help="log frames, cameras, depths, trajectory and map to a Rerun recording (needs rerun-sdk)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _subcommand(name: str, argv: list[str], rerun_log=None) -> int:
    from stvo_map.cli import build_parser

    print(f"[all] stvo-map {name.replace('_', '-')} {' '.join(argv)}", flush=True)
    args = build_parser(only=name).parse_args([name.replace("_", "-")] + argv)
    args.rerun_log = rerun_log
    return int(args.func(args) or 0)


def run(args: argparse.Namespace) -> int:
    from viewers.report import REPORT_FILE

    out = Path(args.out)
    rlog = None
    if args.rerun:
        from viewers.rerun_log import RerunLog

        rlog = RerunLog(args.rerun)  # a missing rerun-sdk fails before anything runs
    try:
        run_argv = [args.input, "--out", str(out), "--matcher", args.matcher, "--preset", args.preset,
                    "--stride", str(args.stride), "--device", args.device]
        for flag, value in (("--calib", args.calib), ("--intrinsics", args.intrinsics), ("--weights", args.weights),
                            ("--resize", args.resize), ("--gt", args.gt),
                            ("--max-frames", None if args.max_frames is None else str(args.max_frames))):
            if value is not None:
                run_argv += [flag, value]
        for s in args.set:
            run_argv += ["--set", s]
        if args.quiet:
            run_argv.append("--quiet")
        rc = _subcommand("run", run_argv, rlog)
        if rc == EXIT_INTERRUPTED:
            from viewers.report import write_report

            print(f"[all] the run was interrupted: its partial result is in {out}; stopping", flush=True)
            print(f"[all] report of the partial run: {write_report(out).resolve()}")
            return rc
        if rc != 0:
            raise InputError(f"'stvo-map run' failed with exit code {rc}")
        fuse_argv = [str(out)] + [f"--{e}" for e in args.exports] + (["--no-progress"] if args.quiet else [])
        if _subcommand("fuse", fuse_argv, rlog) != 0:
            raise InputError("'stvo-map fuse' failed")
        if args.colmap:
            argv = [str(out)] + (["--quiet"] if args.quiet else [])
            if args.calib or args.intrinsics:  # the raw camera (run.json keeps the working one)
                argv += ["--calib", args.calib] if args.calib else ["--intrinsics", args.intrinsics]
            rc = _subcommand("colmap_check", argv)
            if rc not in (0, 1):  # 1: too few frames registered; colmap_check.json says so, the report shows it
                raise InputError(f"'stvo-map colmap-check' failed with exit code {rc}")
    finally:
        if rlog is not None:
            rlog.close()
    render_argv = [str(out)] + (["--video"] if args.video else []) + (["--quiet"] if args.quiet else [])
    if _subcommand("render", render_argv) != 0:
        raise InputError("'stvo-map render' failed")
    if rlog is not None:
        print(f"[all] Rerun recording: {rlog.path}  (look: rerun {rlog.path})")
    print(f"[all] report: {(out / REPORT_FILE).resolve()}")
    return 0
