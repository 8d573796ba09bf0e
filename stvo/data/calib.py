"""DROID's calibration file: one line ``fx fy cx cy [k1 k2 p1 p2 [k3]]``.

Intrinsics are in pixels with OpenCV pixel centres; the optional coefficients are OpenCV's
radial-tangential (plumb-bob) distortion model, in the order ``cv2.undistort`` takes them.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.utils.atomic import write_text_atomic

CALIB_FORMAT = "fx fy cx cy [k1 k2 p1 p2 [k3]]"
VALID_COUNTS = (4, 8, 9)  # intrinsics only; + radtan k1 k2 p1 p2; + k3


def parse_intrinsics(values, what: str = "intrinsics") -> tuple[np.ndarray, np.ndarray]:
    """Split ``fx fy cx cy [k1 k2 p1 p2 [k3]]`` numbers into ``K (4,)`` and ``dist (0|4|5,)``.

    Raises:
        InputError: wrong count, non-finite values or non-positive focal lengths.
    """
    try:
        v = np.asarray([float(x) for x in values], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected numbers '{CALIB_FORMAT}', got {values!r}")
    if v.size not in VALID_COUNTS:
        raise InputError(f"{what}: expected 4, 8 or 9 numbers '{CALIB_FORMAT}', got {v.size}")
    if not np.all(np.isfinite(v)):
        raise InputError(f"{what}: values must be finite, got {v.tolist()}")
    if v[0] <= 0 or v[1] <= 0:
        raise InputError(f"{what}: focal lengths must be positive, got fx={v[0]} fy={v[1]}")
    return v[:4].copy(), v[4:].copy()


def read_calib(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a calibration file ``fx fy cx cy [k1 k2 p1 p2 [k3]]``.

    Blank lines and ``#`` comments are ignored; the numbers may span lines.

    Returns:
        ``K (4,)`` float64 ``fx fy cx cy`` and ``dist (0|4|5,)`` float64.
    Raises:
        InputError: missing file or malformed content (the message names the file and the format).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"calibration file not found: {path}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read calibration file {path}: {e}") from e
    tokens = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            tokens.extend(line.replace(",", " ").split())
    return parse_intrinsics(tokens, what=f"malformed calibration file {path}")


def write_calib(path: str | os.PathLike, intrinsics: np.ndarray, distortion: np.ndarray | None = None) -> None:
    """Write ``fx fy cx cy [dist...]`` on one line (atomically, full float precision)."""
    vals = list(np.asarray(intrinsics, dtype=np.float64).reshape(-1)[:4])
    if distortion is not None:
        vals += list(np.asarray(distortion, dtype=np.float64).reshape(-1))
    parse_intrinsics(vals, what="write_calib")
    write_text_atomic(path, " ".join(repr(float(v)) for v in vals) + "\n")


# Focal length guess when nothing is known: COLMAP's default prior, 1.2 * max(W, H) pixels
# (colmap/src/colmap/sensor/models.h: kDefaultFocalLengthFactor = 1.2).
DEFAULT_FOCAL_FACTOR = 1.2


def guess_intrinsics(size_wh: tuple[int, int]) -> np.ndarray:
    """A pinhole guess ``(f, f, (W - 1) / 2, (H - 1) / 2)`` with ``f = 1.2 max(W, H)`` (COLMAP's prior)."""
    w, h = size_wh
    f = DEFAULT_FOCAL_FACTOR * max(w, h)
    return np.array([f, f, (w - 1) / 2.0, (h - 1) / 2.0])


def guess_note(size_wh: tuple[int, int]) -> str:
    """The warning that goes with :func:`guess_intrinsics` (terminal and run.json)."""
    w, h = size_wh
    f = DEFAULT_FOCAL_FACTOR * max(w, h)
    return (f"intrinsics: no calibration and no EXIF focal length: guessed fx = fy = {DEFAULT_FOCAL_FACTOR} x "
            f"{max(w, h)} = {f:.0f} px, principal point at the centre; a wrong focal length bends the trajectory "
            "and the map: pass --calib auto, --calib FILE or --intrinsics fx,fy,cx,cy")


def resolve_camera(
    calib: str | os.PathLike | None,
    intrinsics,
    default: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Pick the camera: explicit ``intrinsics`` numbers, else a ``calib`` file, else ``default``.

    Args:
        calib: calibration file path (DROID format) or ``None``.
        intrinsics: ``fx fy cx cy [k1 k2 p1 p2 [k3]]`` numbers or ``None``.
        default: the dataset's own ``(K, dist)`` or ``None``.
    Returns:
        ``(K (4,), dist (k,))`` or ``None`` when nothing is known.
    """
    if intrinsics is not None:
        return parse_intrinsics(list(np.asarray(intrinsics, dtype=object).reshape(-1)), what="intrinsics")
    if calib is not None:
        return read_calib(calib)
    return default
