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
import time
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.eval.align import scale_poses
from stvo.utils.interrupt import StopRequested, current as current_stop
from stvo_map.commands.args import choice_list
from stvo.io.run_dir import (COMPARE_FILE, KEYFRAMES_FILE, MAP_DIR, POINTS_FILE, RENDER_DIR, REPORT_FILE, VIDEO_FILE,
                             RenderDir, RunDir, mesh_file)

WHAT = ("map", "mesh", "points", "trajectory", "depth")
DEFAULT_WHAT = ("map", "trajectory", "depth")
DEPTH_KEYFRAMES = 4  # keyframes (evenly spaced) that get a depth image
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
FIGURE_FORMATS = ("png", "pdf", "svg")
DEFAULT_FIGURE_FORMATS = ("png", "pdf")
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


def _trajectory_pngs(out: Path, run_dir: Path, formats: tuple[str, ...], warnings: list[str]) -> list[Path]:
    from viewers.run_trajectories import load_run_trajectories
    from viewers.trajectory_figures import run_figures

    rt = load_run_trajectories(run_dir)
    warnings += rt.warnings
    return run_figures(out, rt, also=tuple(f for f in formats if f != "png"))


def _depth_pngs(out: Path, kfs, n: int) -> list[Path]:
    from viewers.flow_render import DEPTH_PERCENTILES, inverse_depth_to_color
    from viewers.image_io import write_png

    K = len(kfs)
    idx = np.arange(K) if n <= 0 or n >= K else np.unique(np.rint(np.linspace(0, K - 1, n)).astype(int))
    disps = kfs.disps_up[idx]
    valid = np.isfinite(disps) & (disps > 0)
    if not valid.any():
        raise InputError(f"{KEYFRAMES_FILE}: the keyframes have no valid inverse depth")
    lo, hi = np.percentile(disps[valid], DEPTH_PERCENTILES)
    hi = hi if hi > lo else lo + 1.0
    paths = []
    for k in idx:
        if current_stop().requested:  # Ctrl-C: the images written so far are kept
            break
        p = RenderDir(out).depth(kfs.source_index[k])  # raw input frame number
        write_png(p, inverse_depth_to_color(kfs.disps_up[k], vmin=float(lo), vmax=float(hi)))
        paths.append(p)
    return paths


def _parse_view(text: str, kfs):
    from viewers.map_render import keyframe_camera

    if text == "overview":
        return None
    if text.startswith("keyframe:"):
        if kfs is None:
            raise InputError(f"--view keyframe:K needs RUN_DIR/{KEYFRAMES_FILE}")
        try:
            k = int(text.split(":", 1)[1])
        except ValueError:
            raise InputError(f"--view: expected keyframe:K with an integer K, got '{text}'") from None
        if not -len(kfs) <= k < len(kfs):
            raise InputError(f"--view: keyframe {k} out of range (the run has {len(kfs)} keyframes)")
        return keyframe_camera(kfs.T_wc[k], kfs.intrinsics[k], kfs.image_size)
    raise InputError(f"--view: expected 'overview' or 'keyframe:K', got '{text}'")


def _compare(args, out: Path) -> Path:
    from viewers.run_trajectories import load_run_trajectories
    from viewers.trajectory_figures import compare_figure

    dirs = ([args.run_dir] if args.run_dir else []) + list(args.compare)
    dirs = list(dict.fromkeys(dirs))
    for d in dirs:
        if not Path(d).is_dir():
            raise InputError(f"--compare: run folder not found: {d}")
    runs = [load_run_trajectories(d) for d in dirs]
    for r in runs:
        for w in r.warnings:
            print(f"stvo-map render: warning: {r.label}: {w}")
    return compare_figure(RenderDir(out).compare, runs, also=tuple(f for f in args.figure_formats if f != "png"))


def run(args: argparse.Namespace) -> int:
    from stvo.utils.memory import peak_memory_mb

    t0 = time.perf_counter()
    if args.run_dir is None:
        if not args.compare:
            raise InputError("give RUN_DIR (or --compare RUN_DIR...)")
        out = RunDir(args.compare[0]).render_dir(args.out).path
        path = _compare(args, out)
        print(f"  wrote {path}")
        return 0
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise InputError(f"run folder not found: {run_dir}")
    out = RunDir(run_dir).render_dir(args.out).path
    warnings: list[str] = []
    stop = current_stop()
    stop.enter("image")  # Ctrl-C / SIGTERM: the images done are kept, render.json says partial
    written = _render_run(args, run_dir, out, warnings)
    if args.compare and not stop.requested:
        written.append(_compare(args, out))
    for w in warnings:
        print(f"stvo-map render: warning: {w}")
    from stvo.utils.atomic import write_json_atomic

    record = {"command": "stvo-map render", "seconds": round(time.perf_counter() - t0, 3),
              "peak_memory_mb": peak_memory_mb(), "warnings": warnings,
              "outputs": [p.name for p in written], "partial": stop.requested}
    write_json_atomic(RenderDir(out).record, record)
    for p in written:
        print(f"  wrote {p}")
    if not args.no_report:
        from viewers.report import write_report

        print(f"  wrote {write_report(run_dir, render_dir=out)}")
    if stop.requested:
        print(f"stvo-map render: stopped: {len(written)} images written, the others not "
              f"({RenderDir(out).record.name} says partial)", file=sys.stderr)
    return stop.exit_code


def _render_run(args: argparse.Namespace, run_dir: Path, out: Path, warnings: list[str]) -> list[Path]:
    from viewers.map_render import KeyframeCameras, MapRenderConfig, render_map
    from viewers.raycast_renderer import SHADING, RasterConfig
    from viewers.render_camera import OVERVIEW_ELEVATION_DEG

    rd = RunDir(run_dir)
    md = rd.map_dir(args.map_dir)
    rend = rd.render_dir(out)
    map_dir = md.path
    explicit = args.what is not None
    what = list(dict.fromkeys(args.what or DEFAULT_WHAT))
    kf_path = rd.keyframes
    kfs = rd.load_keyframes() if kf_path.is_file() else None
    mesh = md.find_mesh()
    points = md.find_points()
    cam = _parse_view(args.view, kfs)
    # a keyframe view shows the fused colours as the keyframe saw them; overviews get shape cues
    shading = args.shading if args.shading is not None else (SHADING if cam is None else 0.0)
    if not 0.0 <= shading <= 1.0:
        raise InputError(f"--shading must be in [0, 1], got {shading}")
    cfg = MapRenderConfig(
        width=args.size[0], height=args.size[1],
        elevation_deg=OVERVIEW_ELEVATION_DEG if args.elevation is None else args.elevation,
        azimuth_deg=args.azimuth, backend=args.backend, raster=RasterConfig(shading=shading, cull_backfaces=not args.no_cull),
    )
    # `stvo-map fuse --scale` scales the map: draw the cameras in the map's units
    scale = md.scale()
    trajectory = frustums = None
    if cam is None and not args.no_cameras:  # the trajectory and frustums are drawn on overviews only
        if rd.trajectory.is_file():
            trajectory = scale_poses(rd.read_trajectory()[1], scale)
        elif kfs is not None:
            trajectory = scale_poses(kfs.T_wc, scale)
        if kfs is not None:
            frustums = KeyframeCameras(scale_poses(kfs.T_wc, scale), kfs.intrinsics, kfs.image_size)
    elif scale != 1.0:
        cam.T_wc = scale_poses(cam.T_wc[None], scale)[0]

    sources = {"map": mesh or points, "mesh": mesh, "points": points}
    jobs = [(item, sources[item]) for item in what if item in sources]  # (item, source)
    written: list[Path] = []
    skipped: list[str] = []
    stop = current_stop()
    for item, src in jobs:
        if stop.requested:
            break
        if src is None:
            msg = f"no {'mesh or point cloud' if item == 'map' else item} in {map_dir} (run 'stvo-map fuse {run_dir}' first)"
            if explicit:
                raise InputError(msg)
            skipped.append(msg)
            continue
        render_map(src, rend.image(item), camera=cam, trajectory=trajectory, keyframes=frustums, config=cfg)
        written.append(rend.image(item))
    if "trajectory" in what and not stop.requested:
        if rd.trajectory.is_file():
            written += _trajectory_pngs(out, run_dir, args.figure_formats, warnings)
        elif kfs is not None:  # an interrupted run without a full trajectory: the keyframes alone
            from viewers.trajectory_plot import PlotStyle, plot_trajectories

            plot_trajectories(rend.trajectory, {"keyframes": kfs.T_wc},
                              PlotStyle(title=f"{run_dir.name}: {len(kfs)} keyframes"),
                              also=tuple(f for f in args.figure_formats if f != "png"))
            written.append(rend.trajectory)
        elif explicit:
            raise InputError(f"{run_dir}: no {rd.trajectory.name} or {rd.keyframes.name}")
        else:
            skipped.append(f"no {rd.trajectory.name} or {rd.keyframes.name}")
    if "depth" in what and not stop.requested:
        if kfs is not None:
            written += _depth_pngs(out, kfs, args.depth_keyframes)
        elif explicit:
            raise InputError(f"keyframe file not found: {kf_path}")
        else:
            skipped.append(f"no {kf_path.name}")
    if args.video and not stop.requested:
        if mesh is None and points is None:
            raise InputError(f"--video: no mesh or point cloud in {map_dir} (run 'stvo-map fuse {run_dir}' first)")
        if kfs is None:
            raise InputError(f"--video: keyframe file not found: {kf_path} (the video uses the keyframes' camera)")
        try:
            written.append(_video(args, rend.video, mesh or points, rd, kfs, scale, cfg))
        except StopRequested:  # stopped mid-video: no video written (render.json says partial)
            pass
    if not written and not stop.requested:
        raise InputError(f"{run_dir}: nothing to render ({'; '.join(skipped)})")
    for s in skipped:
        print(f"stvo-map render: skipped: {s}")
    return written


def _video(args, path: Path, src: Path, rd: RunDir, kfs, scale: float, cfg) -> Path:
    from viewers.flythrough import FlythroughConfig, write_flythrough
    from viewers.geometry_io import load_geometry

    if rd.trajectory.is_file():
        T = scale_poses(rd.read_trajectory()[1], scale)
    else:
        T = scale_poses(kfs.T_wc, scale)
    fc = FlythroughConfig()
    if args.video_frames is not None:
        if args.video_frames < 1:
            raise InputError(f"--video-frames must be at least 1, got {args.video_frames}")
        fc.max_frames = args.video_frames
    if args.video_fps is not None:
        if not args.video_fps > 0:
            raise InputError(f"--video-fps must be positive, got {args.video_fps}")
        fc.fps = args.video_fps
    if args.video_size is not None:
        fc.width, fc.height = args.video_size
    # the keyframe view's look: fused colours as seen (no shading), back faces culled
    from dataclasses import replace

    vcfg = replace(cfg, raster=replace(cfg.raster, shading=0.0 if args.shading is None else args.shading))
    write_flythrough(path, load_geometry(src), T, kfs.intrinsics[0], kfs.image_size, fc, vcfg,
                     progress=not args.quiet)
    return path
