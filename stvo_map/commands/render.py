"""``stvo-map render RUN_DIR``: headless images of a run's map, trajectory and keyframe depths, and its report.

Reads what ``stvo-map run`` / ``stvo-map fuse`` wrote (``keyframes.npz``, ``trajectory_tum.txt``,
``run.json``, ``ate.json``, ``map/mesh.ply`` / ``map/points.ply``) and writes into ``--out``
(default ``RUN_DIR/render``):

  map.png          the mesh (the point cloud if there is no mesh) from above, with the camera
                   trajectory (blue = start, red = end) and the keyframe frustums
  mesh.png         only with --what mesh: the mesh;  points.png: only with --what points
  trajectory.png   top view + x/y/z over time: the ground truth (the --gt file, or the dataset's
                   own, e.g. KITTI's), the estimate Sim(3)-aligned onto it, and COLMAP's trajectory
                   when colmap-check ran (also as PDF, see --figure-formats)
  trajectory_error.png  with ground truth: the aligned estimate coloured by its position error
  depth_NNNNNN.png inverse depth of a few keyframes (NNNNNN = the keyframe's input frame index),
                   one colour range for all of them (near: red, far: blue, no depth: black)
  flythrough.mp4   with --video: the camera path through the mesh (OpenCV MP4)
  compare_trajectories.png  with --compare: several runs in one figure against the ground truth
  render.json      seconds, peak memory and warnings of this render

and ``RUN_DIR/report.html`` (unless --no-report): one self-contained page with the run's inputs,
timings, accuracy, figures, map and warnings, for a browser on a laptop or a phone.

``--view keyframe:K`` renders the map from keyframe K's pose and intrinsics instead (its exact view).

Ctrl-C / SIGTERM stops after the current image (stvo.utils.interrupt): the images written are kept,
render.json says "partial": true, exit code 130 / 143. The fly-through stops after its current video
frame and is then not written at all (it is rendered into a temporary file, renamed when complete).
"""
from __future__ import annotations

import argparse
import sys

from stvo.errors import InputError
from stvo.io.run_dir import COMPARE_FILE, MAP_DIR, POINTS_FILE, RENDER_DIR, REPORT_FILE, VIDEO_FILE, RunDir, mesh_file
from stvo_map.commands.args import choice_list
from viewers.run_render import (DEFAULT_FIGURE_FORMATS, DEFAULT_WHAT, DEPTH_KEYFRAMES, FIGURE_FORMATS, WHAT,
                                RenderOptions)

EPILOG = """examples:
  stvo-map render outputs/run
  stvo-map render runs/kitchen
  stvo-map render runs/kitchen --what map --elevation 90 --size 1280x960
  stvo-map render runs/kitchen --what mesh --view keyframe:5 --out /tmp/kf5
  stvo-map render runs/kitti07 --what mesh --elevation 90 --no-cameras --out /tmp/top
  stvo-map render runs/kitchen --video --video-size 640x480
  stvo-map render runs/kitti07_stvo --compare runs/kitti07_dis --figure-formats png,pdf,svg
  stvo-map render --compare runs/a runs/b --out figures/
"""
MIN_IMAGE_PX = 16  # smallest rendered side: a frustum or a trajectory still reads at 16 pixels


_what = choice_list(WHAT, "item")


def _size(text: str) -> tuple[int, int]:
    from stvo.data.preprocess import parse_resize  # the one WxH parser

    try:
        size = parse_resize(text)
    except InputError:
        size = None
    if not isinstance(size, tuple):
        raise argparse.ArgumentTypeError(f"expected WxH like 960x720, got {text!r}")
    w, h = size
    if w < MIN_IMAGE_PX or h < MIN_IMAGE_PX:
        raise argparse.ArgumentTypeError(f"image size {w}x{h} is too small (at least {MIN_IMAGE_PX}x{MIN_IMAGE_PX})")
    return w, h


def add_parser(sub) -> None:
    p = sub.add_parser(
        "render",
        help=f"headless images of a run (map, trajectory vs ground truth, depths), fly-through video, {REPORT_FILE}",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", metavar="RUN_DIR", nargs="?", default=None,
                   help="folder written by 'stvo-map run' (and 'stvo-map fuse'); optional with --compare")
    p.add_argument("--out", default=None, metavar="DIR", help=f"output folder (default RUN_DIR/{RENDER_DIR})")
    p.add_argument("--what", type=_what, default=None,
                   help=f"comma separated among {','.join(WHAT)} (default {','.join(DEFAULT_WHAT)}: what exists)")
    p.add_argument("--map-dir", default=None, metavar="DIR", help=f"folder with {mesh_file('ply')} / {POINTS_FILE} (default RUN_DIR/{MAP_DIR})")
    p.add_argument("--view", default="overview", help="'overview' (default) or 'keyframe:K' (keyframe K's own view)")
    p.add_argument("--size", type=_size, default=(960, 720), metavar="WxH", help="overview image size (default 960x720)")
    p.add_argument("--elevation", type=float, default=None, help="overview angle above the horizon in degrees (90: bird's-eye)")
    p.add_argument("--azimuth", type=float, default=0.0, help="overview rotation about the up axis in degrees")
    p.add_argument("--backend", choices=["raycast", "open3d", "auto"], default="raycast",
                   help="renderer (default raycast: exact, no GPU; open3d: OffscreenRenderer, needs Vulkan/EGL)")
    p.add_argument("--shading", type=float, default=None, metavar="S",
                   help="share of the colour modulated by the viewing angle, 0..1 (default 0.35 overview, 0 keyframe view)")
    p.add_argument("--no-cull", action="store_true", help="draw back faces too (meshes not oriented towards the cameras)")
    p.add_argument("--no-cameras", action="store_true",
                   help="overviews without the trajectory and the keyframe frustums (the map alone)")
    p.add_argument("--depth-keyframes", type=int, default=DEPTH_KEYFRAMES, metavar="N",
                   help=f"number of keyframes with a depth image (default {DEPTH_KEYFRAMES}; 0: all)")
    p.add_argument("--figure-formats", type=_figure_formats, default=DEFAULT_FIGURE_FORMATS, metavar="FMT,...",
                   help=f"trajectory figure formats among {','.join(FIGURE_FORMATS)} (default {','.join(DEFAULT_FIGURE_FORMATS)})")
    p.add_argument("--compare", nargs="+", default=None, metavar="RUN_DIR",
                   help=f"also draw these runs (and RUN_DIR) in one figure against the ground truth: OUT/{COMPARE_FILE}")
    p.add_argument("--video", action="store_true", help=f"also write the fly-through {VIDEO_FILE} (camera path through the mesh)")
    p.add_argument("--video-size", type=_size, default=None, metavar="WxH", help="fly-through size (default: the keyframes' size)")
    p.add_argument("--video-frames", type=int, default=None, metavar="N", help="most fly-through frames (default 300)")
    p.add_argument("--video-fps", type=float, default=None, metavar="FPS", help="fly-through frame rate (default 15)")
    p.add_argument("--no-report", action="store_true", help=f"do not write RUN_DIR/{REPORT_FILE}")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _figure_formats(text: str) -> tuple[str, ...]:
    items = choice_list(FIGURE_FORMATS, "figure format", file_suffixes=True)(text)
    return tuple(dict.fromkeys(["png"] + items))  # the PNG is always written (the report embeds it)


def render_options(args: argparse.Namespace) -> RenderOptions:
    """The :class:`viewers.run_render.RenderOptions` of ``render``'s arguments."""
    return RenderOptions(what=args.what, map_dir=args.map_dir, view=args.view, size=args.size,
                         elevation=args.elevation, azimuth=args.azimuth, backend=args.backend, shading=args.shading,
                         cull=not args.no_cull, cameras=not args.no_cameras, depth_keyframes=args.depth_keyframes,
                         figure_formats=args.figure_formats, video=args.video, video_size=args.video_size,
                         video_frames=args.video_frames, video_fps=args.video_fps, progress=not args.quiet)


def run(args: argparse.Namespace) -> int:
    from stvo.io.run_dir import RenderDir
    from stvo_map.pipeline import ReportOptions
    from viewers.run_render import compare_runs

    opts = render_options(args)
    if args.run_dir is None:
        if not args.compare:
            raise InputError("give RUN_DIR (or --compare RUN_DIR...)")
        out = RunDir(args.compare[0]).render_dir(args.out).path
        path = compare_runs(RenderDir(out).compare, list(args.compare), opts.figure_formats)
        print(f"  wrote {path}")
        return 0
    return render(args.run_dir, ReportOptions(render=opts, out=args.out, compare=args.compare,
                                              html=not args.no_report))


def render(run_dir: str, opts) -> int:
    """The report stage on ``run_dir`` (:func:`stvo_map.pipeline.report`) and what ``render`` prints."""
    from stvo.utils.interrupt import current as current_stop
    from stvo_map.pipeline import report

    rep = report(RunDir(run_dir), opts)
    for p in rep.written:
        print(f"  wrote {p}")
    if rep.html is not None:
        print(f"  wrote {rep.html}")
    if rep.partial:
        print(f"stvo-map render: stopped: {len(rep.written)} images written, the others not "
              f"({rep.record.name} says partial)", file=sys.stderr)
    return current_stop().exit_code
