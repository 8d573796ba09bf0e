"""``--depth-prior dav2 --depth-weights PATH`` options shared by ``run``, ``fuse`` and ``all``.

Depth Anything V2 needs the user's copy of the official weights file (nothing is downloaded): the
Small model ``depth_anything_v2_vits.pth`` (Apache-2.0) from the Depth Anything V2 release; Base
and Large (``..._vitb.pth``, ``..._vitl.pth``) are CC-BY-NC-4.0.
"""
from __future__ import annotations

import argparse

from stvo.errors import InputError
from stvo_map.fusion.depth_prior import depth_prior_info  # noqa: F401  (re-exported for the commands)

DEPTH_PRIORS = ("none", "dav2")
# Default network input (shorter side) per device: the official 518 on CUDA; on CPU 392, which
# costs about half of 518 per image (scripts/bench_dav2.py) and still gives 28 patches on the
# shorter side.
CUDA_INPUT_SIZE = 518
CPU_INPUT_SIZE = 392


def add_depth_prior_args(p: argparse.ArgumentParser, use: str, description: str | None = None) -> list[argparse.Action]:
    """Add the Depth Anything V2 options; ``use`` says what the depth is for (help text), ``description``
    (the group's) where one command uses it for more. Returns their actions."""
    from stvo.net.depth_anything import ENCODERS, WEIGHTS_FILES, WEIGHTS_SOURCE

    g = p.add_argument_group("monocular depth (Depth Anything V2)", description)
    return [
        g.add_argument("--depth-prior", choices=DEPTH_PRIORS, default="none",
                       help=f"monocular depth model: dav2 = Depth Anything V2, {use} (default none)"),
        g.add_argument("--depth-weights", metavar="PATH",
                       help=f"Depth Anything V2 checkpoint, e.g. {WEIGHTS_FILES['vits']} from {WEIGHTS_SOURCE} "
                            "(not downloaded: pass your copy)"),
        g.add_argument("--depth-encoder", choices=ENCODERS, default="vits",
                       help="model size of --depth-weights: vits (Small, default, the paper's), vitb, vitl"),
        g.add_argument("--depth-input-size", type=int, default=None, metavar="N",
                       help=f"network input's shorter side, rounded to multiples of 14 (default {CUDA_INPUT_SIZE} on "
                            f"CUDA, {CPU_INPUT_SIZE} on CPU; smaller is faster)"),
    ]


def load_depth_prior(args: argparse.Namespace, device):
    """The :class:`~stvo.net.depth_anything.DepthAnything` model the options ask for, or None.

    Raises:
        InputError: ``--depth-prior dav2`` without ``--depth-weights`` (or the reverse), a bad
            weights file (see :func:`stvo.net.depth_anything.read_state_dict`), a bad input size.
    """
    from stvo.net.depth_anything import WEIGHTS_FILES, WEIGHTS_SOURCE, DepthAnything

    if args.depth_prior == "none":
        if args.depth_weights is not None:
            raise InputError("--depth-weights needs --depth-prior dav2")
        return None
    if args.depth_weights is None:
        raise InputError(f"--depth-prior dav2 needs --depth-weights PATH: the official "
                         f"{WEIGHTS_FILES[args.depth_encoder]} from {WEIGHTS_SOURCE}")
    size = args.depth_input_size
    if size is None:
        size = CUDA_INPUT_SIZE if device.type == "cuda" else CPU_INPUT_SIZE
    if size < 14:
        raise InputError(f"--depth-input-size must be at least 14, got {size}")
    return DepthAnything.from_checkpoint(args.depth_weights, encoder=args.depth_encoder, device=device,
                                         input_size=size)
