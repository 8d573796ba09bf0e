"""The automatic working size (``--resize auto``): a pixel budget, aspect ratio kept, sides multiples
of 8, never upscaled, exact intrinsics, and a run.json record that reads back to the same frames."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from stvo.data.preprocess import (DROID_PIXEL_BUDGET, AutoResize, PreprocessConfig, Preprocessor, describe_resize,
                                  parse_resize, scale_intrinsics)

K0 = np.array([1500.0, 1500.0, 959.5, 539.5])


@pytest.mark.parametrize("size", [(1920, 1080), (1080, 1920), (3840, 2160), (1226, 370), (4032, 3024)])
def test_auto_size_is_under_the_budget_keeps_the_aspect_and_is_a_multiple_of_8(size):
    w, h = AutoResize().size_for(size)
    assert w % 8 == 0 and h % 8 == 0
    assert w * h <= DROID_PIXEL_BUDGET
    # the largest such size: one more step of 8 on the shorter side's scale would exceed the budget
    f = np.sqrt(DROID_PIXEL_BUDGET / (size[0] * size[1]))
    assert size[0] * f - 8 < w <= size[0] * f and size[1] * f - 8 < h <= size[1] * f
    assert abs(w / h - size[0] / size[1]) / (size[0] / size[1]) < 8 / min(w, h)  # aspect kept to one step
    assert (w > h) == (size[0] > size[1])  # portrait stays portrait


def test_auto_size_never_upscales_and_4_3_meets_droids_size():
    assert AutoResize().size_for((640, 480)) == (512, 384)  # 4:3 at the budget: DROID's 512x384 exactly
    assert AutoResize().size_for((512, 384)) is None  # at the budget: kept
    assert AutoResize().size_for((320, 240)) is None  # under it: kept, not upscaled
    pre = Preprocessor((322, 241), K0 / 4, None, PreprocessConfig(resize=AutoResize()))
    assert pre.resized_size == (322, 241) and pre.out_size == (320, 240)  # cropped as native frames are


def test_auto_resize_intrinsics_follow_each_sides_scale():
    """A 1080x1920 portrait frame: the projection of 3D points in the auto-sized image is where the
    scaled intrinsics put them (blob centroids, sub-pixel)."""
    K = np.array([1500.0, 1500.0, 539.5, 959.5])  # portrait phone camera, principal point centred
    pre = Preprocessor((1080, 1920), K, None, PreprocessConfig(resize=AutoResize()))
    W, H = pre.out_size
    assert (W, H) == pre.resized_size and H > W
    assert np.allclose(pre.intrinsics, scale_intrinsics(K, W / 1080, H / 1920))
    x, y = np.meshgrid(np.arange(1080), np.arange(1920))
    for X in ([0.2, -0.3, 2.0], [-0.1, 0.5, 3.0]):
        u0, v0 = K[0] * X[0] / X[2] + K[2], K[1] * X[1] / X[2] + K[3]
        img = (255 * np.exp(-((x - u0) ** 2 + (y - v0) ** 2) / (2 * 12.0**2))).astype(np.float32)
        out = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA).astype(np.float64)
        yy, xx = np.mgrid[0:H, 0:W]
        cu, cv = (out * xx).sum() / out.sum(), (out * yy).sum() / out.sum()
        k = pre.intrinsics
        assert abs(cu - (k[0] * X[0] / X[2] + k[2])) < 0.02 and abs(cv - (k[1] * X[1] / X[2] + k[3])) < 0.02


def test_run_json_spelling_reads_back_to_the_same_frames():
    auto = parse_resize("auto")
    assert isinstance(auto, AutoResize) and auto.budget == DROID_PIXEL_BUDGET
    big = Preprocessor((1920, 1080), K0, None, PreprocessConfig(resize=auto))
    text = describe_resize(auto, (1920, 1080), big.out_size)
    assert text == f"auto -> {big.out_size[0]}x{big.out_size[1]}"
    again = Preprocessor((1920, 1080), K0, None, PreprocessConfig(resize=parse_resize(text)))
    assert again.out_size == big.out_size and np.allclose(again.intrinsics, big.intrinsics)
    small = Preprocessor((322, 241), K0, None, PreprocessConfig(resize=auto))
    text = describe_resize(auto, (322, 241), small.out_size)
    assert text == "auto -> native 320x240" and parse_resize(text) is None  # cropped, not resized
    assert parse_resize("native") is None and describe_resize(None, (8, 8), (8, 8)) == "native"


def test_auto_size_is_the_size_droids_pixel_distances_were_set_for():
    """The VO scales its flow distances by sqrt(H W / thresh_ref_pixels) of the working size it is
    given (VOConfig.for_image_size, called with the frames' size): at the auto size of any input
    they are DROID's values to within the multiple-of-8 rounding, whatever the input resolution."""
    from stvo.vo.config import load_preset

    cfg = load_preset("default", ["thresh_ref_pixels=196608"])
    for native in ((1920, 1080), (1080, 1920), (3840, 2160), (4032, 3024)):
        w, h = AutoResize().size_for(native)
        scaled = cfg.for_image_size(h, w)
        for name in ("filter_thresh", "keyframe_thresh", "frontend_thresh"):
            assert getattr(scaled, name) == pytest.approx(getattr(cfg, name), rel=0.03)
    native = cfg.for_image_size(1080, 1920)  # the same input at its native size: 3.25 times the distances
    assert native.filter_thresh == pytest.approx(cfg.filter_thresh * (1920 * 1080 / 196608) ** 0.5)
