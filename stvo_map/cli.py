"""The ``stvo-map`` command line: one command with subcommands (``stvo-map SUBCOMMAND --help``).

Each subcommand lives in its own module ``stvo_map.commands.<name>`` exposing
``add_parser(subparsers)`` (registers the subparser and sets ``func``) and a ``run(args) -> int``.
Errors the user can fix (:class:`stvo.errors.InputError`) are printed as one line without a
traceback and exit with code 2; Ctrl-C exits with 130.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from stvo import __version__
from stvo.errors import EXIT_INTERRUPTED, EXIT_USAGE, STVOError

# subcommand modules under stvo_map/commands/, in the order --help lists them
COMMANDS = [
    "synth",
    "run",
    "fuse",
    "colmap_check",
    "render",
    "all",
    "demo",
    "train",
    "bench",
]


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; with ``only`` (a module name in :data:`COMMANDS`), just that subcommand.

    Building one subcommand imports only its module: ``stvo-map fuse ...`` does not pay for
    torch, and ``stvo-map run ...`` does not pay for Open3D's start-up.
    """
    parser = argparse.ArgumentParser(
        prog="stvo-map",
        description="Monocular video -> camera trajectory, keyframe depths, meshes and point clouds "
        "(STVO visual odometry, CPU or CUDA).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"stvo-map {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")
    for name in [only] if only else COMMANDS:
        importlib.import_module(f"stvo_map.commands.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    first = argv[0].replace("-", "_") if argv else None
    parser = build_parser(only=first if first in COMMANDS else None)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        return int(args.func(args) or 0)
    except STVOError as e:
        print(f"stvo-map {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as e:
        # unwritable output folder, disk full, permission denied...: the user's to fix
        where = f" ({e.filename})" if getattr(e, "filename", None) else ""
        print(f"stvo-map {args.command}: error: {e.strerror or e}{where}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"stvo-map {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
