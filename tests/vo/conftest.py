"""Fixtures of the VO tests: synthetic sequences rendered once per session, VO runner, metrics."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stvo.data.frame import Frame
from stvo.data.synthetic import SynthConfig, render_sequence

_CACHE: dict = {}


def synthetic(trajectory: str, frames: int = 120, height: int = 240, width: int = 320, seed: int = 0):
    """The generator's room sequence (cached for the session)."""
    key = (trajectory, frames, height, width, seed)
    if key not in _CACHE:
        _CACHE[key] = render_sequence(SynthConfig(scene="room", trajectory=trajectory, frames=frames, height=height,
                                                  width=width, seed=seed))
    return _CACHE[key]


def run_vo(images, timestamps, K, matcher=None, config=None, **overrides):
    """Run the VO over frames; returns the :class:`VOResult`.

    Without ``config``: the ``default`` preset with the track refinement off (these tests measure
    the frontend on the generator's frames; the refinement has its own tests in
    test_track_refine.py and runs on the real sequences in test_vo_real_data.py)."""
    from stvo.vo.config import preset
    from stvo.vo.matchers.dis import DISMatcher
    from stvo.vo.dense.odometry import VisualOdometry

    cfg = config or preset("default", **{"refine__enabled": False, **overrides})
    vo = VisualOdometry(cfg, matcher or DISMatcher(cfg.dis), "cpu", intrinsics=K)
    for k, (t, im) in enumerate(zip(timestamps, images)):
        vo.track(Frame(float(t), im, np.asarray(K, dtype=np.float64), index=k, source_index=k))
    return vo.finish()


def path_length(T_wc: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(T_wc[:, :3, 3], axis=0), axis=1).sum())


def rotation_path_deg(T_wc: np.ndarray) -> float:
    """Sum of the per-frame rotation angles (degrees)."""
    R = T_wc[:, :3, :3]
    rel = np.einsum("nji,njk->nik", R[:-1], R[1:])
    return float(np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))).sum())


def rotation_error_deg(est: np.ndarray, gt: np.ndarray) -> float:
    """RMS angle (degrees) between estimated and true orientations relative to the first frame."""
    Re = np.einsum("ji,njk->nik", est[0, :3, :3], est[:, :3, :3])
    Rg = np.einsum("ji,njk->nik", gt[0, :3, :3], gt[:, :3, :3])
    d = np.einsum("nji,njk->nik", Rg, Re)
    ang = np.degrees(np.arccos(np.clip((np.trace(d, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return float(np.sqrt((ang ** 2).mean()))


@pytest.fixture(autouse=True)
def _deterministic():
    torch.manual_seed(0)
    yield
