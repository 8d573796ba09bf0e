"""A folder of images (natural sort order) with a DROID calibration file or given intrinsics.

Images are turned upright by their EXIF orientation, and HEIC/HEIF photos are read through
pillow-heif (:mod:`stvo.data.exif`): sizes and intrinsics are those of the upright images, so a
calibration given for a folder of portrait photos is the portrait camera's.

Camera: ``intrinsics=`` numbers, else ``calib=`` file, else a ``calib.txt`` inside the folder, else
the first image's EXIF focal length (:func:`stvo.data.exif.exif_focal_px`, principal point at the
centre), else a guess (:func:`stvo.data.calib.guess_intrinsics`, flagged by ``intrinsics_guessed``).
``intrinsics_source`` names which (``--intrinsics``, ``calib file``, ``exif``, ``guess``) and
``intrinsics_note`` says it in one line. Timestamps are ``index / fps``. All images must have the
same upright size (checked from the file headers when the folder is opened).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from stvo.data.calib import guess_intrinsics, guess_note, resolve_camera
from stvo.data.exif import HEIF_EXTENSIONS, ImageMeta, exif_focal_px, read_meta, read_upright
from stvo.data.frame import FrameSource
from stvo.data.preprocess import PreprocessConfig
from stvo.errors import InputError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp") + HEIF_EXTENSIONS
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
    """Upright ``(W, H)`` from the file header (EXIF orientation applied); InputError when it is not
    a readable image."""
    return read_meta(path).size


def _oriented(meta: ImageMeta) -> str:
    return "" if meta.orientation == 1 else f" (stored {meta.stored_size[0]}x{meta.stored_size[1]}, EXIF orientation {meta.orientation})"


def check_same_size(files: list[Path], metas: list[ImageMeta] | None = None) -> tuple[int, int]:
    """The common upright ``(W, H)`` of ``files``; InputError naming the first file and the first
    one of a different size, with both sizes."""
    metas = metas or [read_meta(p) for p in files]
    size0 = metas[0].size
    for p, m in zip(files[1:], metas[1:]):
        s = m.size
        if s != size0:
            raise InputError(
                f"images of mixed sizes: {files[0].name} is {size0[0]}x{size0[1]}{_oriented(metas[0])} but {p.name} "
                f"is {s[0]}x{s[1]}{_oriented(m)} (in {p.parent}); all frames must have the same size"
            )
    return size0


def read_image(path: Path) -> np.ndarray:
    """The upright image (EXIF orientation applied; HEIC/HEIF through pillow-heif), BGR as OpenCV
    reads it (grey promoted later); InputError instead of ``None``."""
    return read_upright(path)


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
        self._metas = [read_meta(p) for p in files]
        size = check_same_size(files, self._metas)
        # the first image's EXIF focal length, whatever camera is used (--calib auto checks against it)
        exif = exif_focal_px(self._metas[0])
        self.exif_focal_px = None if exif is None else exif[0]
        self.intrinsics_source = "--intrinsics" if intrinsics is not None else "calib file" if calib is not None else None
        if calib is None and intrinsics is None and (path / CALIB_NAME).is_file():
            calib, self.intrinsics_source = path / CALIB_NAME, "calib file"
        cam = resolve_camera(calib, intrinsics)
        self.intrinsics_guessed = cam is None and exif is None
        if cam is not None:
            K, dist = cam
            self.intrinsics_note = f"intrinsics: {self.intrinsics_source} -> fx {K[0]:.0f} px"
        elif exif is not None:
            f = exif[0]
            K, dist = np.array([f, f, (size[0] - 1) / 2.0, (size[1] - 1) / 2.0]), np.zeros(0)
            self.intrinsics_source, self.intrinsics_note = "exif", f"intrinsics: {exif[1]}"
        else:
            K, dist = guess_intrinsics(size), np.zeros(0)
            self.intrinsics_source, self.intrinsics_note = "guess", guess_note(size)
        if fps <= 0:
            raise InputError(f"fps must be positive, got {fps}")
        self._setup(path, native_size=size, native_intrinsics=K, distortion=dist,
                    raw_timestamps=np.arange(len(files)) / float(fps),
                    start=start, end=end, stride=stride, preprocess=preprocess)

    def _load_image(self, raw_index: int) -> np.ndarray:
        return read_upright(self.files[raw_index], self._metas[raw_index])
