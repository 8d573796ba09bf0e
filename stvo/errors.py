"""Exceptions shared by the whole project.

:class:`InputError` is for problems with what the user gave us (missing or unreadable files, bad
calibration, too few frames, images of mixed sizes...). The CLI prints its message on one line,
without a traceback, and exits with :data:`EXIT_USAGE`.
"""

EXIT_USAGE = 2  # exit code for bad input (argparse uses 2 as well)
EXIT_INTERRUPTED = 130  # 128 + SIGINT, the shell convention


class STVOError(Exception):
    """Base class of the project's own errors."""


class InputError(STVOError):
    """Bad user input: the message says what is wrong and, where possible, how to fix it."""


class TrackingError(STVOError):
    """Tracking could not start or was lost for good (static camera, black frames, ...)."""
