"""Failure handling of the VO: static / black input, too few frames, NaN updates rolled back."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stvo.data.frame import Frame
from stvo.errors import InputError, TrackingError
from stvo.vo.config import preset
from stvo.vo.matchers.dis import DISMatcher
from stvo.vo.dense.odometry import VisualOdometry
from tests.vo.conftest import run_vo, synthetic

K = np.array([120.0, 120.0, 63.5, 47.5])


def test_static_camera_raises_tracking_error():
    seq = synthetic("handheld", frames=1, height=96, width=128)
    frames = [seq.images[0]] * 20
    with pytest.raises(TrackingError, match="could not start"):
        run_vo(frames, np.arange(20) / 30.0, seq.intrinsics)


def test_black_frames_raise_tracking_error():
    frames = [np.zeros((96, 128, 3), np.uint8)] * 12
    with pytest.raises(TrackingError, match="static or the images are blank"):
        run_vo(frames, np.arange(12) / 30.0, K)


def test_too_few_frames_is_an_input_error():
    seq = synthetic("handheld", frames=3, height=96, width=128)
    with pytest.raises(InputError, match="only 3 frames"):
        run_vo(seq.images, seq.timestamps, seq.intrinsics)


def test_bad_frames_and_intrinsics_are_input_errors():
    cfg = preset("default", refine__enabled=False)  # the frontend on synthetic frames (conftest.run_vo)
    with pytest.raises(InputError, match="intrinsics"):
        VisualOdometry(cfg, DISMatcher(cfg.dis), "cpu", intrinsics=[100.0, -1.0, 50.0, 40.0])
    vo = VisualOdometry(cfg, DISMatcher(cfg.dis), "cpu", intrinsics=K)
    with pytest.raises(InputError, match="multiples of 8"):
        vo.track(Frame(0.0, np.zeros((95, 128, 3), np.uint8), K))
    vo.track(Frame(0.0, np.zeros((96, 128, 3), np.uint8), K))
    with pytest.raises(InputError, match="earlier frames"):
        vo.track(Frame(0.1, np.zeros((104, 128, 3), np.uint8), K))
    with pytest.raises(InputError, match="earlier than"):
        vo.track(Frame(-1.0, np.zeros((96, 128, 3), np.uint8), K))


class _PoisonedDIS(DISMatcher):
    """Writes NaN into the window's inverse depth during the k-th frontend update of a keyframe."""

    def __init__(self, cfg, poison_update: int):
        super().__init__(cfg)
        self.calls = 0
        self.poison_update = poison_update
        self.poisoned = False

    def step(self, state, data, ii, jj, coords1, valid, *, disps=None, target_prev=None, temporal=True,
             slot_states=None):
        out = super().step(state, data, ii, jj, coords1, valid, disps=disps, target_prev=target_prev,
                           temporal=temporal, slot_states=slot_states)
        if temporal and disps is not None:
            self.calls += 1
            if self.calls == self.poison_update:
                disps[-1] = float("nan")  # an update that goes wrong
                self.poisoned = True
        return out


def test_nan_update_is_rolled_back_and_every_frame_posed():
    seq = synthetic("handheld")
    cfg = preset("default", refine__enabled=False)  # the frontend on synthetic frames (conftest.run_vo)
    images, ts = seq.images[::3], seq.timestamps[::3]  # 40 frames, three times the motion per frame
    m = _PoisonedDIS(cfg.dis, poison_update=3 * cfg.warmup_iters + 2)  # first keyframe update after init
    res = run_vo(images, ts, seq.intrinsics, matcher=m, config=cfg)
    assert m.poisoned
    assert res.stats["rejected_frames"] >= 1
    assert any("NaN" in w and "rolled back" in w for w in res.warnings)
    assert res.T_wc.shape == (len(images), 4, 4) and np.isfinite(res.T_wc).all()
    assert np.isfinite(res.keyframes.disps).all() and np.isfinite(res.keyframes.disps_up).all()
