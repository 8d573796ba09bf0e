"""``open_input``: recognise what a path is and open the matching reader.

Detection rules, tried in this order (the first that matches wins):

===========  ==================================================================================
format       the path is ...
===========  ==================================================================================
video        a file with a video extension (.mp4 .avi .mkv ...), or a folder holding exactly one
             video file (as ``stvo-map synth --video`` writes it)
kitti        a folder with ``image_0/`` or ``image_2/`` and ``times.txt`` (``sequences/NN``)
euroc        a folder with ``mav0/cam0/data/`` (or ``cam0/data/``; the path may be ``mav0``)
tartanair    a folder with ``image_left/``
eth3d        a folder with ``rgb.txt`` and ``calibration.txt``
tum          a folder with ``rgb.txt``
images       a folder with image files in it
===========  ==================================================================================
"""
from __future__ import annotations

import os
from pathlib import Path

from stvo.data.frame import FrameSource
from stvo.data.image_folder import IMAGE_EXTENSIONS
from stvo.data.preprocess import DEFAULT_CROP_MULTIPLE, PreprocessConfig
from stvo.data.video import VIDEO_EXTENSIONS
from stvo.errors import InputError

FORMATS = ("video", "kitti", "euroc", "tartanair", "eth3d", "tum", "images")
_FORMAT_HINTS = {
    "video": "video file (" + " ".join(VIDEO_EXTENSIONS[:3]) + " ...)",
    "kitti": "KITTI (image_0|image_2 + times.txt)",
    "euroc": "EuRoC (mav0/cam0/data)",
    "tartanair": "TartanAir (image_left/)",
    "eth3d": "ETH3D SLAM (rgb.txt + calibration.txt)",
    "tum": "TUM RGB-D (rgb.txt)",
    "images": "image folder (" + " ".join(IMAGE_EXTENSIONS[:3]) + " ...)",
}


def _videos_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_EXTENSIONS)


def detect_format(path: str | os.PathLike) -> str:
    """Name of the format of ``path`` (one of :data:`FORMATS`).

    Raises:
        InputError: the path does not exist, or matches none of the formats (the message lists them).
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"input not found: {p}")
    if p.is_file():
        if p.suffix.lower() in VIDEO_EXTENSIONS:
            return "video"
        raise InputError(f"cannot tell the input format of file {p}: tried {_FORMAT_HINTS['video']}; "
                         "pass a video file or a folder")
    if len(_videos_in(p)) == 1:
        return "video"
    if ((p / "image_0").is_dir() or (p / "image_2").is_dir()) and (p / "times.txt").is_file():
        return "kitti"
    if (p / "mav0" / "cam0" / "data").is_dir() or (p / "cam0" / "data").is_dir():
        return "euroc"
    if (p / "image_left").is_dir():
        return "tartanair"
    if (p / "rgb.txt").is_file() and (p / "calibration.txt").is_file():
        return "eth3d"
    if (p / "rgb.txt").is_file():
        return "tum"
    if any(c.is_file() and c.suffix.lower() in IMAGE_EXTENSIONS for c in p.iterdir()):
        return "images"
    tried = "; ".join(_FORMAT_HINTS[f] for f in FORMATS)
    raise InputError(f"cannot tell the input format of {p}: tried {tried}")


def open_input(
    path: str | os.PathLike,
    *,
    calib: str | os.PathLike | None = None,
    intrinsics=None,
    stride: int = 1,
    start: int = 0,
    end: int | None = None,
    resize: tuple[int, int] | int | None = None,
    crop_multiple: int = DEFAULT_CROP_MULTIPLE,
    undistort: bool = True,
    fmt: str | None = None,
    **reader_kwargs,
) -> FrameSource:
    """Open a video, image folder or dataset sequence as a :class:`~stvo.data.frame.FrameSource`.

    Args:
        path: video file or folder.
        calib: DROID calibration file ``fx fy cx cy [k1 k2 p1 p2 [k3]]`` (overrides the dataset's).
        intrinsics: the same numbers given directly (overrides ``calib``).
        stride, start, end: frame selection ``raw[start:end:stride]``.
        resize: ``None``, ``(W, H)`` or a target pixel area (see :mod:`stvo.data.preprocess`).
        crop_multiple: crop H, W to multiples of this (DROID: 8).
        undistort: undistort cameras with distortion coefficients.
        fmt: force a format (one of :data:`FORMATS`) instead of detecting it.
        **reader_kwargs: passed to the reader (e.g. ``camera=2`` for KITTI, ``fps=`` for image
            folders, ``depth=False`` to skip ground-truth depth).
    Returns:
        the reader.
    Raises:
        InputError: unknown format, missing or malformed files.

    Example:
        >>> src = open_input("datasets/kitti/sequences/07", resize=(616, 184))
        >>> for frame in src: ...
    """
    fmt = fmt or detect_format(path)
    if fmt not in FORMATS:
        raise InputError(f"unknown input format {fmt!r}; known: {', '.join(FORMATS)}")
    pre = PreprocessConfig(resize=resize, crop_multiple=crop_multiple, undistort=undistort)
    common = dict(calib=calib, intrinsics=intrinsics, start=start, end=end, stride=stride, preprocess=pre)
    p = Path(path)
    if fmt == "video":
        from stvo.data.video import VideoSource

        if p.is_dir():
            vids = _videos_in(p)
            if len(vids) != 1:
                raise InputError(f"expected one video file in {p}, found {len(vids)}")
            p = vids[0]
        return VideoSource(p, **common, **reader_kwargs)
    if fmt == "images":
        from stvo.data.image_folder import ImageFolderSource

        return ImageFolderSource(p, **common, **reader_kwargs)
    if fmt == "kitti":
        from stvo.data.kitti import KittiSource

        return KittiSource(p, **common, **reader_kwargs)
    if fmt == "euroc":
        from stvo.data.euroc import EurocSource

        return EurocSource(p, **common, **reader_kwargs)
    if fmt == "tartanair":
        from stvo.data.tartanair import TartanAirSource

        return TartanAirSource(p, **common, **reader_kwargs)
    if fmt == "eth3d":
        from stvo.data.eth3d import Eth3dSource

        return Eth3dSource(p, **common, **reader_kwargs)
    from stvo.data.tum import TumSource

    return TumSource(p, **common, **reader_kwargs)
