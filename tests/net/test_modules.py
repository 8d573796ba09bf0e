"""Unit tests of the network pieces against independent computations."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from stvo.net.corr import CorrPyramid, OnDemandCorr, coords_grid, corr_channels, window_lookup
from stvo.net.sam import SAMConfig, SpatialActivation, depth_to_sam_disp
from stvo.net.tpm import MotionStates, TemporalPropagation, TPMConfig, warp_bilinear
from stvo.net.update import ConvGRU, GradientClip, cat_features, scatter_mean
from stvo.net.upsample import upsample_disp


# ------------------------------------------------------------------------------ correlation
def _window_by_grid_sample(f1, f2, coords, levels, radius):
    """Independent lookup: dense volume, avg-pooled, sampled with grid_sample(align_corners=True)."""
    e, d, h, w = f1.shape
    vol = torch.einsum("edp,edq->epq", f1.flatten(2) / 4, f2.flatten(2) / 4).reshape(e * h * w, 1, h, w)
    out = []
    r = torch.arange(-radius, radius + 1, dtype=coords.dtype)
    for level in range(levels):
        hl, wl = vol.shape[-2:]
        c = coords.reshape(e * h * w, 1, 1, 2) / 2**level
        ox, oy = torch.meshgrid(r, r, indexing="ij")  # ix major
        pos = c + torch.stack([ox, oy], -1).reshape(1, -1, 1, 2)  # (P, 49, 1, 2)
        gx = 2 * pos[..., 0] / max(wl - 1, 1) - 1 if wl > 1 else torch.where(pos[..., 0] == 0, 0.0, 9.0)
        gy = 2 * pos[..., 1] / max(hl - 1, 1) - 1 if hl > 1 else torch.where(pos[..., 1] == 0, 0.0, 9.0)
        s = F.grid_sample(vol, torch.stack([gx, gy], -1), align_corners=True, padding_mode="zeros")
        out.append(s.reshape(e, h, w, -1))
        vol = F.avg_pool2d(vol, 2, 2)
    return torch.cat(out, -1).permute(0, 3, 1, 2)


def test_corr_pyramid_matches_independent_grid_sample():
    g = torch.Generator().manual_seed(0)
    f1, f2 = torch.randn(2, 3, 16, 10, 14, generator=g)
    coords = coords_grid(10, 14).expand(3, 10, 14, 2) + 3 * torch.randn(3, 10, 14, 2, generator=g)
    ref = _window_by_grid_sample(f1, f2, coords, levels=2, radius=3)
    out = CorrPyramid(f1, f2, num_levels=2, radius=3)(coords)
    assert out.shape == (3, corr_channels(2, 3), 10, 14)
    assert torch.allclose(out, ref, atol=1e-5)


def _window_by_definition(vol: torch.Tensor, hl: int, wl: int, c: torch.Tensor, radius: int) -> torch.Tensor:
    """DROID's window at one level from the materialised volume, written out per tap: the bilinear
    interpolation of the four integer neighbours of ``c + (ix, iy)``, zero outside; ``(P, 2r+1, 2r+1)`` [ix, iy]."""
    p = vol.shape[0]
    v = vol.view(p, hl, wl)
    rows = torch.arange(p)
    out = torch.zeros(p, 2 * radius + 1, 2 * radius + 1, dtype=vol.dtype)
    x0, y0 = torch.floor(c[:, 0]), torch.floor(c[:, 1])
    fx, fy = c[:, 0] - x0, c[:, 1] - y0
    for a, ix in enumerate(range(-radius, radius + 1)):
        for b, iy in enumerate(range(-radius, radius + 1)):
            for cx, cy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
                x, y = (x0 + ix + cx).long(), (y0 + iy + cy).long()
                inside = (x >= 0) & (x < wl) & (y >= 0) & (y < hl)
                val = v[rows, y.clamp(0, hl - 1), x.clamp(0, wl - 1)] * inside
                out[:, a, b] += wgt * val
    return out


@pytest.mark.parametrize("radius,hw", [(3, (9, 13)), (1, (8, 12)), (2, (5, 7))])
def test_window_lookup_matches_the_definition_on_the_materialised_volume(radius, hw):
    """The one-gather lookup against the per-tap definition on every level of the full volume,
    with most lookups partly or wholly outside (the 5x7 case has a 1x1 last level)."""
    h, w = hw
    g = torch.Generator().manual_seed(5)
    f1, f2 = torch.randn(2, 3, 8, h, w, generator=g)
    coords = coords_grid(h, w).expand(3, h, w, 2) + 5 * torch.randn(3, h, w, 2, generator=g)
    pyr = CorrPyramid(f1, f2, num_levels=3, radius=radius)
    win = window_lookup(pyr.volume, pyr.sizes, coords.reshape(-1, 2), radius)  # (P, L, 2r+1, 2r+1)
    assert pyr.sizes[-1] == (h // 4, w // 4)
    for level, (vol, (hl, wl)) in enumerate(zip(pyr.levels, pyr.sizes)):
        ref = _window_by_definition(vol, hl, wl, coords.reshape(-1, 2) / 2**level, radius)
        assert torch.allclose(win[:, level], ref, atol=1e-5)
    # the channels-last result is the same tensor in another layout
    a, b = pyr(coords), pyr(coords, memory_format=torch.channels_last)
    assert b.is_contiguous(memory_format=torch.channels_last) and torch.equal(a, b)


@pytest.mark.parametrize("hw", [(9, 13), (8, 12)])  # odd sizes: pooling truncates like DROID
def test_on_demand_equals_pyramid(hw):
    h, w = hw
    g = torch.Generator().manual_seed(1)
    fmaps = torch.randn(5, 32, h, w, generator=g)
    ii = torch.tensor([0, 1, 1, 3, 4, 2, 0])
    jj = torch.tensor([1, 0, 2, 4, 3, 4, 4])
    coords = coords_grid(h, w).expand(7, h, w, 2) + 6 * torch.randn(7, h, w, 2, generator=g)  # many outside
    ref = CorrPyramid.from_frames(fmaps, ii, jj)(coords)
    for chunk in (1 << 26, 64 * 32 * 5):
        out = OnDemandCorr(fmaps, chunk_elems=chunk)(coords, ii, jj)
        assert torch.allclose(out, ref, atol=1e-5)
    # gradients reach the features in both versions and agree
    fa = fmaps.clone().requires_grad_(True)
    fb = fmaps.clone().requires_grad_(True)
    wgt = torch.randn(ref.shape, generator=g)
    (CorrPyramid.from_frames(fa, ii, jj)(coords) * wgt).sum().backward()
    (OnDemandCorr(fb)(coords, ii, jj) * wgt).sum().backward()
    assert torch.allclose(fa.grad, fb.grad, atol=1e-4)


# ------------------------------------------------------------------------------ update pieces
def test_cat_features_casts_to_the_autocast_dtype_and_one_layout():
    a = torch.randn(2, 3, 4, 5).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    b = torch.randn(2, 2, 4, 5)
    out = cat_features([a, b])
    assert out.is_contiguous(memory_format=torch.channels_last) and torch.equal(out, torch.cat([a.float(), b], 1))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = cat_features([a, b])
    assert out.dtype == torch.bfloat16 and torch.equal(out, torch.cat([a, b.to(torch.bfloat16)], 1))


def test_gru_shared_context_equals_the_gru_on_per_edge_context():
    """``forward_shared`` (the context's share of the gates once per source) is ``forward`` on the
    per-edge copies: float32 to rounding; under bfloat16 autocast with channels-last weights its
    error against float32 stays at bfloat16's level (the partial convolutions round apart)."""
    torch.manual_seed(0)
    gru = ConvGRU().eval()
    for p in gru.parameters():
        p.requires_grad_(False)
    e, u, h, w = 7, 3, 6, 8
    group = torch.tensor([0, 0, 0, 1, 2, 2, 2])
    hid, ctx = torch.randn(e, 128, h, w).tanh(), torch.randn(u, 128, h, w).relu()
    feat, flow = torch.randn(e, 128, h, w), torch.randn(e, 64, h, w).relu()
    ref = gru(hid, ctx[group], feat, flow)
    with torch.no_grad():
        assert torch.allclose(gru.forward_shared(hid, ctx, group, feat, flow), ref, atol=1e-5)
        gru.to(memory_format=torch.channels_last)
        cl = torch.channels_last
        with torch.autocast("cpu", dtype=torch.bfloat16):
            fb, fl = feat.to(torch.bfloat16).contiguous(memory_format=cl), flow.to(torch.bfloat16).contiguous(memory_format=cl)
            full = gru(hid, ctx[group], fb, fl).float()
            shared = gru.forward_shared(hid, ctx, group, fb, fl).float()
        assert shared.is_contiguous(memory_format=cl)
        err_full, err_shared = (full - ref).abs().mean(), (shared - ref).abs().mean()
        assert err_full < 0.01 and err_shared < 1.5 * err_full
        # the weight cache follows in-place parameter changes (load_state_dict, optimiser steps)
        gru.convz.bias.add_(1.0)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            moved = gru.forward_shared(hid, ctx, group, fb, fl).float()
        assert float((moved - shared).abs().max()) > 1e-3


def test_gradient_clip_zeroes_large_and_nan_entries():
    x = torch.zeros(4, requires_grad=True)
    GradientClip()(x).backward(torch.tensor([0.005, -0.02, float("nan"), -0.01]))
    assert torch.equal(x.grad, torch.tensor([0.005, 0.0, 0.0, -0.01]))


def test_scatter_mean_matches_loop():
    x = torch.randn(7, 3, 2)
    idx = torch.tensor([2, 0, 2, 2, 1, 0, 2])
    out = scatter_mean(x, idx, 4)
    for k in range(3):
        assert torch.allclose(out[k], x[idx == k].mean(0))
    assert torch.equal(out[3], torch.zeros(3, 2))


def test_upsample_disp_analytic_masks():
    disp = torch.rand(2, 5, 6)
    # uniform mask: every fine pixel is the mean of the 3x3 coarse neighbourhood (zero padded)
    mean3 = F.avg_pool2d(disp[:, None], 3, stride=1, padding=1, count_include_pad=True)[:, 0]
    up = upsample_disp(disp, torch.zeros(2, 576, 5, 6))
    assert torch.allclose(up, mean3.repeat_interleave(8, 1).repeat_interleave(8, 2), atol=1e-6)
    # all weight on neighbour k = ky*3 + kx: the fine pixels copy that neighbour
    for k, (sy, sx) in ((4, (0, 0)), (5, (0, 1)), (1, (-1, 0))):
        mask = torch.full((2, 9, 64, 5, 6), -1e4)
        mask[:, k] = 0
        up = upsample_disp(disp, mask.view(2, 576, 5, 6))
        shifted = F.pad(disp, (1, 1, 1, 1))[:, 1 + sy: 6 + sy, 1 + sx: 7 + sx]
        assert torch.allclose(up, shifted.repeat_interleave(8, 1).repeat_interleave(8, 2), atol=1e-6)


# ------------------------------------------------------------------------------ TPM
def test_motion_states_container():
    init = torch.full((4,), -1.0)
    s = MotionStates.empty(4, 3, 5)
    assert len(s) == 0
    s = s.write(torch.tensor([1, 3]), torch.stack([torch.full((4, 3, 5), 1.0), torch.full((4, 3, 5), 3.0)]))
    assert s.known.tolist() == [False, True, False, True]
    got = s.read(torch.tensor([3, 0, 1, 7]), init)
    assert got[:, 0, 0, 0].tolist() == [3.0, -1.0, 1.0, -1.0]  # unknown / beyond capacity -> init
    r = s.remove(1)  # later keyframes shift down
    assert r.known.tolist() == [False, False, True]
    assert r.read(torch.tensor([2]), init)[0, 0, 0, 0] == 3.0
    sel = s.select(torch.tensor([3, -1, 1]))
    assert sel.read(torch.tensor([0, 1, 2]), init)[:, 0, 0, 0].tolist() == [3.0, -1.0, 1.0]
    assert s.reset(torch.tensor([3])).known.tolist() == [False, True, False, False]
    assert s.add_keyframes(2).known.tolist() == [False, True, False, True, False, False]


def test_warp_bilinear_shifts():
    x = torch.arange(2 * 3 * 4 * 5, dtype=torch.float32).view(2, 3, 4, 5)
    grid = coords_grid(4, 5).expand(2, 4, 5, 2)
    one = warp_bilinear(x, grid + torch.tensor([1.0, 0.0]))
    assert torch.equal(one[..., :-1], x[..., 1:]) and torch.equal(one[..., -1], torch.zeros_like(one[..., -1]))
    half = warp_bilinear(x, grid + torch.tensor([0.0, 0.5]))
    assert torch.allclose(half[..., :-1, :], 0.5 * (x[..., :-1, :] + x[..., 1:, :]))


def test_tpm_source_state_is_mean_of_edge_local_states():
    torch.manual_seed(0)
    tpm = TemporalPropagation(TPMConfig(state_dim=8, hidden_dim=16))
    with torch.no_grad():  # make the dF rows and init state non-zero (a trained TPM)
        tpm.encoder.conv2.weight.normal_(0, 0.1)
        tpm.init_state.normal_()
    e, h, w = 5, 6, 7
    ii = torch.tensor([0, 0, 1, 2, 2])
    jj = torch.tensor([1, 2, 0, 0, 1])
    sources, group = torch.unique_consecutive(ii, return_inverse=True)
    feat = torch.relu(torch.randn(e, 128, h, w))
    flow = torch.randn(e, 2, h, w)
    states = MotionStates.empty(8, h, w).write(torch.tensor([1, 4]), torch.randn(2, 8, h, w))
    motion, new = tpm(feat, flow, ii, jj, states, group, sources)
    # independent per-edge evaluation
    locals_, motions = [], []
    for k in range(e):
        ms = states.read(ii[k: k + 1], tpm.init_state)
        mt = states.read(jj[k: k + 1], tpm.init_state)
        wp = warp_bilinear(ms, coords_grid(h, w)[None] + flow[k: k + 1].permute(0, 2, 3, 1))
        mo, lo = tpm.encoder(feat[k: k + 1], torch.cat([ms, wp, mt], 1))
        motions.append(mo)
        locals_.append(lo)
    assert torch.allclose(motion, torch.cat(motions), atol=1e-5)
    for f in (0, 1, 2):
        sel = [k for k in range(e) if ii[k] == f]
        assert torch.allclose(new.read(torch.tensor([f]), tpm.init_state)[0], torch.cat([locals_[k] for k in sel]).mean(0), atol=1e-6)
    assert torch.equal(new.data[4], states.data[4]) and new.known.tolist() == [True, True, True, False, True]


# ------------------------------------------------------------------------------ SAM
@pytest.mark.parametrize("mode", ["embedding", "literal"])
def test_sam_attention_rows_and_scale_invariance(mode):
    torch.manual_seed(0)
    sam = SpatialActivation(SAMConfig(mode=mode))
    d = torch.rand(3, 6, 8) + 0.1
    a = sam.attention(d)
    assert a.shape == (3, 48, 48)
    assert torch.allclose(a.sum(-1), torch.ones(3, 48), atol=1e-6)
    assert torch.allclose(sam.attention(7.0 * d), a, atol=1e-6)  # monocular scale does not matter
    if mode == "literal":  # the paper's formula: softmax over j of (d_i W_q)(d_j W_k)^T = s d_i d_j
        t = SpatialActivation.normalise(d).reshape(3, 48)
        s = float((sam.w_q @ sam.w_k.T).detach())
        assert torch.allclose(a, torch.softmax(s * t[:, :, None] * t[:, None, :], -1), atol=1e-6)


def test_sam_aggregate_matches_per_edge_product():
    torch.manual_seed(0)
    u, hw = 3, 20
    attn = torch.softmax(torch.randn(u, hw, hw), -1)
    group = torch.tensor([0, 0, 0, 1, 2, 2])
    rank = torch.tensor([0, 1, 2, 0, 0, 1])
    x = torch.randn(6, 5, 4, 5)
    out = SpatialActivation.aggregate(attn, x, group, rank, 3)
    for k in range(6):
        assert torch.allclose(out[k].reshape(5, hw), x[k].reshape(5, hw) @ attn[group[k]].T, atol=1e-5)


def test_depth_to_sam_disp():
    depth = torch.full((2, 16, 24), 2.0)
    depth[1, :8] = 0.0  # invalid half
    disp = depth_to_sam_disp(depth, (2, 3))
    assert torch.allclose(disp[0], torch.full((2, 3), 0.5))
    assert torch.allclose(disp[1], torch.tensor([[0.0] * 3, [0.5] * 3]))
    assert math.isfinite(float(depth_to_sam_disp(torch.tensor([[[float("nan"), 1.0]]]), (1, 1))))


def test_corr_pyramid_select_and_cat_match_a_fresh_pyramid():
    g = torch.Generator().manual_seed(3)
    f = torch.randn(4, 16, 8, 9, generator=g)
    ii, jj = torch.tensor([0, 1, 2]), torch.tensor([1, 2, 3])
    coords = coords_grid(8, 9).expand(3, 8, 9, 2) + 2 * torch.randn(3, 8, 9, 2, generator=g)
    full = CorrPyramid.from_frames(f, ii, jj)
    # frontend-style edit: keep edges 2 and 0, append edge 1 computed on its own
    edited = CorrPyramid.cat([full.select(torch.tensor([2, 0])), CorrPyramid.from_frames(f, ii[1:2], jj[1:2])])
    assert len(edited) == 3
    assert torch.equal(edited(coords[[2, 0, 1]]), full(coords)[[2, 0, 1]])
    with pytest.raises(ValueError, match="too small"):
        CorrPyramid.from_frames(torch.randn(2, 4, 6, 8), ii[:1], jj[:1])


def test_sam_frame_chunks_give_the_same_result():
    torch.manual_seed(0)
    sam = SpatialActivation(SAMConfig())
    with torch.no_grad():
        sam.alpha_c.fill_(0.7)
        sam.alpha_f.fill_(-0.4)
    h, w = 6, 8
    group = torch.tensor([0, 0, 1, 2, 2, 2, 3])
    rank = torch.tensor([0, 1, 0, 0, 1, 2, 0])
    counts = torch.tensor([2, 1, 3, 1])
    disps, ctx, feat = torch.rand(4, h, w) + 0.1, torch.randn(4, 5, h, w), torch.randn(7, 3, h, w)
    one_c, one_f = sam(disps, ctx, feat, group, rank, counts)
    sam.config.max_attention_mb = 2 * (h * w) ** 2 * 4 * 1.5 / 2**20  # budget of one frame per chunk
    assert sam.frames_per_chunk(h * w) == 1
    chunk_c, chunk_f = sam(disps, ctx, feat, group, rank, counts)
    assert torch.allclose(one_c, chunk_c, atol=1e-6) and torch.allclose(one_f, chunk_f, atol=1e-6)
    # against the definition, C_S = C + alpha_c A C per frame
    a = sam.attention(disps)
    ref = ctx + 0.7 * (ctx.reshape(4, 5, -1) @ a.transpose(1, 2)).reshape(4, 5, h, w)
    assert torch.allclose(one_c, ref, atol=1e-5)


def test_model_correlation_modes_agree_and_follow_edge_changes():
    from stvo.net.stvonet import STVOConfig, STVONet

    model = STVONet(STVOConfig.droid_vo())
    g = torch.Generator().manual_seed(4)
    fmaps = torch.randn(4, 128, 8, 10, generator=g)
    coords = coords_grid(8, 10).expand(3, 8, 10, 2) + torch.randn(3, 8, 10, 2, generator=g)
    pyr, light = model.correlation(fmaps), model.correlation(fmaps, memory_light=True)
    for ii, jj in ((torch.tensor([0, 1, 2]), torch.tensor([1, 2, 3])), (torch.tensor([3, 1, 0]), torch.tensor([2, 0, 3]))):
        ref = CorrPyramid.from_frames(fmaps, ii, jj)(coords)
        assert torch.equal(pyr(coords, ii, jj), ref)  # the cached pyramid is rebuilt for new edges
        assert torch.allclose(light(coords, ii, jj), ref, atol=1e-5)
