"""A folder of images (natural sort order) with a DROID calibration file or given intrinsics.

Camera: ``intrinsics=`` numbers, else ``calib=`` file, else a ``calib.txt`` inside the folder, else
a guess (:func:`stvo.data.calib.guess_intrinsics`, flagged by ``intrinsics_guessed``).
Timestamps are ``index / fps``. All images must have the same size (checked from the file headers
when the folder is opened).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from stvo.data.calib import guess_intrinsics, resolve_camera
from stvo.data.frame import FrameSource
from stvo.data.preprocess import PreprocessConfig
from stvo.errors import InputError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
DEFAULT_FPS = 30.0  # frame rate assumed for timestamps of image folders and videos without one
CALIB_NAME = "calib.txt"  # calibration file looked for next to the images


def natural_key(name: str) -> list:
    """Sort key putting ``img2`` before ``img10``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files directly inside ``folder``, in natural order."""
    folder = Path(folder)
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS]
    return sorted(files, key=lambda p: natural_key(p.name))


def image_size(path: Path) -> tuple[int, int]:
    """``(W, H)`` from the file header; InputError when it is not a readable image."""
    try:
        with Image.open(path) as im:
            return im.size
    except (UnidentifiedImageError, OSError) as e:
        raise InputError(f"cannot read image {path}: not an image or corrupt ({e.__class__.__name__})") from e


def check_same_size(files: list[Path]) -> tuple[int, int]:
    """The common ``(W, H)`` of ``files``; InputError naming the first file of a different size."""
    size0 = image_size(files[0])
    for p in files[1:]:
        s = image_size(p)
        if s != size0:
            raise InputError(
                f"images of mixed sizes: {files[0].name} is {size0[0]}x{size0[1]} but {p.name} is "
                f"{s[0]}x{s[1]} (in {p.parent}); all frames must have the same size"
            )
    return size0


def read_image(path: Path) -> np.ndarray:
    """``cv2.imread`` that raises InputError instead of returning None (BGR, grey promoted later)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot read image {path}: not an image or corrupt")
    return img


class ImageFolderSource(FrameSource):
    """Images of one folder in natural order.

    Args:
        path: the folder.
        calib: DROID calibration file ``fx fy cx cy [k1 k2 p1 p2 [k3]]``.
        intrinsics: the same numbers given directly (takes precedence over ``calib``).
        fps: frame rate for the timestamps ``index / fps``.
        start, end, stride, preprocess: see :class:`~stvo.data.frame.FrameSource`.
    """

    name = "images"

    def __init__(self, path, *, calib=None, intrinsics=None, fps: float = DEFAULT_FPS, start: int = 0,
                 end: int | None = None, stride: int = 1, preprocess: PreprocessConfig | None = None) -> None:
        path = Path(path)
        if not path.is_dir():
            raise InputError(f"image folder not found: {path}")
        files = list_images(path)
        if not files:
            raise InputError(f"no images in folder {path} (looked for {', '.join(IMAGE_EXTENSIONS)})")
        self.files = files
        size = check_same_size(files)
        if calib is None and intrinsics is None and (path / CALIB_NAME).is_file():
            calib = path / CALIB_NAME
        cam = resolve_camera(calib, intrinsics)
        self.intrinsics_guessed = cam is None
        K, dist = cam if cam is not None else (guess_intrinsics(size), np.zeros(0))
        if fps <= 0:
            raise InputError(f"fps must be positive, got {fps}")
        self._setup(path, native_size=size, native_intrinsics=K, distortion=dist,
                    raw_timestamps=np.arange(len(files)) / float(fps),
                    start=start, end=end, stride=stride, preprocess=preprocess)

    def _load_image(self, raw_index: int) -> np.ndarray:
        return read_image(self.files[raw_index])
