"""Python entry point of ``stvo-map fuse``: a run folder's keyframes -> map files.

Example:
    >>> summary = fuse_run("runs/kitchen", formats=("ply", "glb"), colmap=True)
    >>> summary["files"]
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from stvo.errors import InputError
from stvo.utils.atomic import write_text_atomic
from stvo.vo.keyframe_set import KeyframeSet
from stvo_map.colmap_export import write_colmap
from stvo_map.export import MESH_FORMATS, write_camera_scene, write_mesh, write_point_cloud
from stvo_map.fusion import FusionConfig, fuse_keyframes, scale_keyframes
from stvo_map.nerfstudio_export import write_nerfstudio

KEYFRAMES_FILE = "keyframes.npz"  # what `stvo-map run` writes into its run folder
DEFAULT_OUT = "map"  # sub-folder of the run folder for the map files


def fuse_run(
    run_dir: str | os.PathLike,
    out_dir: str | os.PathLike | None = None,
    config: FusionConfig | None = None,
    formats: tuple[str, ...] | list[str] = MESH_FORMATS,
    colmap: bool = False,
    nerfstudio: bool = False,
    scale: float = 1.0,
    scale_from: str | os.PathLike | None = None,
) -> dict:
    """Fuse ``run_dir/keyframes.npz`` and write the map files.

    Args:
        run_dir: folder with ``keyframes.npz``.
        out_dir: output folder (default ``run_dir/map``).
        config: :class:`FusionConfig`.
        formats: mesh formats among ``ply``, ``glb``, ``obj``.
        colmap / nerfstudio: also write ``out/colmap`` / ``out/nerfstudio``.
        scale: multiply depths and positions; ``scale_from``: compute it from a reference
            (trajectory file or COLMAP model, :mod:`stvo_map.metric_scale`) instead.

    Returns:
        the summary written to ``out/map.json`` plus ``"files"`` (paths written).

    Raises:
        InputError: missing / unreadable run folder or keyframes, degenerate keyframe set.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"run folder not found: {run_dir}")
    bad = [f for f in formats if f not in MESH_FORMATS]
    if bad:
        raise InputError(f"unknown mesh format(s) {bad}; choose from {', '.join(MESH_FORMATS)}")
    kfs = KeyframeSet.load(run_dir / KEYFRAMES_FILE)
    out = Path(out_dir) if out_dir is not None else run_dir / DEFAULT_OUT
    cfg = config or FusionConfig()
    if scale_from is not None:
        from stvo_map.metric_scale import scale_from_reference

        scale = scale_from_reference(kfs, scale_from)
    if scale != 1.0:
        kfs = scale_keyframes(kfs, scale)
    result = fuse_keyframes(kfs, cfg)  # raises before anything is written

    written = [write_mesh(out / f"mesh.{fmt}", result.mesh) for fmt in formats]
    written.append(write_point_cloud(out / "points.ply", result.points))
    written.append(
        write_camera_scene(out / "cameras.glb", kfs.T_wc, kfs.intrinsics, kfs.image_size, median_depth=result.stats["median_depth"])
    )
    summary = {
        "keyframes": len(kfs),
        "voxel_size": result.voxel_size,
        "truncation": result.truncation,
        "depth_max": result.depth_max,
        "scale": scale,
        "filter": cfg.filter,
        "stats": result.stats,
    }
    if colmap:
        rec = write_colmap(out / "colmap", kfs, masks=result.masks)
        written.append(out / "colmap")
        summary["colmap"] = {
            "images": rec.num_images(),
            "points3D": rec.num_points3D(),
            "mean_track_length": rec.compute_mean_track_length(),
            "mean_reprojection_error_px": rec.compute_mean_reprojection_error(),
        }
    if nerfstudio:
        written.append(write_nerfstudio(out / "nerfstudio", kfs, points=result.points))
    write_text_atomic(out / "map.json", json.dumps(summary, indent=2))
    written.append(out / "map.json")
    summary["files"] = [str(p) for p in written]
    return summary
