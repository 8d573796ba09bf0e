"""Monocular depth prior: robust scale / shift fit and the fill of low-confidence pixels."""
from __future__ import annotations

import numpy as np
import pytest

from stvo.errors import InputError
from stvo_map.depth_prior import DepthPriorConfig, fill_depth, fit_scale_shift

FIT_TOL = 0.02  # issue 17: scale and shift within 2 %


def _scene(rng, h=120, w=160):
    """A depth map (metres) with a slanted plane and a box: 1.5 .. 9 m."""
    yy, xx = np.mgrid[0:h, 0:w]
    z = 1.5 + 6.0 * yy / h + 1.5 * xx / w
    z[30:60, 40:90] = 2.0
    return z


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_recovers_scale_and_shift_with_20_percent_outliers(seed):
    rng = np.random.default_rng(seed)
    z = _scene(rng).ravel()
    a, b = 3.7, -0.45  # prior = a / z + b (relative inverse depth of a monocular network)
    prior = a / z + b
    prior = prior + rng.normal(0.0, 0.01 * prior.std(), prior.shape)  # 1 % noise
    out = rng.random(prior.size) < 0.20
    prior[out] = rng.uniform(prior.min(), prior.max() * 2.0, out.sum())  # 20 % gross outliers
    fit = fit_scale_shift(prior, 1.0 / z)
    true_scale, true_shift = 1.0 / a, -b / a  # 1/z = (prior - b) / a
    assert abs(fit.scale / true_scale - 1.0) < FIT_TOL
    assert abs(fit.shift / true_shift - 1.0) < FIT_TOL
    assert 0.7 < fit.inliers < 0.9  # the outliers are recognised as such
    # ordinary least squares on the same data is far off (the test is not trivially passable)
    s_ls, t_ls = np.polyfit(prior, 1.0 / z, 1)
    assert abs(s_ls / true_scale - 1.0) > 5 * FIT_TOL


def test_fit_outliers_in_the_multiview_depth():
    rng = np.random.default_rng(3)
    z = _scene(rng).ravel()
    prior = 2.0 / z + 0.3
    target = 1.0 / z
    bad = rng.random(z.size) < 0.2
    target = target.copy()
    target[bad] *= rng.uniform(0.3, 3.0, bad.sum())  # wrong BA depths
    fit = fit_scale_shift(prior, target)
    assert abs(fit.scale / 0.5 - 1.0) < FIT_TOL
    assert abs(fit.shift / -0.15 - 1.0) < FIT_TOL


def test_fill_keeps_confident_depth_and_fills_the_rest():
    rng = np.random.default_rng(4)
    z = _scene(rng)
    prior = 5.0 / z + 1.0  # exact affine prior
    conf = np.ones_like(z)
    conf[:, 100:] = 0.1  # right part: low confidence (e.g. textureless wall)
    depth = z.copy()
    depth[:, 100:] *= 1.7  # ... with wrong depth there
    depth[:10] = 0.0  # top rows: no depth at all
    res = fill_depth(depth, conf, prior, DepthPriorConfig())
    keep = (conf >= 0.5) & (depth > 0)
    np.testing.assert_array_equal(res.depth[keep], depth[keep])  # confident depth untouched
    assert res.from_prior.sum() == (~keep).sum()
    np.testing.assert_allclose(res.depth[~keep], z[~keep], rtol=1e-9)  # filled with the true depth
    assert res.valid.all()
    assert abs(res.fit.scale - 0.2) < 1e-9 and abs(res.fit.shift + 0.2) < 1e-9


def test_fill_needs_enough_confident_pixels_and_never_negative():
    z = _scene(None)
    prior = 1.0 / z
    conf = np.zeros_like(z)
    conf[0, :10] = 1.0  # 10 confident pixels < min_fit_pixels
    res = fill_depth(z, conf, prior)
    assert res.fit is None and res.from_prior.sum() == 0 and res.valid.sum() == 10
    # a prior that maps to negative inverse depth somewhere: those pixels stay unknown
    conf = np.ones_like(z)
    conf[:, :20] = 0.0
    prior2 = 1.0 / z
    prior2[:, :5] = -10.0
    res = fill_depth(z, conf, prior2)
    assert not res.valid[:, :5].any()
    assert res.valid[:, 5:].all() and (res.depth[res.valid] > 0).all()


def test_fill_rejects_mismatched_shapes():
    with pytest.raises(InputError):
        fill_depth(np.ones((4, 5)), np.ones((4, 5)), np.ones((5, 4)))
