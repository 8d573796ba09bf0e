"""Flow colour coding against the Middlebury definition (Baker et al. 2011), inverse-depth colour map."""
from __future__ import annotations

import matplotlib
import numpy as np
import pytest

from stvo.errors import InputError
from viewers.flow_render import colorwheel_image, flow_to_color, inverse_depth_to_color, make_colorwheel


def _uniform(du, dv, h=4, w=5):
    return np.broadcast_to(np.array([du, dv], np.float64), (h, w, 2)).copy()


def test_colorwheel_has_the_55_middlebury_hues():
    wheel = make_colorwheel()
    assert wheel.shape == (55, 3)
    # segment starts: red, yellow, green, cyan, blue, magenta (RY=15, YG=6, GC=4, CB=11, BM=13, MR=6)
    starts = {0: (255, 0, 0), 15: (255, 255, 0), 21: (0, 255, 0), 25: (0, 255, 255), 36: (0, 0, 255), 49: (255, 0, 255)}
    for k, rgb in starts.items():
        np.testing.assert_array_equal(wheel[k], rgb)
    # integer ramps as in colorcode.cpp: 255 * i / n with integer division
    assert wheel[7, 1] == 255 * 7 // 15 and wheel[17, 0] == 255 - 255 * 2 // 6 and wheel[54, 2] == 255 - 255 * 5 // 6


@pytest.mark.parametrize("flow, expected", [
    # full magnitude (normalised by its own maximum); values derived by hand from colorcode.cpp
    ((1.0, 0.0), (255, 0, 0)),  # right: a = atan2(-0, -1)/pi = -1 -> k = 0, red
    ((0.0, 1.0), (255, 229, 0)),  # down: a = -1/2 -> fk = 13.5, g = (221 + 238) / 2
    ((-1.0, 0.0), (0, 209, 255)),  # left: a = 0 -> fk = 27 (CB i = 2), g = 255 - 46
    ((0.0, -1.0), (88, 0, 255)),  # up: a = 1/2 -> fk = 40.5 (BM i = 4.5), r = (78 + 98) / 2
])
def test_direction_gives_the_conventional_hue(flow, expected):
    img = flow_to_color(_uniform(*flow) * 7.3)  # any magnitude: normalised to 1
    assert img.dtype == np.uint8 and img.shape == (4, 5, 3)
    assert np.all(img == np.array(expected, np.uint8))


def test_magnitude_sets_saturation_and_normalisation():
    # right-pointing flows of magnitude 0, 1, 2, 4 normalised by the maximum (4)
    flow = np.zeros((1, 4, 2))
    flow[0, :, 0] = [0.0, 1.0, 2.0, 4.0]
    img = flow_to_color(flow)
    np.testing.assert_array_equal(img[0, 0], (255, 255, 255))  # zero flow is white
    # col = 1 - r (1 - red): (1, 1 - r, 1 - r)
    for k, r in [(1, 0.25), (2, 0.5), (3, 1.0)]:
        np.testing.assert_array_equal(img[0, k], (255, int(255 * (1 - r)), int(255 * (1 - r))))
    # a fixed radius: flows beyond it are darkened wheel colours
    fixed = flow_to_color(flow, max_flow=2.0)
    np.testing.assert_array_equal(fixed[0, 2], (255, 0, 0))
    np.testing.assert_array_equal(fixed[0, 3], (int(255 * 0.75), 0, 0))
    # scaling the whole field does not change the image
    np.testing.assert_array_equal(flow_to_color(flow * 3.1), img)


def test_unknown_flow_is_black_and_all_zero_is_white():
    flow = _uniform(1.0, 1.0)
    flow[0, 0] = np.nan
    flow[0, 1, 0] = 1e10  # Middlebury UNKNOWN_FLOW
    img = flow_to_color(flow)
    assert np.all(img[0, :2] == 0) and np.all(img[1:] == img[1, 0])
    assert np.all(flow_to_color(np.zeros((3, 3, 2))) == 255)
    with pytest.raises(InputError, match="shape"):
        flow_to_color(np.zeros((3, 3)))
    with pytest.raises(InputError, match="max_flow"):
        flow_to_color(flow, max_flow=0.0)


def test_hue_turns_continuously_around_the_wheel():
    img = colorwheel_image(101).astype(int)
    c = 50
    assert np.all(img[c, c] == 255)  # centre: zero flow
    np.testing.assert_array_equal(img[c, 100], (255, 0, 0))  # right edge of the disc: red
    ang = np.linspace(0, 2 * np.pi, 361)
    ring = img[np.rint(c + 45 * np.sin(ang)).astype(int), np.rint(c + 45 * np.cos(ang)).astype(int)]
    step = np.abs(np.diff(ring, axis=0)).max(1)
    # smooth except at the wheel's seam (flow to the right: between its last and first hue,
    # (255, 0, 43) -> (255, 0, 0) in colorcode.cpp)
    assert step[:-1].max() <= 20 and step[-1] <= 50


def test_inverse_depth_colour_map_follows_the_colormap():
    disp = np.tile(np.linspace(0.1, 1.0, 50), (3, 1))
    disp[0, 0] = 0.0  # invalid
    disp[0, 1] = np.nan
    img = inverse_depth_to_color(disp, vmin=0.1, vmax=1.0, cmap="viridis")
    cm = matplotlib.colormaps["viridis"]
    exp = np.round(255 * cm((disp[2] - 0.1) / 0.9)[:, :3]).astype(np.uint8)
    np.testing.assert_array_equal(img[2], exp)
    assert np.all(img[0, :2] == 0)
    # default: robust percentile range -> the 2nd..98th percentiles span the full map
    auto = inverse_depth_to_color(disp)
    lo, hi = np.percentile(disp[np.isfinite(disp) & (disp > 0)], [2, 98])
    turbo = matplotlib.colormaps["turbo"]
    np.testing.assert_array_equal(auto[2, -1], np.round(255 * np.array(turbo(1.0)[:3])).astype(np.uint8))
    np.testing.assert_array_equal(auto[1, 25], np.round(255 * np.array(turbo((disp[1, 25] - lo) / (hi - lo))[:3])).astype(np.uint8))
    with pytest.raises(InputError):
        inverse_depth_to_color(np.zeros((2, 2, 2)))
    with pytest.raises(InputError, match="colour map"):
        inverse_depth_to_color(disp, cmap="nope")
