"""The images of a run folder (what ``stvo-map render`` writes): map, trajectory, keyframe depths, fly-through.

Reads what ``run`` / ``fuse`` wrote (through :class:`stvo.io.run_dir.RunDir`: ``keyframes.npz``,
``trajectory_tum.txt``, ``run.json``, ``ate.json``, ``map/mesh.ply`` / ``map/points.ply``) and writes
the images into the render folder (:class:`stvo.io.run_dir.RenderDir`). The stop policy
(:mod:`stvo.utils.interrupt`) is looked at before each image; a stopped fly-through is not written.

Example:
    >>> written = render_run(Path("runs/kitchen"), Path("runs/kitchen/render"), RenderOptions(), warnings=[])
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.eval.align import scale_poses
from stvo.io.run_dir import KEYFRAMES_FILE, RenderDir, RunDir
from stvo.utils.interrupt import StopRequested, current as current_stop

WHAT = ("map", "mesh", "points", "trajectory", "depth")
DEFAULT_WHAT = ("map", "trajectory", "depth")
DEPTH_KEYFRAMES = 4  # keyframes (evenly spaced) that get a depth image
FIGURE_FORMATS = ("png", "pdf", "svg")
DEFAULT_FIGURE_FORMATS = ("png", "pdf")


@dataclass
class RenderOptions:
    """What to render and how (the options of ``stvo-map render``).

    Attributes:
        what: items among :data:`WHAT`; None: :data:`DEFAULT_WHAT`, each where its data exists
            (an item asked for explicitly and missing is an :class:`InputError`).
        map_dir: folder with the mesh / point cloud (None: ``RUN_DIR/map``).
        view: ``"overview"`` or ``"keyframe:K"`` (keyframe K's own view).
        size: overview image ``(W, H)``.
        elevation / azimuth: overview angles in degrees (None: the renderer's default elevation).
        backend: ``raycast``, ``open3d`` or ``auto``.
        shading: share of the colour modulated by the viewing angle (None: the renderer's default on
            overviews, 0 in a keyframe view).
        cull: cull back faces; cameras: draw the trajectory and keyframe frustums on overviews.
        depth_keyframes: keyframes with a depth image (0: all).
        figure_formats: trajectory figure formats (the PNG is always among them).
        video: also the fly-through; video_size / video_frames / video_fps: its size, most frames,
            frame rate (None: the fly-through's defaults).
        progress: progress bar of the fly-through.
    """

    what: tuple[str, ...] | None = None
    map_dir: str | None = None
    view: str = "overview"
    size: tuple[int, int] = (960, 720)
    elevation: float | None = None
    azimuth: float = 0.0
    backend: str = "raycast"
    shading: float | None = None
    cull: bool = True
    cameras: bool = True
    depth_keyframes: int = DEPTH_KEYFRAMES
    figure_formats: tuple[str, ...] = DEFAULT_FIGURE_FORMATS
    video: bool = False
    video_size: tuple[int, int] | None = None
    video_frames: int | None = None
    video_fps: float | None = None
    progress: bool = True


def trajectory_pngs(out: Path, run_dir: Path, formats: tuple[str, ...], warnings: list[str]) -> list[Path]:
    """The trajectory figures against the ground truth (:mod:`viewers.trajectory_figures`)."""
    from viewers.run_trajectories import load_run_trajectories
    from viewers.trajectory_figures import run_figures

    rt = load_run_trajectories(run_dir)
    warnings += rt.warnings
    return run_figures(out, rt, also=tuple(f for f in formats if f != "png"))


def depth_pngs(out: Path, kfs, n: int) -> list[Path]:
    """Inverse depth images of ``n`` evenly spaced keyframes (0: all), one colour range for all."""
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


def parse_view(text: str, kfs):
    """``"overview"`` -> None; ``"keyframe:K"`` -> keyframe K's camera."""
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


def compare_runs(path: Path, run_dirs: list, formats: tuple[str, ...]) -> Path:
    """Several runs in one figure against the ground truth (``render --compare``)."""
    from viewers.run_trajectories import load_run_trajectories
    from viewers.trajectory_figures import compare_figure

    dirs = list(dict.fromkeys(run_dirs))
    for d in dirs:
        if not Path(d).is_dir():
            raise InputError(f"--compare: run folder not found: {d}")
    runs = [load_run_trajectories(d) for d in dirs]
    for r in runs:
        for w in r.warnings:
            print(f"stvo-map render: warning: {r.label}: {w}")
    return compare_figure(path, runs, also=tuple(f for f in formats if f != "png"))


def render_run(run_dir: Path, out: Path, opts: RenderOptions, warnings: list[str]) -> list[Path]:
    """Render the items of ``opts`` for ``run_dir`` into ``out``; returns the paths written
    (``warnings`` gets the trajectory loader's)."""
    from viewers.map_render import KeyframeCameras, MapRenderConfig, render_map
    from viewers.raycast_renderer import SHADING, RasterConfig
    from viewers.render_camera import OVERVIEW_ELEVATION_DEG

    rd = RunDir(run_dir)
    md = rd.map_dir(opts.map_dir)
    rend = rd.render_dir(out)
    map_dir = md.path
    explicit = opts.what is not None
    what = list(dict.fromkeys(opts.what or DEFAULT_WHAT))
    kf_path = rd.keyframes
    kfs = rd.load_keyframes() if kf_path.is_file() else None
    mesh = md.find_mesh()
    points = md.find_points()
    cam = parse_view(opts.view, kfs)
    # a keyframe view shows the fused colours as the keyframe saw them; overviews get shape cues
    shading = opts.shading if opts.shading is not None else (SHADING if cam is None else 0.0)
    if not 0.0 <= shading <= 1.0:
        raise InputError(f"--shading must be in [0, 1], got {shading}")
    cfg = MapRenderConfig(
        width=opts.size[0], height=opts.size[1],
        elevation_deg=OVERVIEW_ELEVATION_DEG if opts.elevation is None else opts.elevation,
        azimuth_deg=opts.azimuth, backend=opts.backend, raster=RasterConfig(shading=shading, cull_backfaces=opts.cull),
    )
    # `stvo-map fuse --scale` scales the map: draw the cameras in the map's units
    scale = md.scale()
    trajectory = frustums = None
    if cam is None and opts.cameras:  # the trajectory and frustums are drawn on overviews only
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
            written += trajectory_pngs(out, run_dir, opts.figure_formats, warnings)
        elif kfs is not None:  # an interrupted run without a full trajectory: the keyframes alone
            from viewers.trajectory_plot import PlotStyle, plot_trajectories

            plot_trajectories(rend.trajectory, {"keyframes": kfs.T_wc},
                              PlotStyle(title=f"{run_dir.name}: {len(kfs)} keyframes"),
                              also=tuple(f for f in opts.figure_formats if f != "png"))
            written.append(rend.trajectory)
        elif explicit:
            raise InputError(f"{run_dir}: no {rd.trajectory.name} or {rd.keyframes.name}")
        else:
            skipped.append(f"no {rd.trajectory.name} or {rd.keyframes.name}")
    if "depth" in what and not stop.requested:
        if kfs is not None:
            written += depth_pngs(out, kfs, opts.depth_keyframes)
        elif explicit:
            raise InputError(f"keyframe file not found: {kf_path}")
        else:
            skipped.append(f"no {kf_path.name}")
    if opts.video and not stop.requested:
        if mesh is None and points is None:
            raise InputError(f"--video: no mesh or point cloud in {map_dir} (run 'stvo-map fuse {run_dir}' first)")
        if kfs is None:
            raise InputError(f"--video: keyframe file not found: {kf_path} (the video uses the keyframes' camera)")
        try:
            written.append(flythrough(opts, rend.video, mesh or points, rd, kfs, scale, cfg))
        except StopRequested:  # stopped mid-video: no video written (render.json says partial)
            pass
    if not written and not stop.requested:
        raise InputError(f"{run_dir}: nothing to render ({'; '.join(skipped)})")
    for s in skipped:
        print(f"stvo-map render: skipped: {s}")
    return written


def flythrough(opts: RenderOptions, path: Path, src: Path, rd: RunDir, kfs, scale: float, cfg) -> Path:
    """The fly-through video along the run's trajectory (:mod:`viewers.flythrough`)."""
    from viewers.flythrough import FlythroughConfig, write_flythrough
    from viewers.geometry_io import load_geometry

    if rd.trajectory.is_file():
        T = scale_poses(rd.read_trajectory()[1], scale)
    else:
        T = scale_poses(kfs.T_wc, scale)
    fc = FlythroughConfig()
    if opts.video_frames is not None:
        if opts.video_frames < 1:
            raise InputError(f"--video-frames must be at least 1, got {opts.video_frames}")
        fc.max_frames = opts.video_frames
    if opts.video_fps is not None:
        if not opts.video_fps > 0:
            raise InputError(f"--video-fps must be positive, got {opts.video_fps}")
        fc.fps = opts.video_fps
    if opts.video_size is not None:
        fc.width, fc.height = opts.video_size
    # the keyframe view's look: fused colours as seen (no shading), back faces culled
    vcfg = replace(cfg, raster=replace(cfg.raster, shading=0.0 if opts.shading is None else opts.shading))
    write_flythrough(path, load_geometry(src), T, kfs.intrinsics[0], kfs.image_size, fc, vcfg,
                     progress=opts.progress)
    return path
