"""``stvo-map render RUN_DIR``: headless PNG images of a run's map, trajectory and keyframe depths.

Reads what ``stvo-map run`` / ``stvo-map fuse`` wrote (``keyframes.npz``, ``trajectory_tum.txt``,
``run.json``, ``ate.json``, ``map/mesh.ply`` / ``map/points.ply``) and writes into ``--out``
(default ``RUN_DIR/render``):

  map.png          the mesh (the point cloud if there is no mesh) from above, with the camera
                   trajectory (blue = start, red = end) and the keyframe frustums
  mesh.png         only with --what mesh: the mesh;  points.png: only with --what points
  trajectory.png   top view + x/y/z over time; the estimate Sim(3)-aligned onto the ground truth
                   when run.json names a ground-truth file (alignment from ate.json)
  depth_NNNNNN.png inverse depth of a few keyframes (NNNNNN = the keyframe's input frame index),
                   one colour range for all of them (near: red, far: blue, no depth: black)

``--view keyframe:K`` renders the map from keyframe K's pose and intrinsics instead (its exact view).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from stvo.errors import InputError

WHAT = ("map", "mesh", "points", "trajectory", "depth")
DEFAULT_WHAT = ("map", "trajectory", "depth")
DEFAULT_OUT = "render"  # sub-folder of the run folder
DEPTH_KEYFRAMES = 4  # keyframes (evenly spaced) that get a depth image
MESH_FILES = ("mesh.ply", "mesh.glb", "mesh.obj")  # looked for in this order (stvo-map fuse)
POINTS_FILE = "points.ply"
EPILOG = """examples:
  stvo-map render runs/kitchen
  stvo-map render runs/kitchen --what map --elevation 90 --size 1280x960
  stvo-map render runs/kitchen --what mesh --view keyframe:5 --out /tmp/kf5
"""


def _what(text: str) -> list[str]:
    items = [w.strip().lower() for w in text.split(",") if w.strip()]
    bad = [w for w in items if w not in WHAT]
    if bad or not items:
        raise argparse.ArgumentTypeError(f"unknown item(s) {bad or text!r}; choose from {','.join(WHAT)}")
    return items


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH like 960x720, got {text!r}") from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"image size {w}x{h} is too small (at least 16x16)")
    return w, h


def add_parser(sub) -> None:
    p = sub.add_parser(
        "render",
        help="headless PNG images of the map, trajectory and keyframe depths of a run",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="folder written by 'stvo-map run' (and 'stvo-map fuse')")
    p.add_argument("--out", default=None, metavar="DIR", help=f"output folder (default RUN_DIR/{DEFAULT_OUT})")
    p.add_argument("--what", type=_what, default=None,
                   help=f"comma separated among {','.join(WHAT)} (default {','.join(DEFAULT_WHAT)}: what exists)")
    p.add_argument("--map-dir", default=None, metavar="DIR", help="folder with mesh.ply / points.ply (default RUN_DIR/map)")
    p.add_argument("--view", default="overview", help="'overview' (default) or 'keyframe:K' (keyframe K's own view)")
    p.add_argument("--size", type=_size, default=(960, 720), metavar="WxH", help="overview image size (default 960x720)")
    p.add_argument("--elevation", type=float, default=None, help="overview angle above the horizon in degrees (90: bird's-eye)")
    p.add_argument("--azimuth", type=float, default=0.0, help="overview rotation about the up axis in degrees")
    p.add_argument("--backend", choices=["raycast", "open3d", "auto"], default="raycast",
                   help="renderer (default raycast: exact, no GPU; open3d: OffscreenRenderer, needs Vulkan/EGL)")
    p.add_argument("--shading", type=float, default=None, metavar="S",
                   help="share of the colour modulated by the viewing angle, 0..1 (default 0.35 overview, 0 keyframe view)")
    p.add_argument("--no-cull", action="store_true", help="draw back faces too (meshes not oriented towards the cameras)")
    p.add_argument("--depth-keyframes", type=int, default=DEPTH_KEYFRAMES, metavar="N",
                   help=f"number of keyframes with a depth image (default {DEPTH_KEYFRAMES}; 0: all)")
    p.set_defaults(func=run)


def _read_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read ({e})") from None


def _estimate(run_dir: Path, kfs) -> tuple[np.ndarray | None, np.ndarray]:
    """All-frame trajectory ``(timestamps, T_wc)`` when written, else the keyframes'."""
    from stvo.data.trajectory_io import read_tum

    tum = run_dir / "trajectory_tum.txt"
    if tum.is_file():
        return read_tum(tum)
    if kfs is not None:
        return kfs.timestamps, kfs.T_wc
    raise InputError(f"{run_dir}: no trajectory_tum.txt or keyframes.npz to plot")


def _ground_truth(run_dir: Path, info: dict | None):
    """``(timestamps | None, T_wc)`` of the ground-truth file named in run.json, or None."""
    from stvo.data.trajectory_io import read_trajectory

    gt = ((info or {}).get("inputs") or {}).get("gt")
    if not gt:
        return None
    for cand in (Path(gt), run_dir / gt):
        if cand.is_file():
            return read_trajectory(cand)
    print(f"stvo-map render: warning: ground truth {gt} (from run.json) not found; plotting the estimate only")
    return None


def _trajectory_png(out: Path, run_dir: Path, kfs) -> Path:
    from viewers.trajectory_plot import PlotStyle, plot_trajectories

    t_est, T_est = _estimate(run_dir, kfs)
    info = _read_json(run_dir / "run.json")
    gt = _ground_truth(run_dir, info)
    title = f"{run_dir.name}: {len(T_est)} poses"
    if gt is None:
        trajs = {"estimate": T_est}
    else:
        ate = _read_json(run_dir / "ate.json") or {}
        A = np.asarray(ate["alignment"], np.float64) if "alignment" in ate else None
        if A is None and gt[0] is not None and t_est is not None:
            from stvo.eval.ate import ate as compute_ate

            try:
                r = compute_ate(t_est, T_est, gt[0], gt[1], align="sim3")
                A, ate = r.alignment, {"rmse": r.rmse}
            except InputError:
                A = None
        if A is not None:
            est = T_est[:, :3, 3] @ A[:3, :3].T + A[:3, 3]
            trajs = {"ground truth": gt[1], "estimate (Sim3-aligned)": est}
            if "rmse" in ate:
                title += f", ATE {ate['rmse']:.4f}"
        else:
            trajs = {"ground truth": gt[1], "estimate (not aligned)": T_est}
    path = out / "trajectory.png"
    plot_trajectories(path, trajs, PlotStyle(title=title))
    return path


def _depth_pngs(out: Path, kfs, n: int) -> list[Path]:
    from viewers.flow_render import DEPTH_PERCENTILES, inverse_depth_to_color
    from viewers.image_io import write_png

    K = len(kfs)
    idx = np.arange(K) if n <= 0 or n >= K else np.unique(np.rint(np.linspace(0, K - 1, n)).astype(int))
    disps = kfs.disps_up[idx]
    valid = np.isfinite(disps) & (disps > 0)
    if not valid.any():
        raise InputError("keyframes.npz: the keyframes have no valid inverse depth")
    lo, hi = np.percentile(disps[valid], DEPTH_PERCENTILES)
    hi = hi if hi > lo else lo + 1.0
    paths = []
    for k in idx:
        p = out / f"depth_{int(kfs.source_index[k]):06d}.png"  # raw input frame number
        write_png(p, inverse_depth_to_color(kfs.disps_up[k], vmin=float(lo), vmax=float(hi)))
        paths.append(p)
    return paths


def _scaled(T_wc: np.ndarray, scale: float) -> np.ndarray:
    """Poses ``(N, 4, 4)`` with positions multiplied by ``scale`` (a copy)."""
    T = np.array(T_wc, np.float64)
    T[:, :3, 3] *= scale
    return T


def _parse_view(text: str, kfs):
    from viewers.map_render import keyframe_camera

    if text == "overview":
        return None
    if text.startswith("keyframe:"):
        if kfs is None:
            raise InputError("--view keyframe:K needs RUN_DIR/keyframes.npz")
        try:
            k = int(text.split(":", 1)[1])
        except ValueError:
            raise InputError(f"--view: expected keyframe:K with an integer K, got '{text}'") from None
        if not -len(kfs) <= k < len(kfs):
            raise InputError(f"--view: keyframe {k} out of range (the run has {len(kfs)} keyframes)")
        return keyframe_camera(kfs.T_wc[k], kfs.intrinsics[k], kfs.image_size)
    raise InputError(f"--view: expected 'overview' or 'keyframe:K', got '{text}'")


def run(args: argparse.Namespace) -> int:
    from stvo.vo.keyframe_set import KeyframeSet
    from viewers.map_render import KeyframeCameras, MapRenderConfig, render_map
    from viewers.raycast_renderer import SHADING, RasterConfig
    from viewers.render_camera import OVERVIEW_ELEVATION_DEG

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise InputError(f"run folder not found: {run_dir}")
    out = Path(args.out) if args.out else run_dir / DEFAULT_OUT
    map_dir = Path(args.map_dir) if args.map_dir else run_dir / "map"
    explicit = args.what is not None
    what = list(dict.fromkeys(args.what or DEFAULT_WHAT))
    kf_path = run_dir / "keyframes.npz"
    kfs = KeyframeSet.load(kf_path) if kf_path.is_file() else None
    mesh = next((map_dir / f for f in MESH_FILES if (map_dir / f).is_file()), None)
    points = map_dir / POINTS_FILE if (map_dir / POINTS_FILE).is_file() else None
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
    scale = float((_read_json(map_dir / "map.json") or {}).get("scale", 1.0))
    trajectory = frustums = None
    if cam is None:  # the trajectory and frustums are drawn on overviews only
        tum = run_dir / "trajectory_tum.txt"
        if tum.is_file():
            from stvo.data.trajectory_io import read_tum

            trajectory = _scaled(read_tum(tum)[1], scale)
        elif kfs is not None:
            trajectory = _scaled(kfs.T_wc, scale)
        if kfs is not None:
            frustums = KeyframeCameras(_scaled(kfs.T_wc, scale), kfs.intrinsics, kfs.image_size)
    elif scale != 1.0:
        cam.T_wc = _scaled(cam.T_wc[None], scale)[0]

    jobs: list[tuple[str, Path | None, str]] = []  # (item, source, output name)
    for item in what:
        if item == "map":
            jobs.append((item, mesh or points, "map.png"))
        elif item == "mesh":
            jobs.append((item, mesh, "mesh.png"))
        elif item == "points":
            jobs.append((item, points, "points.png"))
    written: list[Path] = []
    skipped: list[str] = []
    for item, src, name in jobs:
        if src is None:
            msg = f"no {'mesh or point cloud' if item == 'map' else item} in {map_dir} (run 'stvo-map fuse {run_dir}' first)"
            if explicit:
                raise InputError(msg)
            skipped.append(msg)
            continue
        render_map(src, out / name, camera=cam, trajectory=trajectory, keyframes=frustums, config=cfg)
        written.append(out / name)
    if "trajectory" in what:
        if (run_dir / "trajectory_tum.txt").is_file() or kfs is not None:
            written.append(_trajectory_png(out, run_dir, kfs))
        elif explicit:
            raise InputError(f"{run_dir}: no trajectory_tum.txt or keyframes.npz")
        else:
            skipped.append("no trajectory_tum.txt or keyframes.npz")
    if "depth" in what:
        if kfs is not None:
            written += _depth_pngs(out, kfs, args.depth_keyframes)
        elif explicit:
            raise InputError(f"keyframe file not found: {kf_path}")
        else:
            skipped.append(f"no {kf_path.name}")
    if not written:
        raise InputError(f"{run_dir}: nothing to render ({'; '.join(skipped)})")
    for s in skipped:
        print(f"stvo-map render: skipped: {s}")
    for p in written:
        print(f"  wrote {p}")
    return 0
