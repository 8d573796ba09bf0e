"""Similarity transforms as plain ``(..., 4, 4)`` numpy matrices ``[[s R, t], [0, 1]]``.

A similarity ``S`` maps a point ``x`` to ``s R x + t``; composition is the matrix product, the
inverse the matrix inverse. A rigid pose (``T_wc``, ``T_cw``) is the case ``s = 1``. The pose graph
(:mod:`stvo.globalopt.pose_graph`) converts to and from gtsam's ``Similarity3``, whose ``(R, t, s)``
acts as ``s (R x + t)``: :func:`to_gtsam` / :func:`from_gtsam`.
"""
from __future__ import annotations

import numpy as np


def make(R: np.ndarray, t: np.ndarray, s) -> np.ndarray:
    """``(..., 3, 3)`` rotations, ``(..., 3)`` translations, ``(...)`` scales -> ``(..., 4, 4)``."""
    R, t, s = np.asarray(R, np.float64), np.asarray(t, np.float64), np.asarray(s, np.float64)
    out = np.zeros(R.shape[:-2] + (4, 4))
    out[..., :3, :3] = s[..., None, None] * R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def scale(S: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` -> ``(...)`` the scale ``s`` (cube root of the determinant of ``s R``)."""
    return np.cbrt(np.linalg.det(np.asarray(S)[..., :3, :3]))


def rotation(S: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` -> ``(..., 3, 3)`` the rotation ``R``."""
    S = np.asarray(S)
    return S[..., :3, :3] / scale(S)[..., None, None]


def inverse(S: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` inverse similarity (exact, without a general matrix inverse)."""
    S = np.asarray(S, np.float64)
    s = scale(S)
    R = S[..., :3, :3] / s[..., None, None]
    Rt = np.swapaxes(R, -1, -2)
    return make(Rt, -np.einsum("...ij,...j->...i", Rt, S[..., :3, 3]) / s[..., None], 1.0 / s)


def angle_deg(R: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotation -> its angle in degrees."""
    c = (np.trace(np.asarray(R), axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def to_gtsam(S: np.ndarray):
    """One ``(4, 4)`` similarity -> ``gtsam.Similarity3`` (gtsam's ``(R, t / s, s)``)."""
    import gtsam

    s = float(scale(S))
    return gtsam.Similarity3(gtsam.Rot3(rotation(S)), np.asarray(S[:3, 3], np.float64) / s, s)


def from_gtsam(G) -> np.ndarray:
    """``gtsam.Similarity3`` -> ``(4, 4)`` ``[[s R, s t], [0, 1]]``."""
    s = float(G.scale())
    return make(G.rotation().matrix(), s * np.asarray(G.translation(), np.float64), s)
