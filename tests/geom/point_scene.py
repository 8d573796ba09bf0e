"""Synthetic point scene for the sparse-BA tests: a camera moving sideways and forward past random
points, and the exact projections of every point visible in each frame."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

K = np.array([300.0, 300.0, 160.0, 120.0])
W, H = 320, 240


def point_scene(n_frames: int, n_points: int, seed: int, rot_rate=(0.012, 0.004), step=(0.1, 0.05)):
    """Returns ``(T_wc (N, 4, 4), X (P, 3), views, rng)``; ``views[k] = (point ids, uv (M, 2), z (M,))``
    of frame ``k`` (noise-free), ``rng`` the generator after drawing the points.

    Frame ``k`` turns by ``rot_rate * k`` (rad about y, z) and sits at ``(step[0] k, 0.02 sin(k / 4),
    step[1] k)``."""
    rng = np.random.default_rng(seed)
    T_wc = np.repeat(np.eye(4)[None], n_frames, 0)
    for k in range(n_frames):
        T_wc[k, :3, :3] = Rotation.from_rotvec([0.0, rot_rate[0] * k, rot_rate[1] * k]).as_matrix()
        T_wc[k, :3, 3] = [step[0] * k, 0.02 * np.sin(k / 4), step[1] * k]
    T_cw = np.linalg.inv(T_wc)
    X = np.c_[rng.uniform(-3, 6, n_points), rng.uniform(-2, 2, n_points), rng.uniform(4, 12, n_points)]
    views = []
    for k in range(n_frames):
        Xc = X @ T_cw[k, :3, :3].T + T_cw[k, :3, 3]
        uv = K[:2] * Xc[:, :2] / Xc[:, 2:] + K[2:]
        ok = (Xc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        views.append((np.nonzero(ok)[0], uv[ok], Xc[ok, 2]))
    return T_wc, X, views, rng
