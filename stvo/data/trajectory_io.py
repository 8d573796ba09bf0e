"""Trajectory files: TUM, KITTI and EuRoC csv, camera-to-world poses ``T_wc (N, 4, 4)`` float64.

=========  ======================================================  ===========================
format     rows                                                    timestamps
=========  ======================================================  ===========================
TUM        ``t tx ty tz qx qy qz qw`` (space separated, ``#`` comments)  seconds
KITTI      12 numbers: the 3x4 matrix ``[R | t]`` row by row        none (frame order)
EuRoC csv  ``t_ns, px, py, pz, qw, qx, qy, qz[, ...]``              integer nanoseconds
=========  ======================================================  ===========================

Numbers are written with Python's shortest round-trip representation (``repr``), so reading a
written file gives back exactly the values written: timestamps, translations and KITTI matrices
bit for bit; TUM / EuRoC rotations go through one matrix -> quaternion conversion (accurate to a
few ulp, ~1e-16). EuRoC nanosecond stamps do not fit a float64 in seconds exactly
(ulp ~240 ns at 1.4e9 s), so :func:`read_euroc_csv` can return them as int64
(``return_ns=True``) and :func:`write_euroc_csv` writes integer arrays unchanged.

Malformed files raise :class:`stvo.errors.InputError` naming the file and line.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from stvo.data.poses import check_poses, matrix_to_quat, quat_to_matrix
from stvo.errors import InputError
from stvo.utils.atomic import write_text_atomic

TUM_HEADER = "# timestamp tx ty tz qx qy qz qw"
EUROC_HEADER = "#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"
NS_PER_S = 1_000_000_000


def _fmt(x: float) -> str:
    return repr(float(x))


def _read_rows(path: str | os.PathLike, min_cols: int, what: str, sep: str | None = None) -> list[list[float]]:
    """Parse numeric rows (comments ``#`` and blank lines skipped); at least ``min_cols`` numbers each."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} file not found: {path}")
    rows = []
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read {what} file {path}: {e}") from e
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()  # a comment, also after the numbers ("... qw  # IMG_0001.jpg")
        if not line or line.startswith("%"):
            continue
        parts = line.replace(",", " ").split() if sep is None else [p for p in line.split(sep)]
        try:
            vals = [float(p) for p in parts if p.strip() != ""]
        except ValueError:
            raise InputError(f"malformed {what} file {path}, line {lineno}: expected numbers, got {line[:80]!r}")
        if len(vals) < min_cols:
            raise InputError(
                f"malformed {what} file {path}, line {lineno}: expected {min_cols} numbers, got {len(vals)}"
            )
        rows.append(vals)
    return rows


# ----------------------------------------------------------------------------------------------
# TUM
# ----------------------------------------------------------------------------------------------
def write_tum(path: str | os.PathLike, timestamps: np.ndarray, T_wc: np.ndarray) -> None:
    """Write a TUM trajectory ``t tx ty tz qx qy qz qw`` (atomically).

    Args:
        path: output file.
        timestamps: ``(N,)`` seconds.
        T_wc: ``(N, 4, 4)`` camera-to-world poses.
    """
    T_wc = check_poses(T_wc)
    ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if len(ts) != len(T_wc):
        raise ValueError(f"{len(ts)} timestamps for {len(T_wc)} poses")
    t, q = matrix_to_quat(T_wc)
    lines = [TUM_HEADER]
    for i in range(len(ts)):
        lines.append(" ".join(_fmt(v) for v in (ts[i], *t[i], *q[i])))
    write_text_atomic(path, "\n".join(lines) + "\n")


def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory.

    Returns:
        ``timestamps (N,)`` float64 seconds, ``T_wc (N, 4, 4)`` float64.
    """
    rows = _read_rows(path, 8, "TUM trajectory")
    a = np.array([r[:8] for r in rows], dtype=np.float64).reshape(-1, 8)
    return a[:, 0].copy(), quat_to_matrix(a[:, 1:4], a[:, 4:8])


# ----------------------------------------------------------------------------------------------
# KITTI
# ----------------------------------------------------------------------------------------------
def write_kitti(path: str | os.PathLike, T_wc: np.ndarray) -> None:
    """Write KITTI odometry poses: one row of 12 numbers (the 3x4 ``[R | t]``) per frame."""
    T_wc = check_poses(T_wc)
    lines = [" ".join(_fmt(v) for v in T[:3].reshape(-1)) for T in T_wc]
    write_text_atomic(path, "\n".join(lines) + ("\n" if lines else ""))


def read_kitti(path: str | os.PathLike) -> np.ndarray:
    """Read KITTI odometry poses (``poses/NN.txt``).

    Returns:
        ``T_wc (N, 4, 4)`` float64 (KITTI rows are camera-to-world of the left camera).
    """
    rows = _read_rows(path, 12, "KITTI poses")
    for i, r in enumerate(rows):
        if len(r) != 12:
            raise InputError(f"malformed KITTI poses file {path}: row {i + 1} has {len(r)} numbers, expected 12")
    a = np.array(rows, dtype=np.float64).reshape(-1, 3, 4)
    return check_poses(a)


# ----------------------------------------------------------------------------------------------
# EuRoC csv
# ----------------------------------------------------------------------------------------------
def write_euroc_csv(path: str | os.PathLike, timestamps: np.ndarray, T_wc: np.ndarray) -> None:
    """Write an EuRoC-style csv ``t_ns, px, py, pz, qw, qx, qy, qz``.

    Args:
        timestamps: ``(N,)`` float seconds (rounded to nanoseconds) or an integer array of nanoseconds.
        T_wc: ``(N, 4, 4)``.
    """
    T_wc = check_poses(T_wc)
    ts = np.asarray(timestamps).reshape(-1)
    if len(ts) != len(T_wc):
        raise ValueError(f"{len(ts)} timestamps for {len(T_wc)} poses")
    ns = ts.astype(np.int64) if np.issubdtype(ts.dtype, np.integer) else np.round(ts.astype(np.float64) * NS_PER_S).astype(np.int64)
    t, q = matrix_to_quat(T_wc)
    lines = [EUROC_HEADER]
    for i in range(len(ns)):
        vals = (*t[i], q[i, 3], q[i, 0], q[i, 1], q[i, 2])
        lines.append(str(int(ns[i])) + "," + ",".join(_fmt(v) for v in vals))
    write_text_atomic(path, "\n".join(lines) + "\n")


def read_euroc_csv(path: str | os.PathLike, return_ns: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Read an EuRoC ground-truth csv (``state_groundtruth_estimate0/data.csv`` or our writer's).

    Columns after the quaternion (velocities, biases) are ignored.

    Args:
        return_ns: give the timestamps as int64 nanoseconds instead of float64 seconds.
    Returns:
        ``timestamps (N,)``, ``T_wc (N, 4, 4)`` (the body/sensor pose the file describes).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"EuRoC csv file not found: {path}")
    ns_list, vals = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        try:
            if len(parts) < 8:
                raise ValueError
            ns_list.append(int(parts[0]))
            vals.append([float(p) for p in parts[1:8]])
        except ValueError:
            raise InputError(
                f"malformed EuRoC csv {path}, line {lineno}: expected 't_ns, px, py, pz, qw, qx, qy, qz', got {line[:80]!r}"
            )
    ns = np.array(ns_list, dtype=np.int64)
    a = np.array(vals, dtype=np.float64).reshape(-1, 7)
    T = quat_to_matrix(a[:, 0:3], a[:, [4, 5, 6, 3]])
    return (ns if return_ns else ns.astype(np.float64) / NS_PER_S), T


def read_trajectory(path: str | os.PathLike) -> tuple[np.ndarray | None, np.ndarray]:
    """Read a trajectory file of any of the three formats, chosen from its content.

    A ``.csv`` (or comma separated rows with an integer first column) is EuRoC, rows of 12
    numbers are KITTI (timestamps ``None``), rows of 8 are TUM.
    """
    path = Path(path)
    rows = _read_rows(path, 1, "trajectory")
    if not rows:
        raise InputError(f"trajectory file {path} has no poses")
    first = next(l for l in path.read_text().splitlines() if l.strip() and not l.lstrip().startswith("#"))
    if "," in first:
        return read_euroc_csv(path)
    n = len(rows[0])
    if n == 12:
        return None, read_kitti(path)
    if n == 8:
        return read_tum(path)
    raise InputError(f"cannot tell the format of trajectory file {path}: rows of {n} numbers "
                     "(TUM has 8, KITTI 12, EuRoC csv is comma separated)")
