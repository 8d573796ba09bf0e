"""Atomic file output: write to a temporary file in the same folder, then ``os.replace``.

Readers never see a half-written file: either the old file (or none) or the complete new one.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def default_file_mode() -> int:
    """Mode a plain ``open(path, "w")`` would give: ``0o666`` less the umask.

    ``tempfile.mkstemp`` creates files with mode 0600 whatever the umask; outputs must be readable
    like any other file the user writes, so the temporary file gets this mode before the rename.
    """
    return 0o666 & ~_umask()


def default_dir_mode() -> int:
    """Mode ``os.mkdir`` would give: ``0o777`` less the umask (``mkdtemp`` uses 0700)."""
    return 0o777 & ~_umask()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it is renamed to ``path``.

    The temporary name keeps ``path``'s suffix (or ``suffix``), so libraries that pick the format
    from the extension (numpy, Open3D, trimesh, OpenCV) still work. On an exception the temporary
    file is removed and ``path`` is left untouched.

    Example:
        >>> with atomic_path("out/mesh.ply") as tmp:
        ...     o3d.io.write_triangle_mesh(str(tmp), mesh)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sfx = suffix if suffix is not None else "".join(path.suffixes[-1:])
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{sfx}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():
            os.chmod(tmp_path, default_file_mode())
        os.replace(tmp_path, path)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        if isinstance(e, OSError) and not e.filename:  # a full disk, a size limit: name the output
            e.filename = str(path)
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary folder next to ``path``; on success it replaces ``path`` as a whole.

    A reader sees the old folder (or none) until the new one is complete; on an exception the
    temporary folder is removed and ``path`` is left untouched. Files inside should be written
    normally (they are not visible under ``path`` until the swap).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, default_dir_mode())
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old.{os.getpid()}")
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, OSError) and not e.filename:
            e.filename = str(path)
        raise


def json_default(o):
    """``json.dumps(default=...)`` for numpy values: scalars (``np.bool_`` included) and arrays
    become Python values and lists; anything else (paths, enums) its ``str``. The project's one
    JSON encoder."""
    import numpy as np

    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def write_json_atomic(path: str | os.PathLike, obj, indent: int = 2) -> None:
    """Write ``obj`` as JSON (numpy values allowed, see :func:`json_default`) atomically, newline-terminated."""
    import json

    write_text_atomic(path, json.dumps(obj, indent=indent, default=json_default) + "\n")
