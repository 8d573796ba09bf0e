"""KITTI odometry: ``sequences/NN/{image_0|image_2, calib.txt, times.txt}`` + ``poses/NN.txt``.

Intrinsics come from the camera's projection matrix in ``calib.txt`` (``P0`` for ``image_0``,
``P2`` for ``image_2``). Ground truth ``poses/NN.txt`` (looked for at ``../../poses/NN.txt``
from the sequence folder, or passed as ``poses=``) holds camera-to-world poses of the left grey
camera 0. The rectified projection matrices are ``P_i = K [I | t_i]``, with ``t_i`` the
translation from camera 0 to camera i (``X_ci = X_c0 + t_i``: the rectified cameras differ by a
translation only), so ``t_i = K^-1 P_i[:, 3]`` (:func:`camera_offset`) and the poses of camera i
are ``T_wci = T_wc0 [I | -t_i]``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stvo.data.calib import resolve_camera
from stvo.data.frame import FrameSource
from stvo.data.image_folder import check_same_size, list_images, read_image
from stvo.data.preprocess import PreprocessConfig
from stvo.data.trajectory_io import read_kitti
from stvo.errors import InputError


def read_kitti_calib(path: Path) -> dict[str, np.ndarray]:
    """``calib.txt`` -> ``{"P0": (3, 4), "P1": ..., "Tr": ...}``."""
    if not path.is_file():
        raise InputError(f"KITTI calibration not found: {path}")
    out = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if ":" not in line:
            continue
        key, vals = line.split(":", 1)
        try:
            v = np.array([float(x) for x in vals.split()], np.float64)
        except ValueError:
            raise InputError(f"malformed KITTI calibration {path}, line {lineno}")
        if v.size != 12:
            raise InputError(f"malformed KITTI calibration {path}, line {lineno}: {key} has {v.size} numbers, expected 12")
        out[key.strip()] = v.reshape(3, 4)
    return out


def camera_offset(P: np.ndarray) -> np.ndarray:
    """Translation ``t`` of a rectified KITTI projection matrix ``P = K [I | t]``.

    Args:
        P: (3, 4) projection matrix (``P0`` .. ``P3`` of ``calib.txt``).
    Returns:
        (3,) ``t = K^-1 P[:, 3]``: a point ``X`` in camera 0 is ``X + t`` in this camera.
    """
    return np.linalg.solve(P[:, :3], P[:, 3])


class KittiSource(FrameSource):
    """A KITTI odometry sequence.

    Args:
        path: ``.../sequences/NN``.
        camera: 0 (left grey) or 2 (left colour); default: 0 if present, else 2.
        poses: ground-truth file (default ``../../poses/NN.txt`` when it exists).
        calib, intrinsics, start, end, stride, preprocess: see :func:`stvo.data.open_input`.
    """

    name = "kitti"

    def __init__(self, path, *, camera: int | None = None, poses=None, calib=None, intrinsics=None,
                 start: int = 0, end: int | None = None, stride: int = 1,
                 preprocess: PreprocessConfig | None = None) -> None:
        path = Path(path)
        if camera is None:
            camera = 0 if (path / "image_0").is_dir() else 2
        if camera not in (0, 1, 2, 3):
            raise InputError(f"KITTI camera must be 0, 1, 2 or 3, got {camera}")
        img_dir = path / f"image_{camera}"
        if not img_dir.is_dir():
            raise InputError(f"KITTI sequence {path} has no image_{camera}/ folder")
        self.files = list_images(img_dir)
        if not self.files:
            raise InputError(f"no images in {img_dir}")
        size = check_same_size(self.files)
        P = read_kitti_calib(path / "calib.txt").get(f"P{camera}")
        if P is None:
            raise InputError(f"{path / 'calib.txt'} has no P{camera} line")
        K = np.array([P[0, 0], P[1, 1], P[0, 2], P[1, 2]])
        K, dist = resolve_camera(calib, intrinsics, default=(K, np.zeros(0)))
        times = path / "times.txt"
        if times.is_file():
            ts = np.loadtxt(times, dtype=np.float64, ndmin=1)
            if len(ts) != len(self.files):
                raise InputError(f"{times} has {len(ts)} timestamps for {len(self.files)} images")
        else:
            ts = np.arange(len(self.files)) * 0.1  # KITTI odometry is recorded at 10 Hz
        if poses is None:
            cand = path.parent.parent / "poses" / f"{path.name}.txt"
            poses = cand if cand.is_file() else None
        T = None
        if poses is not None:
            T = read_kitti(poses)
            if len(T) != len(self.files):
                raise InputError(f"{poses} has {len(T)} poses for {len(self.files)} images")
            off = np.eye(4)  # T_c0_ci: camera i's pose in camera 0 (rectified: pure translation)
            off[:3, 3] = -camera_offset(P)
            T = T @ off
        self._setup(path, native_size=size, native_intrinsics=K, distortion=dist, raw_timestamps=ts,
                    raw_T_wc=T, start=start, end=end, stride=stride, preprocess=preprocess)

    def _load_image(self, raw_index: int) -> np.ndarray:
        return read_image(self.files[raw_index])
