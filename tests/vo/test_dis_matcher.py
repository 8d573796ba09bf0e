"""The DIS matcher against analytic flows: a translated image and an image warped by a known shift."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stvo.vo.config import DISConfig
from stvo.vo.matchers.base import pool8, upsample_bilinear8
from stvo.vo.matchers.dis import DISMatcher, robust_weight

H, W = 96, 128


def _texture(seed: int = 0, h: int = H + 40, w: int = W + 40) -> np.ndarray:
    """Smooth random texture (band-limited noise), BGR uint8."""
    import cv2

    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, size=(h // 4, w // 4, 3)).astype(np.float32)
    img = cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    return np.clip(img, 0, 255).astype(np.uint8)


def _pair(dx: int, dy: int):
    """Frame 1 shows the scene moved by (dx, dy): pixel x of frame 0 is at x + (dx, dy) in frame 1."""
    big = _texture()
    o = 20
    im0 = big[o:o + H, o:o + W]
    im1 = big[o - dy:o - dy + H, o - dx:o - dx + W]
    return np.ascontiguousarray(im0), np.ascontiguousarray(im1)


def test_translation_targets_and_weights():
    dx, dy = 6, -3
    im0, im1 = _pair(dx, dy)
    m = DISMatcher(DISConfig())
    d0, d1 = m.prepare(im0, 0), m.prepare(im1, 1)
    st = m.init_edges([d0, d1], torch.tensor([0, 1]), torch.tensor([1, 0]))
    h, w = H // 8, W // 8
    grid = torch.stack(torch.meshgrid(torch.arange(w), torch.arange(h), indexing="xy"), dim=-1).float()
    expect = grid + torch.tensor([dx, dy]) / 8.0
    tgt, wgt = st["target"][0], st["base_weight"][0].min(dim=-1).values
    inner = (slice(2, h - 2), slice(2, w - 2))
    err = (tgt[inner] - expect[inner]).norm(dim=-1)
    assert err.median() < 0.02  # 1/8 px: 0.16 working px
    assert wgt[inner].median() > 0.5
    # the reverse edge sees the opposite motion
    err_b = (st["target"][1][inner] - (grid - torch.tensor([dx, dy]) / 8.0)[inner]).norm(dim=-1)
    assert err_b.median() < 0.02
    # the first grid column of edge 0 maps outside frame 1 on the left? no: dx > 0 moves right;
    # the right-most working columns (x + 6 > W - 1) leave the image: their cells lose weight
    assert wgt[:, -1].mean() < wgt[inner].mean()
    assert m.flow_calls == 2  # one DIS call per ordered pair, reused as the other edge's backward flow


def test_flows_are_computed_once_per_edge():
    im0, im1 = _pair(4, 2)
    m = DISMatcher(DISConfig())
    d = [m.prepare(im0, 0), m.prepare(im1, 1)]
    st = m.init_edges(d, torch.tensor([0]), torch.tensor([1]))
    calls = m.flow_calls
    coords = st["target"] + 0.3
    for _ in range(3):
        out = m.step(st, d, torch.tensor([0]), torch.tensor([1]), coords, torch.ones(1, H // 8, W // 8))
    assert m.flow_calls == calls  # re-weighting never recomputes flow
    assert torch.equal(out.targets, st["target"])


def test_occlusion_and_inconsistency_get_low_weight():
    im0, im1 = _pair(0, 0)
    im1 = im1.copy()
    im1[32:64, 48:80] = _texture(seed=7)[:32, :32]  # an unrelated patch appears: no correspondence
    m = DISMatcher(DISConfig())
    d = [m.prepare(im0, 0), m.prepare(im1, 1)]
    st = m.init_edges(d, torch.tensor([0]), torch.tensor([1]))
    wgt = st["base_weight"][0].min(dim=-1).values
    assert wgt[5:7, 7:9].mean() < 0.3 * wgt[:, :4].mean()


def test_robust_weights_analytic():
    r = torch.tensor([0.0, 0.5, 1.0, 2.0])
    assert torch.allclose(robust_weight(r, "cauchy", 1.0), 1 / (1 + r ** 2))
    assert torch.allclose(robust_weight(r, "huber", 1.0), torch.tensor([1.0, 1.0, 1.0, 0.5]))
    assert torch.allclose(robust_weight(r, "none", 1.0), torch.ones(4))


def test_adaptive_scale_follows_residual_median():
    m = DISMatcher(DISConfig())
    rng = torch.Generator().manual_seed(0)
    sigma = 0.1
    e = torch.randn(2, 30, 40, 2, generator=rng) * sigma
    r = e.norm(dim=-1)
    c = m.robust_scale(r, torch.ones(2, 30, 40))
    assert torch.allclose(c, torch.full((2,), 2.385 * sigma), rtol=0.1)  # 1200-sample median
    # no reliable pixel: the fixed scale
    c0 = m.robust_scale(r, torch.zeros(2, 30, 40))
    assert torch.allclose(c0, torch.full((2,), DISConfig().robust_scale))


def test_pool_and_upsample_follow_k_over_8():
    # a linear ramp in working pixels f(x) = x: pooled centre of grid pixel u is 8u (interior),
    # and upsampling a grid ramp g(u) = u gives x / 8 at working pixel x (inside the grid)
    x = torch.arange(W, dtype=torch.float32).expand(1, 1, H, W)
    ones = torch.ones_like(x)
    pooled = (pool8(x) / pool8(ones))[0, 0]
    assert torch.allclose(pooled[:, 1:], 8.0 * torch.arange(1, W // 8).float().expand(H // 8, -1))
    g = torch.arange(W // 8, dtype=torch.float32).expand(1, H // 8, -1)
    up = upsample_bilinear8(g)[0]
    xs = torch.arange(W - 7, dtype=torch.float32) / 8.0
    assert torch.allclose(up[:, : W - 7], xs.expand(H, -1), atol=1e-5)


@pytest.mark.parametrize("reuse", [True, False])
def test_tracked_flow_travels_with_the_pending_frame(reuse):
    # the motion filter's tracked flow keyframe -> frame is packed with the pending frame and
    # reused by the filler's edge from that keyframe (no second DIS call); off: recomputed
    im0, im1 = _pair(3, -2)
    m = DISMatcher(DISConfig(reuse_tracked_flow=reuse))
    kf, fr = m.prepare(im0, 0), m.prepare(im1, 1)
    m.motion(kf, fr)
    tracked = m._track[2]
    packed = m.pack(fr)
    assert ("n:track_flow" in packed) == reuse
    data = m.unpack(packed)
    calls = m.flow_calls
    flow = m._flow(kf, data)
    assert m.flow_calls == calls + (0 if reuse else 1)
    if reuse:
        assert flow is tracked or np.array_equal(flow, tracked)
    # the translation is found either way (DIS at 1/8-pixel precision of the pooled target)
    inner = flow[16:-16, 16:-16]
    assert np.allclose(np.median(inner.reshape(-1, 2), axis=0), [3.0, -2.0], atol=0.25)
