"""Arguments shared by subcommands: value parsers (camera intrinsics, resize) with one-line errors,
and the option groups that several subcommands define (``run`` and ``all``: the VO options;
``run``, ``fuse`` and ``all``: ``--rerun``; ``fuse`` and ``all``: the exports)."""
from __future__ import annotations

import argparse
from typing import Callable

from stvo.errors import InputError
from stvo.data.preprocess import AUTO_RESIZE
from stvo.io.run_dir import ATE_JSON, CALIB_ESTIMATED_FILE, COLMAP_DIR, NERFSTUDIO_DIR, RUN_JSON, TRAJECTORY_VO_FILE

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


def parse_resize(text: str | None):
    """``--resize``: ``"WxH"`` -> ``(W, H)``, ``"N"`` -> pixel area, ``"auto"`` ->
    :class:`stvo.data.preprocess.AutoResize`; ``None`` and ``"native"`` -> ``None``.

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


# ----------------------------------------------------------------------------------------------
# Option groups shared by several subcommands (one definition: same flags, defaults and help).
CALIB_AUTO = "auto"  # --calib auto: self-calibration (stvo_map.calib.self_calib)
# --calib guess: keep the guessed camera (1.2 x the longer side) of an input with no calibration,
# instead of self-calibrating it (the default for such an input); the guess is a warning
CALIB_GUESS = "guess"


def calib_file_of(args) -> str | None:
    """``--calib FILE`` for a later stage (``colmap-check``), or None (``auto``, ``guess``, none: a
    run that self-calibrated records its camera in run.json ``inputs.intrinsics_arg``, which
    colmap-check reads)."""
    if args.calib == CALIB_GUESS:
        return None
    return args.calib if args.calib not in (None, CALIB_AUTO) else None

RERUN_NEEDS = "open with 'rerun FILE.rrd'; needs pip install 'stvo-map[viewer]'"
# fuse --colmap / --nerfstudio (all --exports colmap,nerfstudio): what each writes, and where
EXPORTS = {"colmap": ("a COLMAP model", COLMAP_DIR), "nerfstudio": ("a nerfstudio dataset", NERFSTUDIO_DIR)}


def add_input_arg(p: argparse.ArgumentParser) -> argparse.Action:
    """The ``INPUT`` positional of ``run`` and ``all``."""
    return p.add_argument("input", metavar="INPUT",
                          help="video file, image folder, or a TUM / EuRoC / KITTI / ETH3D / TartanAir sequence folder")


def add_vo_args(p: argparse.ArgumentParser) -> list[argparse.Action]:
    """The options of ``stvo-map run`` that ``stvo-map all`` passes on to it: camera, matcher,
    preset and overrides, frame selection, device, ground truth. Returns their actions, in the
    order :func:`forward_argv` rebuilds them."""
    from stvo.vo.config import PRESET_DIR, PRESET_NAMES

    cam = p.add_mutually_exclusive_group()
    return [
        cam.add_argument("--calib", metavar="FILE|auto|guess", help="calibration file 'fx fy cx cy [k1 k2 p1 p2 [k3]]' "
                         "(default: the dataset's, calib.txt next to a video / in an image folder, or the EXIF "
                         "focal length; with none of them the camera is self-calibrated as with 'auto' and, "
                         "when that cannot be trusted, guessed with a warning); 'auto': "
                         "estimate the camera with COLMAP self-calibration on tracked keyframes, checked "
                         f"and written to {CALIB_ESTIMATED_FILE} (exit 2 when it cannot be trusted); 'guess': "
                         "fx = fy = 1.2 x the longer side without self-calibrating (a warning)"),
        cam.add_argument("--intrinsics", metavar="fx,fy,cx,cy", help="pinhole intrinsics of the raw images"),
        p.add_argument("--calib-model", choices=["auto", "pinhole", "radial"], default="auto",
                       help="camera model of --calib auto: auto (default: pinhole, or radial when its distortion "
                            "term is significant; frames are then undistorted before the VO), pinhole (one focal "
                            "length) or radial (+ one radial distortion coefficient)"),
        p.add_argument("--matcher", choices=["auto", "dis", "stvo"], default="auto",
                       help="correspondence source (default auto: stvo with --weights, or when the project "
                            "checkpoint beat dis in its recorded evaluation; else dis)"),
        p.add_argument("--weights", metavar="PATH", help="STVO / DROID checkpoint for --matcher stvo"),
        p.add_argument("--frontend", choices=["preset", "dense", "sparse"], default="preset",
                       help="dense: DROID-VO's BA over the matcher's 1/8-resolution flow; sparse: KLT corner "
                            "tracks, PnP and point BA at full resolution (several times faster; no matcher; "
                            "docs/vo_sparse.md); default preset: the preset's choice (sparse in kitti and "
                            "sparse, dense in the others)"),
        p.add_argument("--preset", default="default", metavar="NAME|FILE",
                       help=f"VO parameters: a preset name ({', '.join(PRESET_NAMES)}: DROID-SLAM's published "
                            f"values, files in {PRESET_DIR}) or the path of your own YAML file; default: DROID demo"),
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override one VO parameter, e.g. --set warmup=12 --set dis.preset=fast (repeatable; "
                            "OmegaConf dotlist: unknown keys and badly typed values are errors)"),
        p.add_argument("--stride", type=int, default=1, metavar="N", help="use every N-th frame"),
        p.add_argument("--resize", metavar="auto|WxH|N|native", default=AUTO_RESIZE,
                       help="working size: auto (default) scales frames over DROID's 384x512 = 196,608 pixels "
                            "down to that budget, aspect ratio kept, sides multiples of 8, never up; WxH: that "
                            "size; N: a pixel area; native: the input's size (each then cropped to multiples of 8)"),
        p.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default)"),
        p.add_argument("--max-frames", type=int, metavar="N", help="process at most N frames (after --stride)"),
        p.add_argument("--order", choices=["name", "retrieval"], default="name",
                       help="order in which the frames are tracked: name (default: the input's order, image "
                            "folders by natural order of the file names); retrieval (image folders that are "
                            "unordered or have gaps: each image matched against its retrieved neighbours "
                            "(SIFT, VLAD, fundamental-matrix inliers) and the images chained so that each "
                            "overlaps the next; the verified pairs also join the global optimization; "
                            f"outputs keep the images' own names and times, {RUN_JSON} frame_order the order "
                            "used; docs/captures.md)"),
        p.add_argument("--gt", metavar="FILE", help=f"ground-truth trajectory (TUM, KITTI or EuRoC csv) for {ATE_JSON}"),
        p.add_argument("--no-global-opt", action="store_true",
                       help="leave out the global optimization after the VO (loop closure, relocalization across "
                            f"lost frames, Sim(3) pose graph, global BA; {TRAJECTORY_VO_FILE} keeps the VO's own "
                            "trajectory when it runs; docs/global_optimization.md)"),
    ]


def forward_argv(args: argparse.Namespace, actions: list[argparse.Action]) -> list[str]:
    """The command-line words that give another subcommand the values ``args`` holds for
    ``actions`` (options left at their default are left out: the other parser defaults them the same)."""
    argv: list[str] = []
    for a in actions:
        flag, value = a.option_strings[0], getattr(args, a.dest)
        if isinstance(a, argparse._AppendAction):
            for v in value or []:
                argv += [flag, str(v)]
        elif isinstance(a, argparse._StoreTrueAction):
            argv += [flag] if value else []
        elif value is not None and value != a.default:
            argv += [flag, str(value)]
    return argv


def add_rerun_arg(p: argparse.ArgumentParser, logged: str) -> argparse.Action:
    """``--rerun FILE.rrd``; ``logged`` says what the subcommand logs (help text)."""
    return p.add_argument("--rerun", metavar="FILE.rrd", default=None,
                          help=f"also log {logged} to a Rerun recording ({RERUN_NEEDS})")


def choice_list(choices, what: str, file_suffixes: bool = False) -> Callable[[str], list[str]]:
    """An argparse ``type``: ``"a,b"`` -> ``["a", "b"]``, each among ``choices`` (lower-cased;
    ``file_suffixes``: a leading dot is dropped, ``.ply`` = ``ply``); otherwise one line
    ``unknown <what>(s) ...; choose from ...``."""
    choices = tuple(choices)

    def parse(text: str) -> list[str]:
        items = [w.strip().lower() for w in text.split(",") if w.strip()]
        items = [w.lstrip(".") for w in items] if file_suffixes else items
        bad = [w for w in items if w not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"unknown {what}(s) {bad or text!r}; choose from {','.join(choices)}")
        return items

    return parse


# ``--exports colmap,nerfstudio`` (``stvo-map all``) -> the names, each a ``fuse --NAME``
parse_exports = choice_list(EXPORTS, "export")


def add_export_args(p: argparse.ArgumentParser, folder: str = "OUT") -> None:
    """``fuse --colmap`` / ``--nerfstudio``: also write the keyframes as a COLMAP model / nerfstudio dataset."""
    for name, (what, sub) in EXPORTS.items():
        p.add_argument(f"--{name}", action="store_true", help=f"also write {what} ({folder}/{sub})")
