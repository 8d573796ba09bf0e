"""Flow distances scaled to the input size (``VOConfig.thresh_ref_pixels``)."""
from __future__ import annotations

import numpy as np
import pytest

from stvo.data.frame import Frame
from stvo.errors import InputError
from stvo.vo.config import preset
from stvo.vo.matchers.dis import DISMatcher
from stvo.vo.dense.odometry import VisualOdometry
from tests.vo.conftest import synthetic

DROID_PIXELS = 384 * 512


def test_for_image_size_scales_the_three_distances_by_the_side_ratio():
    cfg = preset("default", thresh_ref_pixels=DROID_PIXELS)
    small = cfg.for_image_size(96, 128)  # a quarter of 384x512 along each side
    assert (small.filter_thresh, small.keyframe_thresh, small.frontend_thresh) == pytest.approx(
        (cfg.filter_thresh / 4, cfg.keyframe_thresh / 4, cfg.frontend_thresh / 4))
    assert cfg.for_image_size(384, 512).filter_thresh == pytest.approx(cfg.filter_thresh)
    assert cfg.filter_thresh == 2.4  # the original is unchanged
    off = preset("default")
    assert off.for_image_size(96, 128) is off  # 0: DROID's values at any size
    with pytest.raises(InputError, match="thresh_ref_pixels"):
        preset("default", thresh_ref_pixels=-1)


def _keyframes(cfg, seq, n):
    vo = VisualOdometry(cfg, DISMatcher(cfg.dis), "cpu", intrinsics=seq.intrinsics)
    for k in range(n):
        vo.track(Frame(float(seq.timestamps[k]), seq.images[k], np.asarray(seq.intrinsics, np.float64), index=k, source_index=k))
    return vo, int(vo.finish().is_keyframe.sum())


def test_scaled_thresholds_reach_the_motion_filter_and_keep_more_keyframes_at_small_size():
    seq = synthetic("forward", frames=40, height=96, width=128)
    vo_raw, n_raw = _keyframes(preset("default", min_init_keyframes=2), seq, 40)
    vo_sc, n_sc = _keyframes(preset("default", min_init_keyframes=2, thresh_ref_pixels=DROID_PIXELS), seq, 40)
    assert vo_sc.motion_filter.thresh == pytest.approx(0.6)
    assert vo_raw.motion_filter.thresh == pytest.approx(2.4)
    assert n_sc > n_raw
