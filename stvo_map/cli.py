"""The ``stvo-map`` command line: one command with subcommands (``stvo-map SUBCOMMAND --help``).

Each subcommand lives in its own module ``stvo_map.commands.<name>`` exposing
``add_parser(subparsers)`` (registers the subparser and sets ``func``) and a ``run(args) -> int``.
Errors the user can fix (:class:`stvo.errors.InputError`, an output that cannot be written: a full
disk, a file size limit, a read-only folder) are printed as one line without a traceback and exit
with code 2. Ctrl-C (SIGINT) and SIGTERM follow :mod:`stvo.utils.interrupt`, installed here before
anything heavy is imported: the first stops after the current unit of work, the command writes
what is complete (``"partial": true``) and exits with 130 (SIGINT) or 143 (SIGTERM); a second one
aborts at once. An unexpected error prints one line; its traceback goes to ``error.log`` in the
run / output folder (:data:`stvo.io.run_dir.ERROR_LOG`), exit code 1.
"""
from __future__ import annotations

import argparse
import errno
import importlib
import os
import signal
import sys
import tempfile
import traceback
from pathlib import Path

from stvo import __version__
from stvo.errors import EXIT_USAGE, STVOError
from stvo.io.run_dir import ERROR_LOG
from stvo.utils import interrupt

EXIT_INTERNAL = 1  # an unexpected error (a bug): one line, the traceback in the error log
# errors of writing an output: the user's to fix (free space, raise the limit, another folder)
WRITE_ERRNOS = {errno.ENOSPC: "no space left on the device", errno.EFBIG: "file too large (a file size limit)",
                errno.EDQUOT: "disk quota exceeded", errno.EROFS: "read-only file system",
                errno.EACCES: "permission denied", errno.EPERM: "operation not permitted"}

# subcommand modules under stvo_map/commands/, in the order --help lists them
COMMANDS = [
    "synth",
    "run",
    "global_opt",
    "fuse",
    "colmap_check",
    "render",
    "all",
    "demo",
    "train",
    "labels",
    "bench",
    "batch",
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


def _log_folder(args: argparse.Namespace) -> Path | None:
    """The folder of a command's error log: its run folder (``run`` / ``all`` / ``demo``: ``--out``;
    ``fuse`` / ``colmap-check`` / ``render``: ``RUN_DIR``), when it exists."""
    for name in ("run_dir", "out"):
        value = getattr(args, name, None)
        if value and os.path.isdir(value):
            return Path(value)
    return None


def write_error_log(args: argparse.Namespace, exc: BaseException) -> Path | None:
    """Write ``exc``'s traceback to ``error.log`` in the command's folder (else a temporary file);
    returns the path, None when nothing could be written."""
    from stvo.utils.atomic import write_text_atomic

    text = f"stvo-map {__version__}: {' '.join(sys.argv)}\n" + "".join(traceback.format_exception(exc))
    folder = _log_folder(args)
    for path in ([folder / ERROR_LOG] if folder is not None else []) + [
            Path(tempfile.gettempdir()) / f"stvo-map-{getattr(args, 'command', 'error')}-{os.getpid()}.log"]:
        try:
            write_text_atomic(path, text)
            return path
        except OSError:
            continue
    return None


def _os_error_line(e: OSError) -> str:
    what = WRITE_ERRNOS.get(e.errno) or e.strerror or str(e)
    where = f" ({e.filename})" if getattr(e, "filename", None) else ""
    return f"{what}{where}"


def main(argv: list[str] | None = None) -> int:
    argv_given = argv is not None  # main(argv) from Python (tests, demo) restores the handlers at the end
    argv = sys.argv[1:] if argv is None else list(argv)
    first = argv[0].replace("-", "_") if argv else None
    name = argv[0] if first in COMMANDS else None
    # before the heavy imports: a signal during start-up stops the command cleanly; a command that
    # runs others through main() (demo) keeps its own policy for them
    nested = interrupt.current().installed
    stop = interrupt.current() if nested else interrupt.install(f"stvo-map {name}" if name else "stvo-map")
    if hasattr(signal, "SIGXFSZ") and not nested:
        # a file size limit (ulimit -f) makes a write fail with EFBIG instead of killing the process
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        parser = build_parser(only=first if first in COMMANDS else None)
        args = parser.parse_args(argv)
    except interrupt.StopRequested as e:
        print(f"{stop.prog}: {e} before any output was complete", file=sys.stderr)
        return e.exit_code
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        stop.check()  # a signal while the command's modules were imported
        return int(args.func(args) or 0)  # a stopped command returns stop.exit_code itself
    except STVOError as e:
        print(f"stvo-map {args.command}: error: {e}", file=sys.stderr)
        # after a stop, an error that follows from it (too few frames to initialise): the stop's code
        return stop.exit_code if stop.requested else EXIT_USAGE
    except OSError as e:
        # unwritable output folder, disk full, file size limit, permission denied...: the user's to fix
        print(f"stvo-map {args.command}: error: {_os_error_line(e)}", file=sys.stderr)
        return EXIT_USAGE
    except interrupt.Aborted as e:
        print(f"stvo-map {args.command}: aborted", file=sys.stderr)
        return e.exit_code
    except interrupt.StopRequested as e:
        print(f"stvo-map {args.command}: {e} before any output was complete", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"stvo-map {args.command}: interrupted", file=sys.stderr)
        return stop.exit_code or interrupt.EXIT_SIGINT
    except Exception as e:  # noqa: BLE001 - a bug: one line here, the traceback in the log
        log = write_error_log(args, e)
        where = f" (traceback in {log})" if log is not None else ""
        print(f"stvo-map {args.command}: internal error: {type(e).__name__}: {e}{where}", file=sys.stderr)
        return EXIT_INTERNAL
    finally:
        if argv_given and not nested:
            interrupt.uninstall()
        elif not nested:  # the program itself: keep the handlers to the end, a late Ctrl-C is ignored
            stop.closing = True


if __name__ == "__main__":
    sys.exit(main())
