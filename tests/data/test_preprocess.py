"""Preprocessing: exact intrinsics after resize, crop to multiples of 8, undistortion."""
from __future__ import annotations

import cv2
import numpy as np

from stvo.data.preprocess import PreprocessConfig, Preprocessor, scale_intrinsics

K0 = np.array([500.0, 480.0, 317.3, 241.9])


def _blob_image(K, X, size=(640, 480), sigma=4.0):
    """Float image of a Gaussian blob at the projection of 3D point X (analytic ground truth)."""
    u = K[0] * X[0] / X[2] + K[2]
    v = K[1] * X[1] / X[2] + K[3]
    x, y = np.meshgrid(np.arange(size[0]), np.arange(size[1]))
    img = 255 * np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * sigma**2))
    return img.astype(np.float32), (u, v)


def _centroid(img):
    y, x = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    w = img.astype(np.float64)
    return (w * x).sum() / w.sum(), (w * y).sum() / w.sum()


def test_resize_intrinsics_exact():
    """After cv2.resize the blob sits where the scaled intrinsics project the 3D point."""
    errs_exact, errs_naive = [], []
    for X in ([0.3, -0.2, 2.0], [-0.5, 0.4, 3.0], [0.0, 0.0, 1.0]):
        img, _ = _blob_image(K0, np.array(X))
        for resize in ((320, 240), (160, 120), 96 * 128):
            pre = Preprocessor((640, 480), K0, None, PreprocessConfig(resize=resize, crop_multiple=1))
            out = cv2.resize(img, pre.resized_size, interpolation=cv2.INTER_AREA)
            cu, cv = _centroid(out)
            K = pre.intrinsics
            u = K[0] * X[0] / X[2] + K[2]
            v = K[1] * X[1] / X[2] + K[3]
            errs_exact.append(max(abs(cu - u), abs(cv - v)))
            s = pre.scale[0]
            errs_naive.append(abs(cu - (s * K0[0] * X[0] / X[2] + s * K0[2])))
    assert max(errs_exact) < 0.02
    assert min(errs_naive) > 0.2  # plain K * s is off by (1 - s) / 2 pixels: the test can tell


def test_area_resize_and_crop_to_multiple_of_8():
    pre = Preprocessor((1226, 370), K0, None, PreprocessConfig(resize=384 * 512, crop_multiple=8))
    w1, h1 = pre.resized_size
    f = np.sqrt(384 * 512 / (1226 * 370))
    assert (w1, h1) == (int(1226 * f), int(370 * f))  # DROID's area rule
    W, H = pre.out_size
    assert W % 8 == 0 and H % 8 == 0 and 0 <= w1 - W < 8 and 0 <= h1 - H < 8
    img = np.random.default_rng(0).integers(0, 256, (370, 1226), dtype=np.uint8)
    out = pre.image(img)
    assert out.shape == (H, W, 3)
    ref = cv2.resize(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), (w1, h1), interpolation=cv2.INTER_AREA)
    assert np.array_equal(out, ref[:H, :W])  # the crop keeps the top-left corner
    assert np.allclose(pre.intrinsics, scale_intrinsics(K0, w1 / 1226, h1 / 370))
    d = pre.depth(np.full((370, 1226), 2.5, np.float32))
    assert d.shape == (H, W) and np.all(d == 2.5)


def test_crop_only_keeps_intrinsics():
    pre = Preprocessor((1226, 370), K0, None, PreprocessConfig())
    assert pre.out_size == (1224, 368)
    assert np.array_equal(pre.intrinsics, K0)


def test_undistortion_inverts_the_distortion_model():
    """Distort a smooth pattern with OpenCV's radtan model (via the independent iterative
    cv2.undistortPoints); undistorting must give the pattern back."""
    dist = np.array([-0.28, 0.07, 2e-4, 2e-5])
    W, H = 640, 480
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    pattern = (127 + 60 * np.sin(x / 9.0) + 60 * np.cos(y / 11.0)).astype(np.float32)
    Km = np.array([[K0[0], 0, K0[2]], [0, K0[1], K0[3]], [0, 0, 1]])
    pts = np.stack([x.ravel(), y.ravel()], -1).reshape(-1, 1, 2).astype(np.float64)
    und = cv2.undistortPoints(pts, Km, dist, P=Km).reshape(H, W, 2).astype(np.float32)
    distorted = cv2.remap(pattern, und[..., 0], und[..., 1], cv2.INTER_LINEAR)
    pre = Preprocessor((W, H), K0, dist, PreprocessConfig(crop_multiple=1))
    assert pre.undistorts and np.array_equal(pre.intrinsics, K0)  # same K out
    img = np.clip(np.rint(distorted), 0, 255).astype(np.uint8)
    out = pre.image(img)[..., 0].astype(np.float32)
    c = (slice(100, 380), slice(120, 520))  # centre region (the border loses field of view)
    err = np.abs(out[c] - pattern[c]).mean()
    before = np.abs(img[c].astype(np.float32) - pattern[c]).mean()
    assert err < 2.0 and before > 10 * err
    none = Preprocessor((W, H), K0, dist, PreprocessConfig(undistort=False, crop_multiple=1))
    assert np.array_equal(none.image(img)[..., 0], img)


def test_parse_resize():
    import pytest

    from stvo.data.preprocess import parse_resize
    from stvo.errors import InputError

    assert parse_resize("512x384") == (512, 384) and parse_resize("196608") == 196608
    assert parse_resize(None) is None and parse_resize("") is None
    for bad in ("abc", "0x5", "-3", "12x"):
        with pytest.raises(InputError, match="resize"):
            parse_resize(bad)
