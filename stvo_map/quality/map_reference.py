"""A fused map against a dataset's ground truth (``stvo-map fuse RUN_DIR --reference INPUT``).

1. the keyframes are associated by timestamp with the input's ground-truth poses and the map
   (mesh and point cloud) is moved into the ground-truth frame by the Umeyama Sim(3) of the
   camera centres (:func:`stvo_map.quality.map_metrics.align_to_reference`): monocular scale and gauge
   are arbitrary;
2. the reference cloud is built from the input's ground-truth depth and poses
   (:func:`stvo_map.quality.map_metrics.reference_from_source`) over the keyframes' time span, dropping
   depths beyond the fusion's own depth cut-off (in metres: times the alignment scale), which the
   map cannot contain;
3. accuracy, completeness, Chamfer, precision / recall / F-score of the mesh and of the point cloud
   (:func:`stvo_map.quality.map_metrics.evaluate_map`), at ``threshold`` metres (default 1 % of the
   reference's bounding-box diagonal).

Example:
    >>> src = open_reference("datasets/tartanair/P000")
    >>> report = evaluate_against_source(result, kfs, src)
    >>> report["mesh"]["fscore"]
"""
from __future__ import annotations

import os

import numpy as np

from stvo.data.poses import MAX_TIME_DIFF
from stvo.errors import InputError
from stvo.eval.align import apply_sim3
from stvo.vo.keyframe_set import KeyframeSet
from stvo_map.fusion.tsdf import FusionResult
from stvo.geom.mesh_types import Points
from stvo_map.quality.map_metrics import (
    DEFAULT_MESH_SAMPLES,
    DEFAULT_REFERENCE_FRAMES,
    align_to_reference,
    map_distances,
    reference_from_source,
)
from stvo_map.quality.metric_scale import MIN_MATCHED


def open_reference(path: str | os.PathLike, calib: str | os.PathLike | None = None):
    """Open a dataset input with ground-truth depth and poses at its native resolution.

    Raises:
        InputError: not found / unknown format, or the input has no depth or no ground truth.
    """
    from stvo.data import open_input

    src = open_input(path, calib=calib)
    if not src.has_depth:
        raise InputError(f"--reference {path}: the {src.name} input has no ground-truth depth (use a TartanAir, "
                         "TUM RGB-D or ETH3D sequence, or a synthetic one written by `stvo-map synth`)")
    if not src.has_ground_truth:
        raise InputError(f"--reference {path}: the {src.name} input has no ground-truth poses")
    return src


def evaluate_against_source(
    result: FusionResult,
    kfs: KeyframeSet,
    source,
    threshold: float | None = None,
    max_frames: int | None = DEFAULT_REFERENCE_FRAMES,
    stride: int = 1,
    max_diff: float = MAX_TIME_DIFF,
    n_samples: int = DEFAULT_MESH_SAMPLES,
    progress: bool = False,
) -> dict:
    """Map metrics of a fusion result against a dataset's ground-truth depth and poses.

    Args:
        result: :func:`stvo_map.fusion.tsdf.fuse_keyframes` output of ``kfs`` (VO frame and units).
        kfs: the keyframes fused (their ``timestamps`` and ``T_wc`` give the alignment).
        source: :class:`stvo.data.FrameSource` with depth and ground truth (:func:`open_reference`).
        threshold: precision / recall distance in metres (None: 1 % of the reference extent).
        max_frames, stride: reference frames (:func:`reference_from_source`).
        max_diff: keyframe-to-ground-truth timestamp tolerance (s).
        n_samples: mesh samples / most query points per side.
        progress: tqdm bar while the reference is built.

    Returns:
        JSON-friendly dict: ``reference`` (input, format, frames, points, pixel stride, depth
        cut-off), ``alignment`` (Sim(3) ``scale``, ``rotation``, ``translation``, matched
        keyframes, RMSE of the aligned keyframe centres), ``threshold``, and ``mesh`` / ``points``
        (:class:`~stvo_map.quality.map_metrics.MapMetrics` as dicts; metres).

    Raises:
        InputError: fewer than 3 keyframes have a ground-truth pose, or no reference depth.
    """
    from stvo.data.poses import associate_poses

    gt = source.ground_truth()
    if gt is None:
        raise InputError(f"reference {source.path}: no ground-truth poses")
    T_gt, ok = associate_poses(kfs.timestamps, gt[0], gt[1], max_diff)
    if ok.sum() < MIN_MATCHED:
        raise InputError(
            f"reference {source.path}: only {int(ok.sum())} of {len(kfs)} keyframes have a ground-truth pose within "
            f"{max_diff} s (need {MIN_MATCHED}): is it the input the run was made from?"
        )
    mesh, (s, R, t) = align_to_reference(result.mesh, kfs.T_wc[ok], T_gt[ok])
    points = Points(apply_sim3(s, R, t, result.points.points), result.points.colors)
    centres = apply_sim3(s, R, t, kfs.T_wc[ok, :3, 3])
    kf_rmse = float(np.sqrt(np.mean(np.sum((centres - T_gt[ok, :3, 3]) ** 2, axis=1))))

    t_kf = kfs.timestamps
    depth_max = float(result.depth_max * s)
    ref = reference_from_source(source, stride=stride, max_frames=max_frames, depth_max=depth_max,
                                time_range=(float(t_kf.min()) - max_diff, float(t_kf.max()) + max_diff),
                                progress=progress)
    out = {
        "reference": {
            "input": str(source.path),
            "format": source.name,
            "frames": int(len(ref.source_index)),
            "first_frame": int(ref.source_index.min()),
            "last_frame": int(ref.source_index.max()),
            "points": int(len(ref.points)),
            "pixel_stride": ref.pixel_stride,
            "depth_max": depth_max,
        },
        "alignment": {
            "scale": float(s),
            "rotation": np.asarray(R).tolist(),
            "translation": np.asarray(t).tolist(),
            "matched_keyframes": int(ok.sum()),
            "keyframe_rmse": kf_rmse,
        },
    }
    for key, geom in (("mesh", mesh), ("points", points)):
        dist = map_distances(geom, reference_points=ref.points, n_samples=n_samples)
        m = dist.metrics(threshold)
        out["threshold"] = m.threshold
        out[key] = m.as_dict()
    return out


def format_metrics(report: dict) -> list[str]:
    """Lines printed by ``stvo-map fuse --reference``."""
    r = report["reference"]
    lines = [
        f"map vs ground truth {r['format']} {r['input']} ({r['frames']} frames, {r['points']} points; "
        f"Sim(3) scale {report['alignment']['scale']:.4g} from {report['alignment']['matched_keyframes']} keyframes, "
        f"keyframe RMSE {report['alignment']['keyframe_rmse']:.4g} m), threshold {report['threshold']:.4g} m:"
    ]
    for key in ("mesh", "points"):
        m = report[key]
        lines.append(
            f"  {key:6s}: accuracy {m['accuracy']:.4g} m, completeness {m['completeness']:.4g} m, chamfer "
            f"{m['chamfer']:.4g} m, precision {m['precision']:.3f}, recall {m['recall']:.3f}, F-score {m['fscore']:.3f}"
        )
    return lines


__all__ = ["evaluate_against_source", "format_metrics", "open_reference"]
