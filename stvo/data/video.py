"""A video file read with OpenCV's FFMPEG backend (.mp4, .avi, .mkv, ...).

Camera: ``intrinsics=`` numbers, else ``calib=`` file, else ``calib.txt`` next to the video, else a
guess (``intrinsics_guessed``). Timestamps are ``frame number / fps`` (the container's fps, or
30). Ground truth: ``groundtruth=`` TUM file, else ``groundtruth.txt`` next to the video (as
:func:`stvo.data.synthetic.write_video` writes), associated by timestamp.

OpenCV opens a missing file without an exception (``isOpened() == False``) and containers often
misreport their frame count, so the file is checked and its frames counted by decoding once when
the source is created. Iteration decodes sequentially; random access (``source[i]``) seeks.

Rotation: phones record portrait video as landscape pixels plus a display matrix (the MP4 track
header's matrix, FFmpeg's display-matrix side data) saying how to turn them. OpenCV reports it as
``CAP_PROP_ORIENTATION_META`` (degrees clockwise: 0, 90, 180, 270) and, by default in its FFmpeg
backend, also applies it (``CAP_PROP_ORIENTATION_AUTO``); this reader switches the automatic
rotation off and turns the frames itself (:data:`ROTATIONS`), so that the frames are upright
whatever the OpenCV build's default. Sizes and intrinsics are those of the upright frames: a
calibration given for a portrait phone video is the portrait camera's.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from stvo.data.calib import guess_intrinsics, guess_note, resolve_camera
from stvo.data.frame import Frame, FrameSource
from stvo.data.image_folder import CALIB_NAME, DEFAULT_FPS
from stvo.data.poses import associate_poses
from stvo.data.preprocess import PreprocessConfig
from stvo.data.trajectory_io import read_tum
from stvo.errors import InputError

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv")
GROUNDTRUTH_NAME = "groundtruth.txt"  # TUM ground truth looked for next to the video
# CAP_PROP_ORIENTATION_META (clockwise degrees that turn the stored frame upright) -> cv2.rotate code
ROTATIONS = {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}


def _open(path: Path) -> tuple[cv2.VideoCapture, int]:
    """The capture (automatic rotation off) and the clockwise rotation its metadata asks for."""
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        cap.release()
        raise InputError(f"cannot open video {path}: corrupt file or unsupported format")
    cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 0)  # turned below, by the metadata (module docstring)
    meta = cap.get(cv2.CAP_PROP_ORIENTATION_META)
    rotation = int(round(meta)) % 360 if meta and np.isfinite(meta) else 0
    if cap.get(cv2.CAP_PROP_ORIENTATION_AUTO) != 0:  # a backend that cannot switch it off turned the frame
        rotation = 0
    return cap, rotation if rotation in ROTATIONS else 0


def _upright(img: np.ndarray, rotation: int) -> np.ndarray:
    return cv2.rotate(img, ROTATIONS[rotation]) if rotation else img


class VideoSource(FrameSource):
    """Frames of a video file.

    Args:
        path: the video file.
        calib, intrinsics: camera (see the module docstring).
        groundtruth: optional TUM trajectory whose timestamps are ``frame / fps``.
        start, end, stride, preprocess: see :class:`~stvo.data.frame.FrameSource` (frame numbers).
    """

    name = "video"

    def __init__(self, path, *, calib=None, intrinsics=None, groundtruth=None, start: int = 0,
                 end: int | None = None, stride: int = 1, preprocess: PreprocessConfig | None = None) -> None:
        path = Path(path)
        if not path.is_file():
            raise InputError(f"video file not found: {path}")
        cap, self.rotation = _open(path)
        try:
            fps = cap.get(cv2.CAP_PROP_FPS)
            ok, first = cap.read()
            if not ok or first is None:
                raise InputError(f"cannot decode video {path}: no frames (corrupt file or unsupported codec)")
            count = 1
            while cap.grab():
                count += 1
        finally:
            cap.release()
        self.fps = float(fps) if fps and np.isfinite(fps) and fps > 0 else DEFAULT_FPS
        first = _upright(first, self.rotation)
        size = (first.shape[1], first.shape[0])
        self.exif_focal_px = None  # videos carry no focal length OpenCV reads
        self.intrinsics_source = "--intrinsics" if intrinsics is not None else "calib file" if calib is not None else None
        if calib is None and intrinsics is None and (path.parent / CALIB_NAME).is_file():
            calib, self.intrinsics_source = path.parent / CALIB_NAME, "calib file"
        cam = resolve_camera(calib, intrinsics)
        self.intrinsics_guessed = cam is None
        if cam is not None:
            K, dist = cam
            self.intrinsics_note = f"intrinsics: {self.intrinsics_source} -> fx {K[0]:.0f} px"
        else:
            K, dist = guess_intrinsics(size), np.zeros(0)
            self.intrinsics_source, self.intrinsics_note = "guess", guess_note(size)
        ts = np.arange(count) / self.fps
        if groundtruth is None and (path.parent / GROUNDTRUTH_NAME).is_file():
            groundtruth = path.parent / GROUNDTRUTH_NAME
        T = None
        if groundtruth is not None:
            gt_ts, gt_T = read_tum(groundtruth)
            T, _ = associate_poses(ts, gt_ts, gt_T, max_diff=0.5 / self.fps)
        self._setup(path, native_size=size, native_intrinsics=K, distortion=dist, raw_timestamps=ts,
                    raw_T_wc=T, start=start, end=end, stride=stride, preprocess=preprocess)

    def _load_image(self, raw_index: int) -> np.ndarray:
        cap, rotation = _open(self.path)
        try:
            cap.set(cv2.CAP_PROP_POS_FRAMES, raw_index)
            ok, img = cap.read()
        finally:
            cap.release()
        if not ok:
            raise InputError(f"cannot decode frame {raw_index} of video {self.path}")
        return _upright(img, rotation)

    def __iter__(self) -> Iterator[Frame]:
        cap, rotation = _open(self.path)
        try:
            wanted = iter(enumerate(self._indices.tolist()))
            nxt = next(wanted, None)
            raw = 0
            while nxt is not None:
                ok = cap.grab()
                if not ok:
                    raise InputError(f"video {self.path} ended early at frame {raw} (corrupt file?)")
                if raw == nxt[1]:
                    def load():
                        ok, img = cap.retrieve()
                        if not ok:
                            raise InputError(f"cannot decode frame {raw} of video {self.path}")
                        return _upright(img, rotation)
                    yield self._frame(nxt[0], raw, load)  # (a frame handed over is not retrieved)
                    nxt = next(wanted, None)
                raw += 1
        finally:
            cap.release()
