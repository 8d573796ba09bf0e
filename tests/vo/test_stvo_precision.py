"""The stvo matcher's inference precision: bfloat16 autocast agrees with float32, fp32 is unchanged."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stvo.errors import InputError
from stvo.vo.config import STVOMatcherConfig, preset
from stvo.vo.matchers.stvo import STVOMatcher, inference_dtype


def test_precision_names():
    assert inference_dtype("fp32", "cpu") is None and inference_dtype("bf16", "cpu") is torch.bfloat16
    auto = inference_dtype("auto", "cpu")
    assert auto is (torch.bfloat16 if torch.ops.mkldnn._is_mkldnn_bf16_supported() else None)
    with pytest.raises(InputError, match="precision"):
        preset("default", stvo__precision="half")


def _step(m, frames, E=6):
    data = [m.prepare(im, k) for k, im in enumerate(frames)]
    n = len(data)
    ii = torch.arange(E) % n
    jj = (ii + 1) % n
    state = m.init_edges(data, ii, jj)
    h, w = data[0]["fmap"].shape[-2:]
    y, x = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    coords1 = torch.stack([x, y], -1).expand(E, h, w, 2) + 0.3
    return data, m.step(state, data, ii, jj, coords1, torch.ones(E, h, w), disps=torch.ones(n, h, w))


def test_bfloat16_update_agrees_with_float32():
    rng = np.random.default_rng(0)
    frames = [(rng.random((96, 128, 3)) * 255).astype(np.uint8) for _ in range(3)]
    out = {}
    for prec in ("fp32", "bf16"):
        m = STVOMatcher(STVOMatcherConfig(weights="", allow_random_init=True, precision=prec), "cpu")
        out[prec] = _step(m, frames)
    (d32, s32), (d16, s16) = out["fp32"], out["bf16"]
    for k in ("fmap", "net", "inp"):  # kept per-frame data stays float32
        assert d16[0][k].dtype == torch.float32 and d16[0][k].is_contiguous()
        rel = float((d16[0][k] - d32[0][k]).norm() / d32[0][k].norm())
        assert rel < 0.02, (k, rel)  # bfloat16 keeps 8 mantissa bits (0.4 % per rounding)
    for name in ("targets", "weights"):
        a, b = getattr(s32, name), getattr(s16, name)
        assert b.dtype == torch.float32
        assert float((a - b).abs().max()) < 0.05, name  # 1/8 px (targets), confidence units (weights)
    assert s16.state["net"].dtype == torch.float32
    # the fp32 path equals a plain float32 network call (no autocast, no layout change)
    m = STVOMatcher(STVOMatcherConfig(weights="", allow_random_init=True, precision="fp32"), "cpu")
    x = torch.from_numpy(frames[0]).permute(2, 0, 1)[None].float()
    with torch.no_grad():
        ref = m.model.extract_features(x)
    assert torch.equal(m.prepare(frames[0], 0)["fmap"], ref.fmaps[0])
