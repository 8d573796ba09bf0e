"""A depth-label folder: per-frame depth, poses and intrinsics of one sequence, for training.

``stvo-map labels`` writes it (the label generation lives in :mod:`stvo_map.labels`); the training
reader (:mod:`stvo.train.real_scenes`) reads it. This module is the one owner of its file names::

    LABELS/
      labels.json              the record: pose source, MVS settings, frames, kept fraction per frame
      images.txt               one source image path per frame, in frame order (absolute)
      poses_T_wc_tum.txt       camera-to-world poses, TUM format (timestamp tx ty tz qx qy qz qw)
      intrinsics.txt           fx fy cx cy at the label resolution (OpenCV pixel centres)
      depth/NNNNNN.npy         (H, W) float32 z-depth of frame NNNNNN (its index in the sequence); 0 = no label

Depth is in the poses' units (metres for ground-truth poses, COLMAP's arbitrary scale for COLMAP
poses). ``labels.json`` holds at least ``frames`` (the sequence indices, in the order of the other
files), ``size`` ``[H, W]`` and ``pose_source``.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.utils.atomic import atomic_dir

RECORD = "labels.json"
IMAGES = "images.txt"
POSES = "poses_T_wc_tum.txt"
INTRINSICS = "intrinsics.txt"
DEPTH_DIR = "depth"
DEPTH_NAME = "{:06d}.npy"


@dataclass
class Labels:
    """A label folder in memory.

    Attributes:
        path: the folder.
        record: ``labels.json``.
        frames: ``(N,)`` int64 sequence indices of the frames.
        image_paths: ``N`` source image paths.
        timestamps: ``(N,)`` float64.
        T_wc: ``(N, 4, 4)`` float64 camera-to-world.
        intrinsics: ``(4,)`` ``fx fy cx cy`` at ``size``.
        depths: ``(N, H, W)`` float32, 0 = no label.
    """

    path: Path
    record: dict
    frames: np.ndarray
    image_paths: list[str]
    timestamps: np.ndarray
    T_wc: np.ndarray
    intrinsics: np.ndarray
    depths: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        return int(self.depths.shape[1]), int(self.depths.shape[2])

    def depth_of(self, frame_ids) -> np.ndarray:
        """``(M, H, W)`` label depth of sequence frames ``frame_ids`` (zeros for frames not labelled)."""
        index = {int(f): k for k, f in enumerate(self.frames)}
        out = np.zeros((len(frame_ids),) + self.size, np.float32)
        for m, f in enumerate(frame_ids):
            if int(f) in index:
                out[m] = self.depths[index[int(f)]]
        return out


def record_digest(path: str | os.PathLike) -> str:
    """SHA-1 of a label folder's ``labels.json`` (what a cache stamp of the labels holds)."""
    p = Path(path) / RECORD
    if not p.is_file():
        raise InputError(f"{path}: not a label folder (no {RECORD}; made by 'stvo-map labels')")
    return hashlib.sha1(p.read_bytes()).hexdigest()


def check_output(out_dir: str | os.PathLike) -> None:
    """:class:`InputError` unless ``out_dir`` is absent, an empty folder or a label folder (writing
    replaces it as a whole)."""
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / RECORD).is_file())):
        raise InputError(f"labels: {out} exists and is not a label folder; the label folder replaces its --out "
                         "as a whole, so give a new folder or an earlier label folder")


def write_labels(out_dir: str | os.PathLike, record: dict, frames: np.ndarray, image_paths: list[str],
                 timestamps: np.ndarray, T_wc: np.ndarray, intrinsics: np.ndarray, depths: np.ndarray) -> Path:
    """Write a label folder atomically (replacing ``out_dir`` as a whole: it must be absent, empty or
    an earlier label folder, else :class:`InputError`).

    Args:
        record: the record's fields (``frames``, ``size`` and the file names are added here).
        frames: ``(N,)`` sequence indices; image_paths: ``N`` paths; timestamps: ``(N,)``.
        T_wc: ``(N, 4, 4)``; intrinsics: ``(4,)``; depths: ``(N, H, W)`` float32 (0 = no label).
    """
    from stvo.data.trajectory_io import write_tum

    n = len(frames)
    if not (len(image_paths) == len(timestamps) == len(T_wc) == len(depths) == n):
        raise InputError(f"labels: {n} frames but {len(image_paths)} images, {len(timestamps)} timestamps, "
                         f"{len(T_wc)} poses, {len(depths)} depth maps")
    check_output(out_dir)
    rec = dict(record)
    rec.update(frames=[int(f) for f in frames], size=[int(depths.shape[1]), int(depths.shape[2])],
               files={"images": IMAGES, "poses": POSES, "intrinsics": INTRINSICS,
                      "depth": f"{DEPTH_DIR}/{DEPTH_NAME}"})
    with atomic_dir(out_dir) as tmp:
        (tmp / DEPTH_DIR).mkdir()
        for f, d in zip(frames, depths):
            np.save(tmp / DEPTH_DIR / DEPTH_NAME.format(int(f)), np.asarray(d, np.float32))
        (tmp / IMAGES).write_text("".join(f"{p}\n" for p in image_paths))
        write_tum(tmp / POSES, np.asarray(timestamps, np.float64), np.asarray(T_wc, np.float64))
        (tmp / INTRINSICS).write_text(" ".join(repr(float(v)) for v in np.asarray(intrinsics).reshape(4)) + "\n")
        (tmp / RECORD).write_text(json.dumps(rec, indent=1) + "\n")
    return Path(out_dir)


def read_labels(path: str | os.PathLike) -> Labels:
    """Read a label folder; :class:`InputError` naming what is missing or inconsistent."""
    from stvo.data.trajectory_io import read_tum

    path = Path(path)
    if not path.is_dir():
        raise InputError(f"label folder not found: {path} (make one with 'stvo-map labels')")
    try:
        rec = json.loads((path / RECORD).read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: not a label folder (no {RECORD}; made by 'stvo-map labels')") from None
    except (OSError, ValueError) as e:
        raise InputError(f"{path / RECORD}: damaged ({e})") from None
    if not isinstance(rec, dict) or "frames" not in rec or "size" not in rec:
        raise InputError(f"{path / RECORD}: not a label record (no 'frames' / 'size')")
    frames = np.asarray(rec["frames"], np.int64)
    H, W = (int(v) for v in rec["size"])
    images_file = path / IMAGES
    if not images_file.is_file():
        raise InputError(f"{path}: no {IMAGES}")
    image_paths = [ln for ln in images_file.read_text().splitlines() if ln.strip()]
    t, T_wc = read_tum(path / POSES)
    try:
        intr = np.asarray([float(v) for v in (path / INTRINSICS).read_text().split()], np.float64)
    except (OSError, ValueError) as e:
        raise InputError(f"{path / INTRINSICS}: cannot read fx fy cx cy ({e})") from None
    if intr.shape != (4,):
        raise InputError(f"{path / INTRINSICS}: expected 4 numbers fx fy cx cy, got {intr.size}")
    if not (len(image_paths) == len(t) == len(frames)):
        raise InputError(f"{path}: {len(frames)} frames in {RECORD}, {len(image_paths)} in {IMAGES}, "
                         f"{len(t)} poses in {POSES}")
    depths = np.zeros((len(frames), H, W), np.float32)
    for k, f in enumerate(frames):
        p = path / DEPTH_DIR / DEPTH_NAME.format(int(f))
        try:
            d = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise InputError(f"{p}: missing or damaged label depth ({e})") from None
        if d.shape != (H, W):
            raise InputError(f"{p}: shape {d.shape}, the record says {(H, W)}")
        depths[k] = d
    return Labels(path, rec, frames, image_paths, t, T_wc, intr, depths)
