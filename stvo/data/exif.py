"""What phones write into their photos: EXIF orientation, the lens's focal length, HEIC/HEIF files.

**Orientation.** A phone stores the sensor's pixels as they come (landscape) and records how to
turn them upright in the EXIF ``Orientation`` tag (0x0112, values 1..8, Exif 2.32 / CIPA DC-008
section 4.6.4). :func:`apply_orientation` applies the tag with array flips and transposes (the
same transforms as Pillow's ``ImageOps.exif_transpose``), so every reader yields upright frames
and every size (``(W, H)``) and intrinsic matrix refers to the upright image: a calibration file
or ``--intrinsics`` given for such a folder must be the upright image's camera (a portrait photo's
``fx fy cx cy`` with ``cx ~ W / 2`` of the portrait width).

**HEIC/HEIF** (iPhone's default photo format) is decoded by libheif through ``pillow-heif``;
libheif applies the file's rotation / mirror boxes itself and pillow-heif then reports
``Orientation = 1``, so a HEIC is never turned twice.

**Focal length.** :func:`exif_focal_px` converts the EXIF focal length to pixels of the upright
image:

* ``FocalLengthIn35mmFilm`` (0xA405, the "35 mm equivalent" phones always write):
  ``f_px = f35 / 36 mm * max(W, H)``. The equivalent focal length is the focal length a 35 mm film
  camera (a 36 x 24 mm frame) would need for the same field of view, so the image's long side
  corresponds to the film's 36 mm side (exact for a 3:2 image; makers that define the
  equivalence by the diagonal instead differ from it by 4 % for 4:3 and 16:9 images).
* else ``FocalLength`` (0x920A, mm) with ``FocalPlaneXResolution`` (0xA20E, pixels per
  ``FocalPlaneResolutionUnit`` 0xA210 of the sensor): ``f_px = f_mm * pixels per mm``.

A value whose field of view is outside :data:`PLAUSIBLE_FOV_DEG` is ignored (a wrong or stale tag).
"""
from __future__ import annotations

import contextlib
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from stvo.errors import InputError

HEIF_EXTENSIONS = (".heic", ".heif")
ORIENTATION_TAG = 0x0112  # IFD0 Orientation, 1..8
EXIF_IFD_TAG = 0x8769  # pointer to the Exif sub-IFD that holds the focal-length tags
FOCAL_LENGTH_TAG = 0x920A  # FocalLength, mm (rational)
FOCAL_35MM_TAG = 0xA405  # FocalLengthIn35mmFilm, mm (integer)
FOCAL_PLANE_X_RES_TAG = 0xA20E  # FocalPlaneXResolution: sensor pixels per resolution unit
FOCAL_PLANE_UNIT_TAG = 0xA210  # FocalPlaneResolutionUnit: 2 inch (the default), 3 cm, 4 mm, 5 um
FOCAL_PLANE_UNIT_MM = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}  # unit code -> mm (1 "none": Exif says inch)
FILM_35MM_LONG_SIDE_MM = 36.0  # the 35 mm film frame is 36 x 24 mm
# Fields of view (across the long side) an EXIF focal length may imply: a 10x phone telephoto is
# ~8 degrees, the widest rectilinear phone ultra-wide ~120 degrees; outside, the tag is wrong.
PLAUSIBLE_FOV_DEG = (5.0, 150.0)
# Pillow formats whose EXIF is read (in the file header): JPEG (MPO: multi-picture JPEG), HEIF, TIFF, WebP
EXIF_FORMATS = ("JPEG", "MPO", "HEIF", "TIFF", "WEBP")
# Orientations 5..8 swap width and height (the stored image is turned by 90 degrees).
SWAPS_AXES = (5, 6, 7, 8)

_heif_registered = False


def _register_heif() -> None:
    """Let Pillow open HEIC/HEIF files (once); InputError when pillow-heif is missing."""
    global _heif_registered
    if _heif_registered:
        return
    try:
        import pillow_heif
    except ImportError as e:
        raise InputError("reading HEIC/HEIF images needs pillow-heif: pip install pillow-heif") from e
    pillow_heif.register_heif_opener()
    _heif_registered = True


def is_heif(path: str | os.PathLike) -> bool:
    return Path(path).suffix.lower() in HEIF_EXTENSIONS


@dataclass
class ImageMeta:
    """Header facts of one image file.

    Attributes:
        stored_size: ``(W, H)`` of the pixels as stored.
        orientation: EXIF orientation 1..8 (1 when absent or already applied by the decoder).
        focal_35mm: ``FocalLengthIn35mmFilm`` in mm, or ``None``.
        focal_mm: ``FocalLength`` in mm, or ``None``.
        focal_plane_px_per_mm: sensor pixels per mm along the stored x axis, or ``None``.
    """

    stored_size: tuple[int, int]
    orientation: int = 1
    focal_35mm: float | None = None
    focal_mm: float | None = None
    focal_plane_px_per_mm: float | None = None

    @property
    def size(self) -> tuple[int, int]:
        """``(W, H)`` of the upright image."""
        w, h = self.stored_size
        return (h, w) if self.orientation in SWAPS_AXES else (w, h)


def _positive(v) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return f if math.isfinite(f) and f > 0 else None


@contextlib.contextmanager
def _pil_image(path: Path) -> Iterator:
    """Pillow's image of ``path`` (the HEIF opener registered for HEIC/HEIF files); an unreadable
    or corrupt file, when opened or read inside the block, is an :class:`InputError`."""
    from PIL import Image, UnidentifiedImageError

    if is_heif(path):
        _register_heif()
    try:
        with Image.open(path) as im:
            yield im
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise InputError(f"cannot read image {path}: not an image or corrupt ({e.__class__.__name__})") from e


def read_meta(path: str | os.PathLike) -> ImageMeta:
    """Size, orientation and focal-length tags of an image file (header only, no pixel decoding).

    Raises:
        InputError: not a readable image.
    """
    path = Path(path)
    with _pil_image(path) as im:
        size = im.size
        # Pillow's PNG reader decodes the whole image to look for an eXIf chunk: formats that
        # carry EXIF in their header only (PNG frames of datasets are read at full speed)
        exif = im.getexif() if im.format in EXIF_FORMATS else None
        sub = exif.get_ifd(EXIF_IFD_TAG) if exif else {}
    orientation = exif.get(ORIENTATION_TAG, 1) if exif else 1
    try:
        orientation = int(orientation)
    except (TypeError, ValueError):
        orientation = 1
    if orientation not in range(1, 9):
        orientation = 1  # out-of-range values are invalid (Exif: 1..8); treat as upright
    res = _positive(sub.get(FOCAL_PLANE_X_RES_TAG))
    unit = FOCAL_PLANE_UNIT_MM.get(int(sub.get(FOCAL_PLANE_UNIT_TAG, 2) or 2))
    return ImageMeta(stored_size=(int(size[0]), int(size[1])), orientation=orientation,
                     focal_35mm=_positive(sub.get(FOCAL_35MM_TAG)), focal_mm=_positive(sub.get(FOCAL_LENGTH_TAG)),
                     focal_plane_px_per_mm=None if res is None or unit is None else res / unit)


def apply_orientation(image: np.ndarray, orientation: int) -> np.ndarray:
    """Turn stored pixels ``(H, W[, C])`` upright for EXIF ``orientation`` 1..8.

    The tag names where the stored image's row 0 / column 0 belong: 2 mirrored left-right, 3 turned
    180 degrees, 4 mirrored top-bottom, 5 transposed, 6 to be turned 90 degrees clockwise, 7
    transversed, 8 to be turned 90 degrees counter-clockwise (Pillow's ``exif_transpose`` table).
    """
    a = image
    if orientation == 2:
        a = a[:, ::-1]
    elif orientation == 3:
        a = a[::-1, ::-1]
    elif orientation == 4:
        a = a[::-1]
    elif orientation == 5:
        a = a.swapaxes(0, 1)
    elif orientation == 6:
        a = a[::-1].swapaxes(0, 1)
    elif orientation == 7:
        a = a[::-1, ::-1].swapaxes(0, 1)
    elif orientation == 8:
        a = a[:, ::-1].swapaxes(0, 1)
    return np.ascontiguousarray(a)


def read_upright(path: str | os.PathLike, meta: ImageMeta | None = None) -> np.ndarray:
    """The upright pixels of an image file: ``(H, W[, C])`` as OpenCV reads them (BGR, any depth).

    JPEG, PNG, ... are decoded by OpenCV with ``IMREAD_UNCHANGED`` (which ignores the orientation)
    and turned by :func:`apply_orientation`; HEIC/HEIF by libheif (upright already), as 8-bit BGR.

    Raises:
        InputError: not a readable image.
    """
    import cv2

    path = Path(path)
    if is_heif(path):
        with _pil_image(path) as im:
            rgb = np.asarray(im.convert("RGB"))
        return np.ascontiguousarray(rgb[..., ::-1])
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot read image {path}: not an image or corrupt")
    meta = meta or read_meta(path)
    return apply_orientation(img, meta.orientation)


def exif_focal_px(meta: ImageMeta) -> tuple[float, str] | None:
    """Focal length in pixels of the upright image from the EXIF tags (module docstring), and a
    line saying where it came from; ``None`` when the tags are missing or implausible."""
    w, h = meta.size
    long_side = max(w, h)
    f, why = None, ""
    if meta.focal_35mm is not None:
        f = meta.focal_35mm / FILM_35MM_LONG_SIDE_MM * long_side
        why = f"EXIF 35 mm focal {meta.focal_35mm:g} mm"
    elif meta.focal_mm is not None and meta.focal_plane_px_per_mm is not None:
        f = meta.focal_mm * meta.focal_plane_px_per_mm
        why = f"EXIF focal {meta.focal_mm:g} mm at {meta.focal_plane_px_per_mm:g} px/mm"
    if f is None:
        return None
    fov = math.degrees(2.0 * math.atan(long_side / 2.0 / f))
    if not PLAUSIBLE_FOV_DEG[0] <= fov <= PLAUSIBLE_FOV_DEG[1]:
        return None
    return f, f"{why} -> fx {f:.0f} px"
