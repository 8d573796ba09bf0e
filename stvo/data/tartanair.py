"""TartanAir: ``image_left/NNNNNN_left.png``, ``depth_left/NNNNNN_left_depth.npy``, ``pose_left.txt``.

``pose_left.txt`` rows ``tx ty tz qx qy qz qw`` are camera-to-world poses in NED: the world frame
is north-east-down and the camera frame is x forward, y right, z down. This reader returns
``T_wc`` in OpenCV camera axes (x right, y down, z forward) and a world frame whose axes are the
NED world axes relabelled the same way (x east, y down, z north; gravity along +y), as in
TartanAir's own tools (``ned2cam``): ``T_cv = A T_ned A^-1`` with
``A = [[0, 1, 0], [0, 0, 1], [1, 0, 0]]`` (:data:`stvo.data.synthetic.NED_TO_CV`).

Intrinsics: ``calib.txt`` in the folder if present, else TartanAir's pinhole with a 90 degree
field of view, ``fx = fy = cx = W / 2``, ``cy = H / 2`` (640x480: 320 320 320 240, as the
dataset documents; the 2x downscaled P000 copy documents 160 160 160 120). Timestamps:
``times.txt`` if present, else ``index / fps``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stvo.data.calib import resolve_camera
from stvo.data.frame import FrameSource
from stvo.data.image_folder import CALIB_NAME, check_same_size, list_images, read_image
from stvo.data.poses import quat_to_matrix
from stvo.data.preprocess import PreprocessConfig
from stvo.errors import InputError

# NED (x forward, y right, z down) -> OpenCV (x right, y down, z forward), for camera and world
NED_TO_CV = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
TARTANAIR_FPS = 10.0  # nominal frame rate for timestamps (TartanAir ships none)


def ned_to_opencv(T_ned: np.ndarray) -> np.ndarray:
    """``(N, 4, 4)`` NED camera-to-world -> OpenCV camera axes in the relabelled world."""
    return NED_TO_CV @ T_ned @ NED_TO_CV.T


def opencv_to_ned(T_cv: np.ndarray) -> np.ndarray:
    """Inverse of :func:`ned_to_opencv`."""
    return NED_TO_CV.T @ T_cv @ NED_TO_CV


def read_tartanair_poses(path: Path) -> np.ndarray:
    """``pose_left.txt`` -> ``T_wc (N, 4, 4)`` in OpenCV convention."""
    if not path.is_file():
        raise InputError(f"TartanAir poses not found: {path}")
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise InputError(f"malformed TartanAir poses {path}: {e}") from e
    if a.shape[1] != 7:
        raise InputError(f"malformed TartanAir poses {path}: rows of {a.shape[1]} numbers, expected 7 (tx ty tz qx qy qz qw)")
    return ned_to_opencv(quat_to_matrix(a[:, :3], a[:, 3:]))


class TartanAirSource(FrameSource):
    """A TartanAir trajectory folder (left camera).

    Args:
        path: folder with ``image_left/`` (and ``depth_left/``, ``pose_left.txt``).
        depth: load ``depth_left`` when present.
        fps: frame rate for timestamps when there is no ``times.txt``.
        calib, intrinsics, start, end, stride, preprocess: see :func:`stvo.data.open_input`.
    """

    name = "tartanair"

    def __init__(self, path, *, depth: bool = True, fps: float = TARTANAIR_FPS, calib=None, intrinsics=None,
                 start: int = 0, end: int | None = None, stride: int = 1,
                 preprocess: PreprocessConfig | None = None) -> None:
        path = Path(path)
        self.files = list_images(path / "image_left")
        if not self.files:
            raise InputError(f"no images in {path / 'image_left'}")
        size = check_same_size(self.files)
        self.depth_files = None
        if depth and (path / "depth_left").is_dir():
            files = [path / "depth_left" / (f.stem.replace("_left", "") + "_left_depth.npy") for f in self.files]
            missing = [f for f in files if not f.is_file()]
            if missing:
                raise InputError(f"TartanAir depth missing for {len(missing)} frames, e.g. {missing[0]}")
            self.depth_files = files
        if calib is None and intrinsics is None and (path / CALIB_NAME).is_file():
            calib = path / CALIB_NAME
        w, h = size
        default = (np.array([w / 2.0, w / 2.0, w / 2.0, h / 2.0]), np.zeros(0))
        K, dist = resolve_camera(calib, intrinsics, default=default)
        if (path / "times.txt").is_file():
            ts = np.loadtxt(path / "times.txt", dtype=np.float64, ndmin=1)
            if len(ts) != len(self.files):
                raise InputError(f"{path / 'times.txt'} has {len(ts)} timestamps for {len(self.files)} images")
        else:
            ts = np.arange(len(self.files)) / float(fps)
        T = None
        if (path / "pose_left.txt").is_file():
            T = read_tartanair_poses(path / "pose_left.txt")
            if len(T) != len(self.files):
                raise InputError(f"{path / 'pose_left.txt'} has {len(T)} poses for {len(self.files)} images")
        self._setup(path, native_size=size, native_intrinsics=K, distortion=dist, raw_timestamps=ts,
                    raw_T_wc=T, has_depth=self.depth_files is not None, start=start, end=end, stride=stride,
                    preprocess=preprocess)

    def _load_image(self, raw_index: int) -> np.ndarray:
        return read_image(self.files[raw_index])

    def _load_depth(self, raw_index: int) -> np.ndarray | None:
        try:
            d = np.load(self.depth_files[raw_index])
        except (OSError, ValueError) as e:
            raise InputError(f"cannot read depth {self.depth_files[raw_index]}: {e}") from e
        return np.where(np.isfinite(d), d, 0.0).astype(np.float32)
