"""Frames in, trajectories out: readers, preprocessing, trajectory files, synthetic scenes.

* :func:`open_input` (``detect.py``) opens a video, image folder, TUM RGB-D, EuRoC, KITTI, ETH3D
  or TartanAir sequence as a :class:`FrameSource` of :class:`Frame` s (``frame.py``).
* ``preprocess.py``: undistortion, resize, crop to multiples of 8, exact intrinsics.
* ``trajectory_io.py``: TUM / KITTI / EuRoC csv trajectory files.
* ``synthetic.py``: procedural RGB-D scenes rendered with Open3D ray casting.
"""
import stvo.data._cv2_quiet  # noqa: F401  (first: quiets OpenCV/FFmpeg stderr before any cv2 use)
from stvo.data.detect import FORMATS, detect_format, open_input
from stvo.data.frame import Frame, FrameSource
from stvo.data.trajectory_io import (
    read_euroc_csv,
    read_kitti,
    read_trajectory,
    read_tum,
    write_euroc_csv,
    write_kitti,
    write_tum,
)

__all__ = [
    "FORMATS",
    "Frame",
    "FrameSource",
    "detect_format",
    "open_input",
    "read_euroc_csv",
    "read_kitti",
    "read_trajectory",
    "read_tum",
    "write_euroc_csv",
    "write_kitti",
    "write_tum",
]
