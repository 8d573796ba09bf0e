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

# Readers whose depth is registered to their images (pixel for pixel): the labels are checked
# against it. 7-Scenes / TUM depth comes from a separate depth camera (stvo.train.real_scenes
# re-samples it), so it is not compared here.
REGISTERED_DEPTH_FORMATS = ("tartanair",)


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


def _reference_depth(path, frames: np.ndarray, size_hw: tuple[int, int], source_hw: tuple[int, int]):
    """The dataset's depth of ``frames`` resized (nearest) to ``size_hw``, or None without one."""
    import cv2

    from stvo.data.detect import open_input

    src = open_input(path, start=int(frames.min()), end=int(frames.max()) + 1)
    pos = {int(s): k for k, s in enumerate(src.source_indices)}
    out = []
    for f in frames:
        fr = src[pos[int(f)]]
        if fr.depth is None or fr.depth.shape != tuple(source_hw):
            return None
        out.append(cv2.resize(fr.depth.astype(np.float32), (size_hw[1], size_hw[0]), interpolation=cv2.INTER_NEAREST))
    return np.stack(out)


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

    if opt.check and detect_format(path) in REGISTERED_DEPTH_FORMATS:
        ref = _reference_depth(path, labelled, depths.shape[1:], seq.source_hw)
        if ref is not None:
            record["check"] = depth_error(res.depth, ref)
    write_labels(out_dir, record, seq.frames, seq.image_paths, seq.timestamps, seq.T_wc, seq.intrinsics, depths)
    return record
