"""``stvo-map fuse RUN_DIR``: keyframes -> mesh, point cloud, camera scene, COLMAP / nerfstudio.

Reads ``RUN_DIR/keyframes.npz`` (written by ``stvo-map run``) and writes into ``--out``
(default ``RUN_DIR/map``): ``mesh.{ply,glb,obj}``, ``points.ply``, ``cameras.glb``, ``map.json``
(settings and counts), and on request ``colmap/`` (``images/`` + ``sparse/0``) and
``nerfstudio/`` (``transforms.json`` + ``images/``).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from stvo.errors import InputError
from stvo.utils.atomic import write_text_atomic

from stvo_map.export import MESH_FORMATS

KEYFRAMES_FILE = "keyframes.npz"
DEFAULT_OUT = "map"  # sub-folder of RUN_DIR


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return v


def _formats(text: str) -> list[str]:
    fmts = [f.strip().lower().lstrip(".") for f in text.split(",") if f.strip()]
    bad = [f for f in fmts if f not in MESH_FORMATS]
    if bad or not fmts:
        raise argparse.ArgumentTypeError(f"unknown mesh format(s) {bad or text!r}; choose from {','.join(MESH_FORMATS)}")
    return fmts


def add_parser(sub) -> None:
    p = sub.add_parser(
        "fuse",
        help="fuse keyframes into a TSDF mesh and point cloud; export COLMAP / nerfstudio",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help=f"folder with {KEYFRAMES_FILE} (from 'stvo-map run')")
    p.add_argument("--out", default=None, help=f"output folder (default RUN_DIR/{DEFAULT_OUT})")
    p.add_argument("--voxel", type=_positive, default=None, help="TSDF voxel size in scene units (default: from depth statistics)")
    p.add_argument("--depth-max", type=_positive, default=None, help="ignore depths beyond this (default: 98th percentile)")
    p.add_argument("--scale", type=_positive, default=1.0, help="multiply depths and positions (e.g. a metric scale)")
    p.add_argument("--formats", type=_formats, default=list(MESH_FORMATS), help="mesh formats, comma separated (default ply,glb,obj)")
    p.add_argument("--no-filter", action="store_true", help="skip the multi-view depth consistency filter")
    p.add_argument("--colmap", action="store_true", help="also write a COLMAP model (OUT/colmap)")
    p.add_argument("--nerfstudio", action="store_true", help="also write a nerfstudio dataset (OUT/nerfstudio)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from stvo.vo.keyframe_set import KeyframeSet
    from stvo_map.colmap_export import write_colmap
    from stvo_map.export import write_camera_scene, write_mesh, write_point_cloud
    from stvo_map.fusion import FusionConfig, fuse_keyframes, scale_keyframes
    from stvo_map.nerfstudio_export import write_nerfstudio

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise InputError(f"run folder not found: {run_dir}")
    kfs = KeyframeSet.load(run_dir / KEYFRAMES_FILE)
    out = Path(args.out) if args.out else run_dir / DEFAULT_OUT
    cfg = FusionConfig(
        voxel_size=args.voxel,
        depth_max=args.depth_max,
        filter=not args.no_filter,
        progress=not args.no_progress,
    )
    if args.scale != 1.0:
        kfs = scale_keyframes(kfs, args.scale)
    result = fuse_keyframes(kfs, cfg)

    written = []
    for fmt in args.formats:
        written.append(write_mesh(out / f"mesh.{fmt}", result.mesh))
    written.append(write_point_cloud(out / "points.ply", result.points))
    written.append(
        write_camera_scene(
            out / "cameras.glb", kfs.T_wc, kfs.intrinsics, kfs.image_size, median_depth=result.stats["median_depth"]
        )
    )
    summary = {
        "keyframes": len(kfs),
        "voxel_size": result.voxel_size,
        "truncation": result.truncation,
        "depth_max": result.depth_max,
        "scale": args.scale,
        "filter": cfg.filter,
        "stats": result.stats,
    }
    if args.colmap:
        rec = write_colmap(out / "colmap", kfs, masks=result.masks)
        written.append(out / "colmap")
        summary["colmap"] = {
            "images": rec.num_images(),
            "points3D": rec.num_points3D(),
            "mean_track_length": rec.compute_mean_track_length(),
            "mean_reprojection_error_px": rec.compute_mean_reprojection_error(),
        }
    if args.nerfstudio:
        written.append(write_nerfstudio(out / "nerfstudio", kfs, points=result.points))
    write_text_atomic(out / "map.json", json.dumps(summary, indent=2))
    written.append(out / "map.json")
    s = result.stats
    print(
        f"fused {s['keyframes']} keyframes ({s['pixels_fused']} of {s['pixels_valid']} pixels kept), "
        f"voxel {result.voxel_size:.4g}: mesh {s['vertices']} vertices / {s['faces']} faces, {s['points']} points"
    )
    for p in written:
        print(f"  wrote {p}")
    return 0
