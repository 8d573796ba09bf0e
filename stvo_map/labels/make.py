"""``stvo-map labels``' work: a sequence in, a label folder (:mod:`stvo.io.label_dir`) out.

:func:`make_labels` loads the frames at the training's storage size with their poses
(:mod:`.sequence`), labels every ``stride``-th frame by multi-view stereo kept where multi-view
consistent (:mod:`.generate`), compares the labels with the dataset's depth where it has one
(:mod:`.check`) and writes the folder atomically. Frames not labelled (between strides) are in the
folder with depth 0.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.io.label_dir import check_output, write_labels
from stvo_map.labels.check import depth_error
from stvo_map.labels.generate import label_depths, label_mvs_config
from stvo_map.labels.sequence import load_sequence

# Readers with a depth the labels are checked against (:func:`_reference_depth`), and what it is.
REFERENCE_DEPTH_FORMATS = {"tartanair": "rendered depth",
                           "tum": "depth camera, re-sampled into the colour camera (shared centre and axis)"}


@dataclass
class LabelOptions:
    """Settings of :func:`make_labels`.

    Attributes:
        pose_source: ``"gt"`` (the dataset's poses) or ``"colmap"`` (COLMAP's incremental mapper).
        start, end: the frames ``[start, end)`` of the sequence (end None: to the last).
        crop_hw: the training crop ``(H, W)``: sets the storage size (:func:`stvo.train.real_scenes.storage_scale`).
        stride: label every ``stride``-th frame.
        intrinsics, calib: the camera of an input without one (see :func:`stvo.data.open_input`).
        check: compare with the dataset's depth when it has one.
        progress: progress bars.
    """

    pose_source: str = "gt"
    start: int = 0
    end: int | None = None
    crop_hw: tuple[int, int] = (120, 160)
    stride: int = 1
    intrinsics: object = None
    calib: object = None
    check: bool = True
    progress: bool = True


def _reference_depth(path, fmt: str, frames: np.ndarray, size_hw: tuple[int, int], source_hw: tuple[int, int],
                     colour_intrinsics):
    """The dataset's depth of those of ``frames`` that have one, at the labels' pixels: ``(rows (M,)
    positions in frames, depth (M, H, W))``, or None when no frame has one.

    TartanAir's depth is registered to its images. A TUM-layout depth (7-Scenes) is taken as the
    depth camera of the reader's calibration sharing the colour camera's centre and principal
    point, and re-sampled into the colour camera of ``colour_intrinsics`` (``--intrinsics``; the
    assumption and function of :func:`stvo.train.real_scenes.colour_depth_from_depth_camera`);
    without them the two are the same camera.
    """
    import cv2

    from stvo.data.detect import open_input
    from stvo.train.real_scenes import colour_depth_from_depth_camera

    src = open_input(path, start=int(frames.min()), end=int(frames.max()) + 1)
    pos = {int(s): k for k, s in enumerate(src.source_indices)}
    K_depth = np.asarray(src.intrinsics, np.float64)
    f_colour = float(colour_intrinsics[0]) if colour_intrinsics is not None else float(K_depth[0])
    rows, out = [], []
    for m, f in enumerate(frames):
        fr = src[pos[int(f)]]
        if fr.depth is None or fr.depth.shape != tuple(source_hw) or not (fr.depth > 0).any():
            continue  # no depth for this frame (7-Scenes: every 5th frame has one)
        d = fr.depth.astype(np.float32)
        if fmt == "tum" and f_colour != K_depth[0]:
            d = colour_depth_from_depth_camera(d, K_depth[2], K_depth[3], f_colour, float(K_depth[0]))
        rows.append(m)
        out.append(cv2.resize(d, (size_hw[1], size_hw[0]), interpolation=cv2.INTER_NEAREST))
    return (np.asarray(rows, np.int64), np.stack(out)) if rows else None


def make_labels(path, out_dir, options: LabelOptions | None = None) -> dict:
    """Label the sequence at ``path`` into ``out_dir`` (module docstring); returns the record."""
    opt = options or LabelOptions()
    if opt.stride < 1:
        raise InputError(f"labels: --stride must be >= 1, got {opt.stride}")
    if min(opt.crop_hw) < 8:
        raise InputError(f"labels: the training crop must be at least 8x8, got {opt.crop_hw}")
    check_output(out_dir)
    t0 = time.perf_counter()
    seq = load_sequence(path, opt.pose_source, opt.start, opt.end, opt.crop_hw, opt.intrinsics, opt.calib,
                        opt.progress)
    t_load = time.perf_counter() - t0
    res = label_depths(seq.images, seq.T_wc, seq.intrinsics, opt.stride, label_mvs_config(opt.progress))
    depths = np.zeros(seq.images.shape[:3], np.float32)
    depths[res.index] = res.depth
    labelled = seq.frames[res.index]
    record = {
        "input": str(Path(path).resolve()),
        "pose_source": seq.pose_source,
        "poses": seq.pose_info,
        "range": [int(opt.start), None if opt.end is None else int(opt.end)],
        "crop": [int(v) for v in opt.crop_hw],
        "source_size": [int(v) for v in seq.source_hw],
        "stride": int(opt.stride),
        "labelled": [int(f) for f in labelled],
        "kept_fraction": {str(int(f)): round(float(k), 5) for f, k in zip(labelled, res.kept)},
        "kept_fraction_mean": round(float(res.kept.mean()), 5),
        "mvs": res.mvs,
        "prior": res.prior,
        "views": {str(int(f)): [int(seq.frames[v]) for v in vs] for f, vs in zip(labelled, res.views)},
        "seconds": {"load": round(t_load, 2), **res.seconds},
    }
    from stvo.data.detect import detect_format

    fmt = detect_format(path)
    if opt.check and fmt in REFERENCE_DEPTH_FORMATS:
        ref = _reference_depth(path, fmt, labelled, depths.shape[1:], seq.source_hw, opt.intrinsics)
        if ref is not None:
            rows, ref_depth = ref
            record["check"] = {"reference": REFERENCE_DEPTH_FORMATS[fmt], "frames": len(rows),
                               **depth_error(res.depth[rows], ref_depth)}
    write_labels(out_dir, record, seq.frames, seq.image_paths, seq.timestamps, seq.T_wc, seq.intrinsics, depths)
    return record
