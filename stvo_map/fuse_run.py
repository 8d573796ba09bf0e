"""Python entry point of ``stvo-map fuse``: a run folder's keyframes -> map files.

Example:
    >>> summary = fuse_run("runs/kitchen", formats=("ply", "glb"), colmap=True)
    >>> summary["files"]
"""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.io.run_dir import (CAMERAS_FILE, COLMAP_DIR, DEPTHS_FILE, MAP_JSON, NERFSTUDIO_DIR, POINTS_FILE, MapDir,
                             RunDir, mesh_file)
from stvo.utils.atomic import write_text_atomic
from stvo.utils.interrupt import StopRequested, stop_requested
from stvo_map.export.colmap import write_colmap
from stvo_map.export.mesh import MESH_FORMATS, write_camera_scene, write_mesh, write_point_cloud
from stvo_map.export.nerfstudio import write_nerfstudio
from stvo_map.fusion.tsdf import FusionConfig, fuse_keyframes, scale_keyframes


def fuse_outputs(formats=MESH_FORMATS, colmap: bool = True, nerfstudio: bool = True, depths: bool = True) -> list[str]:
    """Names (inside the output folder) that ``fuse`` writes with these options (``depths``: the
    refined keyframe depths of ``--depth mvs``)."""
    names = [mesh_file(fmt) for fmt in formats] + [POINTS_FILE, CAMERAS_FILE] + ([DEPTHS_FILE] if depths else [])
    names.append(MAP_JSON)
    return names + ([COLMAP_DIR] if colmap else []) + ([NERFSTUDIO_DIR] if nerfstudio else [])


def previous_outputs(out: Path) -> list[str]:
    """Names an earlier fuse wrote into ``out``, from its ``map.json`` (``outputs``; a map.json of
    an older version without that list: every name fuse can write); none without a map.json."""
    path = MapDir(out).summary
    if not path.is_file():
        return []
    try:
        names = json.loads(path.read_text()).get("outputs")
    except (OSError, ValueError, AttributeError):
        names = None
    if not isinstance(names, list):
        return fuse_outputs()
    known = set(fuse_outputs())
    return [n for n in names if n in known]  # never anything fuse does not write itself


def remove_stale_outputs(out: Path, previous: list[str], written: list[str]) -> list[Path]:
    """Delete the outputs of an earlier fuse (``previous``) that the current one did not write
    (e.g. ``mesh.obj`` after ``--formats ply``, ``colmap/`` without ``--colmap``), so that the folder
    holds one fuse's map only; other files are left alone. Returns the paths removed."""
    removed = []
    for name in previous:
        p = out / name
        if name in written or not (p.exists() or p.is_symlink()):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
        removed.append(p)
    return removed


# ``fuse --depth auto`` (the default): multi-view stereo for the keyframes of ``stvo-map run``,
# whose depth is the VO's 1/8-resolution BA estimate; the keyframe depth as given otherwise.
DEPTH_AUTO = "auto"
# ``run.json["command"]`` of the runs whose keyframe depth is the VO's own estimate.
VO_RUN_COMMAND = "stvo-map run"


def resolve_depth(run_dir: str | os.PathLike, depth: str) -> tuple[str, str]:
    """The keyframe depth that ``fuse`` uses for ``depth``, with ``"auto"`` resolved, and why.

    ``auto`` picks ``mvs`` when ``RUN_DIR/run.json`` says the keyframes were written by
    ``stvo-map run``: their depth is the VO's 1/8-resolution BA depth, which the multi-view stereo
    depth beats on every VO run measured (map F-score of the point cloud: synthetic handheld room
    0.540 -> 0.823, TartanAir P000 0.043 -> 0.300 with the VO's poses and 0.201 -> 0.963 with
    ground-truth poses; docs/experiments.md). Otherwise (``keyframes.npz`` written by another tool, no
    ``run.json``) it keeps ``ba``, the depth as stored: such keyframes may carry measured depth (a
    depth sensor, a dataset's ground truth), which stereo depth would only make worse
    (docs/mvs.md, "Known limits").

    Returns:
        ``(method, why)``: ``method`` in :data:`stvo_map.mvs.DEPTH_METHODS`.

    Raises:
        InputError: unknown ``depth``, unreadable ``run.json``.
    """
    from stvo_map.mvs import DEPTH_METHODS

    if depth in DEPTH_METHODS:
        return depth, "requested"
    if depth != DEPTH_AUTO:
        raise InputError(f"unknown depth {depth!r}; choose from {', '.join((DEPTH_AUTO,) + tuple(DEPTH_METHODS))}")
    info = RunDir(run_dir).read_info()
    if info is not None and info.get("command") == VO_RUN_COMMAND:
        return "mvs", f"auto: the keyframes' depth is the VO's BA depth ({VO_RUN_COMMAND})"
    return "ba", "auto: keyframes not written by stvo-map run, their depth is fused as stored"


def _write_partial(md: MapDir, kd, stopped_in: str, n_keyframes: int, t0: float) -> dict:
    """After a stop: ``depths.npz`` when the stereo ran (its finished keyframes; the others keep
    the BA depth, ``method`` says which) and a ``map.json`` with ``"partial": true``; the outputs of
    an earlier fuse are left as they are (and stay listed, for the next fuse's clean-up)."""
    previous = previous_outputs(md.path)
    written = []
    summary = {"partial": True, "stopped_in": stopped_in, "keyframes": n_keyframes}
    if kd is not None:
        kd.save(md.depths)
        written.append(md.depths)
        summary["depth"] = {"method": "mvs", "file": DEPTHS_FILE, "keyframes_mvs": int(np.sum(kd.method == "mvs")),
                            "warnings": kd.warnings}
    names = [DEPTHS_FILE] if kd is not None else []
    summary["outputs"] = names + [MAP_JSON] + [n for n in previous if n not in names and n != MAP_JSON]
    summary["seconds"] = round(time.perf_counter() - t0, 3)
    write_text_atomic(md.summary, json.dumps(summary, indent=2))
    written.append(md.summary)
    summary["files"] = [str(p) for p in written]
    summary["removed"] = []
    return summary


def fuse_run(
    run_dir: str | os.PathLike,
    out_dir: str | os.PathLike | None = None,
    config: FusionConfig | None = None,
    formats: tuple[str, ...] | list[str] = MESH_FORMATS,
    colmap: bool = False,
    nerfstudio: bool = False,
    scale: float = 1.0,
    scale_from: str | os.PathLike | None = None,
    reference: str | os.PathLike | None = None,
    reference_threshold: float | None = None,
    reference_frames: int | None = None,
    depth: str = DEPTH_AUTO,
    mvs_config=None,
    depth_prior=None,
    mvs_size: int | None = None,
) -> dict:
    """Fuse ``run_dir/keyframes.npz`` and write the map files.

    The output folder holds the outputs of the latest fuse only: every output is replaced
    atomically, and fuse outputs the new options do not produce (other mesh formats, ``colmap/``,
    ``nerfstudio/``) are deleted (:func:`remove_stale_outputs`, the earlier ones are listed in its
    ``map.json``); other files there are kept.

    Args:
        run_dir: folder with ``keyframes.npz``.
        out_dir: output folder (default ``run_dir/map``).
        config: :class:`FusionConfig`.
        formats: mesh formats among ``ply``, ``glb``, ``obj``.
        colmap / nerfstudio: also write ``out/colmap`` / ``out/nerfstudio``.
        scale: multiply depths and positions; ``scale_from``: compute it from a reference
            (trajectory file or COLMAP model, :mod:`stvo_map.quality.metric_scale`) instead.
        reference: a dataset input with ground-truth depth and poses (TartanAir, TUM RGB-D,
            ETH3D, synthetic): the map is Sim(3)-aligned to it by the trajectories and its metrics
            (:func:`stvo_map.quality.map_reference.evaluate_against_source`) go to ``map.json["metrics"]``.
        reference_threshold: precision / recall distance in metres (None: 1 % of the extent).
        reference_frames: most ground-truth frames in the reference cloud (None: the default).
        depth: keyframe depth to fuse: ``"ba"`` (the VO's, as in ``keyframes.npz``), ``"mvs"``
            (:func:`stvo_map.mvs.refine_keyframe_depths`; written to ``out/depths.npz``, the
            consistency filter and TSDF then use its depth and confidence; ``keyframes.npz`` is
            not changed) or ``"auto"`` (:func:`resolve_depth`).
        mvs_config: :class:`stvo_map.mvs.MVSConfig` for ``depth="mvs"``.
        depth_prior: a monocular depth model with ``infer(images_bgr) -> (K, H, W)`` relative
            inverse depth (:class:`stvo.net.depth_anything.DepthAnything`), run once on the
            keyframe images and used where the keyframe depth has low confidence
            (:mod:`stvo_map.fusion.depth_prior`); None: the keyframe depth only.
        mvs_size: pixel budget of MVS and fusion (:mod:`stvo_map.fusion.map_size`; ``fuse --mvs-size``
            defaults to :data:`~stvo_map.fusion.map_size.MVS_PIXEL_BUDGET`): larger keyframes are resized
            to it first; None: the keyframes' own size.

    Returns:
        the summary written to ``out/map.json`` plus ``"files"`` (paths written) and
        ``"removed"`` (stale outputs deleted).

    Raises:
        InputError: missing / unreadable run folder or keyframes, degenerate keyframe set.
    """
    t0 = time.perf_counter()
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"run folder not found: {run_dir}")
    bad = [f for f in formats if f not in MESH_FORMATS]
    if bad:
        raise InputError(f"unknown mesh format(s) {bad}; choose from {', '.join(MESH_FORMATS)}")
    rd = RunDir(run_dir)
    kfs = rd.load_keyframes()
    md = rd.map_dir(out_dir)
    out = md.path
    cfg = config or FusionConfig()
    if scale_from is not None:
        from stvo_map.quality.metric_scale import scale_from_reference

        scale = scale_from_reference(kfs, scale_from)
    if scale != 1.0:
        kfs = scale_keyframes(kfs, scale)
    src = None
    if reference is not None:
        from stvo_map.quality.map_reference import open_reference

        src = open_reference(reference)  # bad reference: fail before fusing
    from stvo_map.mvs import apply_depths, refine_keyframe_depths

    requested = depth
    depth, why = resolve_depth(run_dir, depth)
    kd = None
    kfs_fuse = kfs
    from stvo_map.fusion.map_size import map_size, resize_keyframes

    kfs_full, fuse_size = kfs, map_size(kfs.image_size, mvs_size)
    if fuse_size is not None:  # MVS, filter, TSDF and the COLMAP model at the map's size; nerfstudio: the full one
        kfs = kfs_fuse = resize_keyframes(kfs, fuse_size)
    if depth == "mvs":
        kd = refine_keyframe_depths(kfs, mvs_config)  # kd.depth / kd.confidence: (K, H, W)
        kfs_fuse = apply_depths(kfs, kd)  # a copy: poses and images as in keyframes.npz
    if stop_requested():  # Ctrl-C in the stereo: its finished keyframes are kept (depths.npz), no map
        return _write_partial(md, kd, "mvs", len(kfs), t0)
    prior = None
    if depth_prior is not None:
        prior = depth_prior.infer(kfs.images, progress=cfg.progress)  # once per keyframe
    inv_sigma = None if kd is None else kd.inv_sigma  # the stereo's uncertainty: the filter's tolerance
    try:
        result = fuse_keyframes(kfs_fuse, cfg, prior_inv_depth=prior, inv_sigma=inv_sigma)  # raises before writing
    except StopRequested:  # Ctrl-C in the consistency filter or the TSDF: no map from a part of the keyframes
        return _write_partial(md, kd, "fusion", len(kfs), t0)
    metrics = None
    if src is not None:
        from stvo_map.quality.map_metrics import DEFAULT_REFERENCE_FRAMES
        from stvo_map.quality.map_reference import evaluate_against_source

        metrics = evaluate_against_source(
            result, kfs, src, threshold=reference_threshold,
            max_frames=DEFAULT_REFERENCE_FRAMES if reference_frames is None else reference_frames,
            progress=cfg.progress,
        )

    previous = previous_outputs(out)  # before map.json is replaced
    written = [write_mesh(md.mesh(fmt), result.mesh) for fmt in formats]
    written.append(write_point_cloud(md.points, result.points))
    written.append(
        write_camera_scene(md.cameras, kfs.T_wc, kfs.intrinsics, kfs.image_size, median_depth=result.stats["median_depth"])
    )
    if kd is not None:
        kd.save(md.depths)
        written.append(md.depths)
    summary = {
        "keyframes": len(kfs),
        "voxel_size": result.voxel_size,
        "truncation": result.truncation,
        "depth_max": result.depth_max,
        "scale": scale,
        "filter": cfg.filter,
        "stats": result.stats,
        "depth": {"method": depth, "requested": requested, "why": why},
        "map_size": {"budget": mvs_size, "size": [kfs.image_size[1], kfs.image_size[0]], "resized": fuse_size is not None},
    }
    if kd is not None:
        summary["depth"].update({
            "file": DEPTHS_FILE,
            "keyframes_mvs": int(np.sum(kd.method == "mvs")),
            "confident_fraction": float(np.mean(kd.confidence > 0)),
            "seconds": kd.seconds,
            "seconds_per_keyframe": kd.seconds_per_keyframe,
            "slanted_keyframes": kd.slanted_keyframes,
            "warnings": kd.warnings,
        })
    if depth_prior is not None:
        from stvo_map.fusion.depth_prior import depth_prior_info

        summary["depth_prior"] = depth_prior_info(depth_prior)
    if metrics is not None:
        summary["metrics"] = metrics
    if colmap:
        rec = write_colmap(md.colmap, kfs_fuse, masks=result.masks)
        written.append(md.colmap)
        summary["colmap"] = {
            "images": rec.num_images(),
            "points3D": rec.num_points3D(),
            "mean_track_length": rec.compute_mean_track_length(),
            "mean_reprojection_error_px": rec.compute_mean_reprojection_error(),
        }
    if nerfstudio:
        write_nerfstudio(md.nerfstudio, kfs_full, points=result.points)
        written.append(md.nerfstudio)
    names = fuse_outputs(formats, colmap, nerfstudio, depths=kd is not None)
    removed = remove_stale_outputs(out, previous, names)
    summary["outputs"] = names
    from stvo.geom.mesh_types import GLTF_FROM_WORLD
    from stvo.utils.memory import peak_memory_mb

    # .glb files are y-up (glTF): x_gltf = matrix @ x_world (stvo_map.export.mesh)
    summary["gltf_transform"] = {"files": [n for n in names if n.endswith(".glb")],
                                 "matrix": GLTF_FROM_WORLD.tolist(),
                                 "from": "world (first camera's OpenCV axes: y down, z forward)",
                                 "to": "glTF (y up, -z forward)"}
    summary["seconds"] = round(time.perf_counter() - t0, 3)
    summary["peak_memory_mb"] = peak_memory_mb()
    write_text_atomic(md.summary, json.dumps(summary, indent=2))
    written.append(md.summary)
    summary["files"] = [str(p) for p in written]
    summary["removed"] = [str(p) for p in removed]
    return summary
