"""Silence OpenCV's and FFmpeg's own stderr chatter; imported first by :mod:`stvo.data`.

Opening a corrupt video makes FFmpeg print ``moov atom not found`` and OpenCV print
``[ WARN:0] ... cap.cpp`` straight to file descriptor 2, next to the one-line error the CLI
prints. The readers detect those failures themselves and raise :class:`stvo.errors.InputError`,
so the C-level messages are noise. ``setdefault`` keeps a value the user exported (e.g. to debug).

* ``OPENCV_FFMPEG_LOGLEVEL``: read by OpenCV's FFmpeg backend when it first initialises (first
  ``VideoCapture`` / ``VideoWriter`` with FFmpeg), so setting it before that is enough even when
  ``cv2`` was imported earlier. ``-8`` is ``AV_LOG_QUIET``.
* ``OPENCV_LOG_LEVEL``: OpenCV's own log level, read when the ``cv2`` native module loads; for
  the case ``cv2`` was already imported, the level is also set at run time below.
"""
from __future__ import annotations

import os

FFMPEG_LOG_QUIET = "-8"  # FFmpeg's AV_LOG_QUIET (libavutil/log.h)
OPENCV_LOG_LEVEL = "ERROR"  # drop OpenCV INFO/WARNING lines; real errors still surface as exceptions

os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", FFMPEG_LOG_QUIET)
os.environ.setdefault("OPENCV_LOG_LEVEL", OPENCV_LOG_LEVEL)

import cv2  # noqa: E402  (after the environment is set)


def _set_runtime_level() -> None:
    logging = getattr(getattr(cv2, "utils", None), "logging", None)
    if logging is None or not hasattr(logging, "setLogLevel"):
        return
    if os.environ.get("OPENCV_LOG_LEVEL", OPENCV_LOG_LEVEL).upper() == OPENCV_LOG_LEVEL:
        logging.setLogLevel(logging.LOG_LEVEL_ERROR)


_set_runtime_level()
