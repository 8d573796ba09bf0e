"""Fixtures of the global-optimization tests: keyframes rendered by the synthetic generator's ray
caster along chosen poses (a circle that closes on itself), with the true depths, and a VO-like
drift put on the chain of relative poses."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from stvo.data.synthetic import SynthConfig, build
from stvo.vo.keyframe_set import KeyframeSet

_CACHE: dict = {}
REPO = Path(__file__).resolve().parents[2]
# DROID's thresholds are flows on the 1/8 grid chosen at 320 px wide; at 160 px the same motion is half
HALF_RES = ["--set", "filter_thresh=1.2", "--set", "keyframe_thresh=2.0", "--set", "frontend_thresh=8"]
SIZE = (240, 320)  # H, W: the largest of the test sizes; SIFT finds a few hundred keypoints on the generator's textures


def circle_poses(n: int, radius: float, centre: np.ndarray, turns: float = 1.0) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses on a horizontal circle, looking outward (y down, OpenCV)."""
    th = np.linspace(0.0, 2 * np.pi * turns, n, endpoint=False)
    T = np.tile(np.eye(4), (n, 1, 1))
    for k, a in enumerate(th):
        z = np.array([np.sin(a), 0.0, np.cos(a)])  # forward, outward
        y = np.array([0.0, 1.0, 0.0])
        x = np.cross(y, z)
        T[k, :3, :3] = np.stack([x, y, z], 1)
        T[k, :3, 3] = centre + radius * z
    return T


def render(T_wc: np.ndarray, seed: int = 0):
    """Images (n, H, W, 3) uint8 and z-depths (n, H, W) of the seed's room seen from ``T_wc``."""
    H, W = SIZE
    scene, renderer, _, _ = build(SynthConfig(height=H, width=W, seed=seed))
    imgs, deps = [], []
    for T in T_wc:
        c, d = renderer.cast(T, 0)
        imgs.append(np.clip(np.rint(c * 255.0), 0, 255).astype(np.uint8))
        deps.append(d)
    return np.stack(imgs), np.stack(deps), renderer.K.copy(), scene


def room_centre(seed: int = 0) -> np.ndarray:
    H, W = SIZE
    scene, _, _, _ = build(SynthConfig(height=H, width=W, seed=seed))
    return 0.5 * (scene.free_min + scene.free_max)


def keyframe_set(images, depths, K, T_wc, depth_scale=None) -> KeyframeSet:
    """A keyframe set with the given poses and the true depths times ``depth_scale`` (n,)."""
    n, H, W = depths.shape
    s = np.ones(n) if depth_scale is None else np.asarray(depth_scale, np.float64)
    disp = np.where(depths > 0, 1.0 / np.maximum(depths, 1e-6), 0.0) / s[:, None, None]
    return KeyframeSet(timestamps=np.arange(n, dtype=np.float64), frame_index=np.arange(n), T_wc=T_wc,
                       intrinsics=np.tile(K, (n, 1)), disps=disp[:, ::8, ::8].astype(np.float32),
                       disps_up=disp.astype(np.float32), confidence=(depths > 0).astype(np.float32),
                       images=images)


def drifted(T_wc: np.ndarray, yaw_per_step: float, log_scale_per_step: float):
    """A VO-like chain: every true relative pose with a small extra yaw and its translation scaled by
    a drifting factor; returns ``(T_wc (n, 4, 4), depth scale (n,))`` (keyframe k's depths are in the
    units of its step, as a monocular VO's are)."""
    n = len(T_wc)
    out = T_wc.copy()
    lam = np.exp(log_scale_per_step * np.arange(n))
    c, s = np.cos(yaw_per_step), np.sin(yaw_per_step)
    E = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    for k in range(n - 1):
        rel = np.linalg.inv(T_wc[k]) @ T_wc[k + 1]
        step = np.eye(4)
        step[:3, :3] = E @ rel[:3, :3]
        step[:3, 3] = lam[k] * rel[:3, 3]
        out[k + 1] = out[k] @ step
    return out, lam


def ate(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Sim(3)-aligned RMS position error (evo through stvo.eval)."""
    from stvo.eval.ate import ate as _ate

    t = np.arange(len(T_est), dtype=np.float64)
    return float(_ate(t, T_est, t, T_gt, align="sim3").rmse)


def run_cli(*args) -> subprocess.CompletedProcess:
    """``python -m stvo_map.cli ARGS`` in the repository, one thread, output captured."""
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "stvo_map.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, env=env, timeout=900)
