"""Argument parsers shared by subcommands (camera intrinsics, resize), with one-line errors."""
from __future__ import annotations

from stvo.errors import InputError

MIN_RESIZE_PX = 32  # smallest working side: 4 cells of the network's 1/8 feature grid


def parse_intrinsics(text: str | None) -> list[float] | None:
    """``"fx,fy,cx,cy[,k1,k2,p1,p2[,k3]]"`` -> list of 4, 8 or 9 floats; ``None`` stays ``None``."""
    if text is None:
        return None
    try:
        vals = [float(v) for v in text.replace(" ", "").split(",")]
    except ValueError:
        raise InputError(f"--intrinsics: expected fx,fy,cx,cy numbers, got '{text}'") from None
    if len(vals) not in (4, 8, 9):
        raise InputError(f"--intrinsics: expected fx,fy,cx,cy (optionally k1,k2,p1,p2[,k3]), got {len(vals)} numbers")
    return vals


def parse_resize(text: str | None) -> tuple[int, int] | int | None:
    """``--resize``: ``"WxH"`` -> ``(W, H)``, ``"N"`` -> pixel area; ``None`` stays ``None``.

    Parsed by :func:`stvo.data.preprocess.parse_resize` (the one parser); this adds the size floor
    of a working image (:data:`MIN_RESIZE_PX` per side).
    """
    from stvo.data.preprocess import parse_resize as parse

    try:
        size = parse(text)
    except InputError as e:
        raise InputError(f"--resize: {e}") from None
    if isinstance(size, tuple) and min(size) < MIN_RESIZE_PX:
        raise InputError(f"--resize: {size[0]}x{size[1]} is too small (need at least {MIN_RESIZE_PX}x{MIN_RESIZE_PX})")
    if isinstance(size, int) and size < MIN_RESIZE_PX**2:
        raise InputError(f"--resize: an area of {size} pixels is too small (need at least {MIN_RESIZE_PX**2})")
    return size
