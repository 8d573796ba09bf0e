"""Device selection: never hard-code "cuda"."""
from __future__ import annotations

import torch

from stvo.errors import InputError


def pick_device(requested: str | None = None) -> torch.device:
    """The torch device to run on.

    Args:
        requested: ``None`` or ``"auto"`` (CUDA when available, else CPU), ``"cpu"``, ``"cuda"``
            or ``"cuda:N"``.
    Raises:
        InputError: CUDA was asked for but is not available.
    """
    if requested in (None, "", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(requested)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device '{requested}' was requested but CUDA is not available; use --device cpu")
    return dev
