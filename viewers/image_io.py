"""PNG output of viewer images (RGB arrays in memory, written atomically)."""
from __future__ import annotations

import os

import numpy as np

from stvo.errors import InputError
from stvo.utils.atomic import atomic_path


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write an ``(H, W, 3)`` uint8 RGB image as PNG, atomically.

    Raises:
        InputError: not an ``(H, W, 3)`` uint8 array, or the file cannot be written.
    """
    import cv2

    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InputError(f"write_png: expected (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[..., ::-1])):
            raise InputError(f"cannot write {path}")
