"""The ``stvo`` network matcher end to end (untrained weights: no accuracy bar, no NaN, every frame posed)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stvo.errors import InputError
from stvo.vo.config import STVOMatcherConfig, preset
from stvo.vo.matchers.stvo import STVOMatcher
from tests.vo.conftest import run_vo, synthetic

FRAMES = 10


def _untrained_config():
    # an untrained network predicts ~zero flow revisions: with DROID's motion filter nothing would
    # become a keyframe; accept every frame (filter 0) and never remove keyframes to exercise the
    # full frontend (init, sliding window, archiving, filler).
    return preset("default", filter_thresh=0.0, keyframe_thresh=0.0, warmup=6, frontend_window=8)


def _check(res, n):
    assert res.T_wc.shape == (n, 4, 4) and np.isfinite(res.T_wc).all()
    kf = res.keyframes
    for name in ("disps", "disps_up", "confidence"):
        assert np.isfinite(getattr(kf, name)).all(), name
    assert kf.disps_up.shape[1:] == (96, 128)


@pytest.mark.shared_data
def test_stvo_matcher_with_droid_reference_weights(shared_reference):
    seq = synthetic("handheld", frames=FRAMES, height=96, width=128)
    m = STVOMatcher(STVOMatcherConfig(weights=str(shared_reference / "droidnet_seed0_state_dict.pt")), "cpu")
    assert m.load_report is not None and m.weights_path.endswith("droidnet_seed0_state_dict.pt")
    res = run_vo(seq.images, seq.timestamps, seq.intrinsics, matcher=m, config=_untrained_config())
    _check(res, FRAMES)


def test_stvo_matcher_random_init_and_missing_weights(tmp_path):
    seq = synthetic("handheld", frames=10, height=96, width=128)
    m = STVOMatcher(STVOMatcherConfig(weights=str(tmp_path / "none.pth"), allow_random_init=True), "cpu")
    res = run_vo(seq.images, seq.timestamps, seq.intrinsics, matcher=m, config=_untrained_config())
    _check(res, 10)
    with pytest.raises(InputError, match="weights not found"):
        STVOMatcher(STVOMatcherConfig(weights=str(tmp_path / "none.pth")), "cpu")
