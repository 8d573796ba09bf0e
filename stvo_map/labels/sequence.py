"""The frames, poses and intrinsics a label folder is made from, at the training's storage size.

:func:`load_sequence` opens a sequence with :func:`stvo.data.open_input` (the default
preprocessing: the bottom / right crop to multiples of 8, as the training reader
:mod:`stvo.train.real_scenes` has it), takes the frames ``[start, end)`` and resizes them by
:func:`stvo.train.real_scenes.storage_scale` for the training crop (``cv2.INTER_AREA``, the
intrinsics by :func:`stvo.geom.projective.scale_intrinsics`): the labels are pixel-aligned with the
images training stores. Poses:

* ``gt``: the dataset's ground truth (KITTI ``poses/NN.txt``, TartanAir, TUM / 7-Scenes);
* ``colmap``: COLMAP's incremental mapper on the resized frames (:func:`stvo_map.colmap.sfm.run_sfm`,
  one ``SIMPLE_PINHOLE`` camera whose focal length bundle adjustment refines from the reader's
  intrinsics, a guess for a folder without calibration); poses in COLMAP's units, as it gives
  them; frames COLMAP does not register are left out. The intrinsics are then COLMAP's.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from stvo.data.detect import open_input
from stvo.data.frame import Frame
from stvo.errors import InputError
from stvo.geom.projective import scale_intrinsics
from stvo.train.real_scenes import storage_scale

POSE_SOURCES = ("gt", "colmap")


@dataclass
class LabelSequence:
    """Frames to label.

    Attributes:
        images: ``(N, H, W, 3)`` uint8 BGR at the storage size.
        T_wc: ``(N, 4, 4)`` camera-to-world.
        intrinsics: ``(4,)`` at ``(H, W)``.
        frames: ``(N,)`` the frames' indices in the sequence.
        timestamps: ``(N,)`` seconds.
        image_paths: ``N`` source image files (absolute).
        source_hw: ``(H, W)`` of the reader's frames before the resize (after its crop).
        pose_source: ``"gt"`` or ``"colmap"``.
        pose_info: what the pose source reports (COLMAP: registered frames, focal length, points).
    """

    images: np.ndarray
    T_wc: np.ndarray
    intrinsics: np.ndarray
    frames: np.ndarray
    timestamps: np.ndarray
    image_paths: list[str]
    source_hw: tuple[int, int]
    pose_source: str
    pose_info: dict = field(default_factory=dict)


def _colmap_poses(images: np.ndarray, K: np.ndarray, frames: np.ndarray, timestamps: np.ndarray, progress: bool):
    """COLMAP's ``T_wc (N, 4, 4)`` (NaN where not registered), its intrinsics ``(4,)`` and a summary."""
    from stvo_map.colmap.sfm import ColmapSfmConfig, run_sfm

    fr = [Frame(float(t), im, np.asarray(K, np.float64), index=k, source_index=int(f))
          for k, (t, im, f) in enumerate(zip(timestamps, images, frames))]
    sfm = run_sfm(fr, ColmapSfmConfig(camera_model="SIMPLE_PINHOLE", refine_intrinsics=True), progress=progress)
    if not sfm.ok:
        raise InputError(f"labels: COLMAP registered {sfm.n_registered} of {sfm.n_frames} frames; "
                         "no poses to label with (try more frames, or a sequence with more texture)")
    f, cx, cy = (float(v) for v in sfm.camera_params[:3])
    from stvo_map.export.colmap import COLMAP_PIXEL_OFFSET

    intr = np.array([f, f, cx - COLMAP_PIXEL_OFFSET, cy - COLMAP_PIXEL_OFFSET], np.float64)
    info = {"registered": sfm.n_registered, "frames": sfm.n_frames, "focal_px": f, "points3D": sfm.n_points3D,
            "mean_reprojection_error_px": sfm.mean_reprojection_error, "camera_model": sfm.camera_model}
    return sfm.T_wc, intr, info


def load_sequence(path, pose_source: str = "gt", start: int = 0, end: int | None = None,
                  crop_hw: tuple[int, int] = (120, 160), intrinsics=None, calib=None,
                  progress: bool = True) -> LabelSequence:
    """The frames ``[start, end)`` of ``path`` at the storage size of ``crop_hw``, with poses (module docstring).

    Raises:
        InputError: unknown pose source, no ground truth, a reader without image files (a video) or
            with lens distortion, too few frames, COLMAP failing.
    """
    if pose_source not in POSE_SOURCES:
        raise InputError(f"labels: pose source must be one of {', '.join(POSE_SOURCES)}, got {pose_source!r}")
    src = open_input(path, start=start, end=end, intrinsics=intrinsics, calib=calib)
    files = getattr(src, "files", None)
    if files is None:
        raise InputError(f"labels: {path} is a {src.name} input without image files; "
                         "labels list their source images (extract the frames to a folder first)")
    if len(src.distortion) and np.any(src.distortion != 0):
        raise InputError(f"labels: {path} has lens distortion; labels need undistorted image files")
    frames = [src[i] for i in range(len(src))]
    if not frames:
        raise InputError(f"labels: no frames in {path} between {start} and {end}")
    ids = np.asarray(src.source_indices, np.int64)
    images = np.stack([f.image if f.image.ndim == 3 else np.repeat(f.image[..., None], 3, -1) for f in frames])
    h0, w0 = images.shape[1:3]
    K = np.asarray(src.intrinsics, np.float64)
    s = storage_scale((h0, w0), crop_hw)
    if s < 1.0:
        w1, h1 = max(8, int(round(w0 * s))), max(8, int(round(h0 * s)))
        images = np.stack([cv2.resize(im, (w1, h1), interpolation=cv2.INTER_AREA) for im in images])
        K = scale_intrinsics(K, w1 / w0, h1 / h0)
    stamps = np.asarray([f.timestamp for f in frames], np.float64)
    info: dict = {}
    if pose_source == "gt":
        if any(f.T_wc is None for f in frames):
            raise InputError(f"labels: {path} has no ground-truth pose for some of the frames; use --poses colmap")
        T_wc = np.stack([f.T_wc for f in frames]).astype(np.float64)
    else:
        T_wc, K, info = _colmap_poses(images, K, ids, stamps, progress)
        reg = np.isfinite(T_wc).all(axis=(1, 2))
        images, T_wc, ids, stamps = images[reg], T_wc[reg], ids[reg], stamps[reg]
    paths = [str(Path(files[int(i)]).resolve()) for i in ids]
    return LabelSequence(images, T_wc, K, ids, stamps, paths, (h0, w0), pose_source, info)
