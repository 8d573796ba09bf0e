"""TUM RGB-D: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` (+ ``rgb/``, ``depth/``).

``rgb.txt`` / ``depth.txt`` rows are ``timestamp filename``; depth PNGs are uint16 with
:data:`DEPTH_SCALE` units per metre. Depth and ground truth are associated to every RGB frame by
nearest timestamp within :data:`stvo.data.poses.MAX_TIME_DIFF` (ground truth is interpolated between the two samples
around the frame, TUM's 100 Hz mocap). Intrinsics: ``calib=`` / ``intrinsics=``, else
``calib.txt`` in the folder, else TUM's published calibration of the freiburg1/2/3 camera named in
the folder name, else TUM's "ROS default" (flagged by ``intrinsics_guessed``).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from stvo.data.calib import resolve_camera
from stvo.data.frame import FrameSource
from stvo.data.image_folder import CALIB_NAME, check_same_size, read_image
from stvo.data.poses import MAX_TIME_DIFF, associate_poses, nearest_indices
from stvo.data.preprocess import PreprocessConfig
from stvo.data.trajectory_io import read_tum
from stvo.errors import InputError

DEPTH_SCALE = 5000.0  # TUM RGB-D and ETH3D SLAM: depth PNG value / 5000 = metres
# TUM RGB-D published colour camera calibrations (fx fy cx cy d0 d1 d2 d3 d4), from
# https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats#intrinsic_camera_calibration_of_the_kinect
TUM_CAMERAS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3, 0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
    "freiburg2": (520.9, 521.0, 325.1, 249.7, 0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
TUM_ROS_DEFAULT = (525.0, 525.0, 319.5, 239.5)  # TUM: "ROS default" intrinsics for unknown Kinects


def read_file_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """``timestamp filename`` rows (``#`` comments) -> ``(timestamps (N,), names)``."""
    if not path.is_file():
        raise InputError(f"file list not found: {path}")
    ts, names = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            ts.append(float(parts[0]))
            names.append(parts[1])
        except (ValueError, IndexError):
            raise InputError(f"malformed file list {path}, line {lineno}: expected 'timestamp filename'")
    return np.array(ts, np.float64), names


def nearest(query: np.ndarray, ref: np.ndarray, max_diff: float = MAX_TIME_DIFF) -> np.ndarray:
    """Index of the nearest ``ref`` timestamp for each ``query`` (-1 when farther than ``max_diff``)."""
    idx, ok = nearest_indices(query, ref, max_diff)
    return np.where(ok, idx, -1)


class TumSource(FrameSource):
    """A TUM RGB-D sequence (also the base of the ETH3D SLAM reader).

    Args:
        path: the sequence folder.
        depth: load depth when ``depth.txt`` exists.
        calib, intrinsics, start, end, stride, preprocess: see :func:`stvo.data.open_input`.
    """

    name = "tum"

    def __init__(self, path, *, depth: bool = True, calib=None, intrinsics=None, start: int = 0,
                 end: int | None = None, stride: int = 1, preprocess: PreprocessConfig | None = None) -> None:
        path = Path(path)
        ts, names = read_file_list(path / "rgb.txt")
        if not names:
            raise InputError(f"{path / 'rgb.txt'} lists no images")
        self.files = [path / n for n in names]
        missing = [f for f in self.files if not f.is_file()]
        if missing:
            raise InputError(f"{len(missing)} images listed in {path / 'rgb.txt'} are missing, e.g. {missing[0]}")
        size = check_same_size(self.files)
        self.depth_files = None
        if depth and (path / "depth.txt").is_file():
            dts, dnames = read_file_list(path / "depth.txt")
            idx = nearest(ts, dts)
            self.depth_files = [path / dnames[i] if i >= 0 else None for i in idx]
        self.intrinsics_guessed = False
        K, dist = self._camera(path, calib, intrinsics)
        T = None
        gt = path / "groundtruth.txt"
        if gt.is_file():
            gt_ts, gt_T = read_tum(gt)
            T, _ = associate_poses(ts, gt_ts, gt_T, max_diff=MAX_TIME_DIFF)
        self._setup(path, native_size=size, native_intrinsics=K, distortion=dist, raw_timestamps=ts,
                    raw_T_wc=T, has_depth=self.depth_files is not None, start=start, end=end, stride=stride,
                    preprocess=preprocess)

    def _camera(self, path: Path, calib, intrinsics):
        if calib is None and intrinsics is None and (path / CALIB_NAME).is_file():
            calib = path / CALIB_NAME
        cam = resolve_camera(calib, intrinsics)
        if cam is not None:
            return cam
        for key, vals in TUM_CAMERAS.items():
            if key in path.name.lower():
                return resolve_camera(None, vals)
        self.intrinsics_guessed = True
        return resolve_camera(None, TUM_ROS_DEFAULT)

    def _load_image(self, raw_index: int) -> np.ndarray:
        return read_image(self.files[raw_index])

    def _load_depth(self, raw_index: int) -> np.ndarray | None:
        f = self.depth_files[raw_index]
        if f is None:
            return np.zeros(self.native_size[::-1], np.float32)
        d = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise InputError(f"cannot read depth image {f}")
        return d.astype(np.float32) / DEPTH_SCALE
