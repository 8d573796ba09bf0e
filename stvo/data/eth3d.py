"""ETH3D SLAM: ``rgb.txt``, ``depth.txt``, ``calibration.txt``, ``groundtruth.txt``.

The layout is TUM RGB-D's (same file lists, depth PNG / 5000 = metres, TUM-format ground truth,
see :mod:`stvo.data.tum`) plus ``calibration.txt``: one line ``fx fy cx cy`` of the (already
undistorted) RGB camera.
"""
from __future__ import annotations

from pathlib import Path

from stvo.data.calib import read_calib, resolve_camera
from stvo.data.tum import TumSource
from stvo.errors import InputError


class Eth3dSource(TumSource):
    """An ETH3D SLAM sequence (see :class:`~stvo.data.tum.TumSource` for the arguments)."""

    name = "eth3d"

    def _camera(self, path: Path, calib, intrinsics):
        cam = resolve_camera(calib, intrinsics)
        if cam is not None:
            return cam
        f = path / "calibration.txt"
        if not f.is_file():
            raise InputError(f"ETH3D sequence {path} has no calibration.txt")
        return read_calib(f)
