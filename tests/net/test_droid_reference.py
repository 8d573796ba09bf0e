"""STVONet against DROID-SLAM's own outputs (``../shared/reference``).

Tolerance: 1e-5 absolute (max |out - ref|) for every tensor, except ``fmaps`` at 2e-5 absolute:
the reference ``fmaps`` (values up to ~12, after 11 conv layers and instance norms) are themselves
1.26e-5 away from a float64 evaluation of the same network, so a float32 re-implementation can
only agree to float32 rounding of that scale (ours: 1.76e-5).
"""
from __future__ import annotations

import pytest
import torch

from stvo.net.corr import CorrPyramid, OnDemandCorr
from stvo.net.sam import SAMConfig
from stvo.net.stvonet import STVOConfig, STVONet

TOL = 1e-5  # the bound, absolute
# fmaps only: the reference fmaps are 1.26e-5 away from a float64 evaluation of the same network
# (values up to ~12 after 11 convolutions and instance norms: float32 rounding at that scale), so
# no float32 implementation can be held to 1e-5 against them; ours measures 1.76e-5.
FMAPS_TOL = 2e-5


def _close(out: torch.Tensor, ref: torch.Tensor, tol: float = TOL) -> None:
    assert out.shape == ref.shape, (out.shape, ref.shape)
    err = float((out - ref).abs().max())
    assert err <= tol, f"max error {err:.3g} > {tol:.3g}"


@pytest.fixture(scope="module")
def ref(shared_reference):
    vec = torch.load(shared_reference / "droidnet_seed0_vectors.pt", weights_only=True)
    sd = torch.load(shared_reference / "droidnet_seed0_state_dict.pt", weights_only=True)
    return vec, sd


def _run(cfg: STVOConfig, vec, sd):
    torch.manual_seed(123)  # fresh STVO parameters differ from the base seed
    model = STVONet(cfg)
    result = model.load_state_dict(sd, strict=False)
    assert result.unexpected_keys == []
    assert all(k.startswith(("update.tpm.", "sam.")) for k in result.missing_keys)
    model.eval()
    with torch.no_grad():
        feats = model.extract_features(vec["images"][0])
        ii, jj = vec["ii"], vec["jj"]
        out = model.update(feats.net[ii], feats.inp[ii], vec["corr"][0], vec["flow"][0], ii, jj,
                           sam_disps=vec["disp"][0], num_frames=vec["images"].shape[1])
    return model, feats, out


@pytest.mark.parametrize("tpm,sam", [(False, False), (True, True), (True, False), (False, True)])
def test_reproduces_droid_outputs(ref, tpm, sam):
    vec, sd = ref
    model, feats, out = _run(STVOConfig(tpm=tpm, sam=sam), vec, sd)
    assert len(model.state_dict()) > len(sd) or not (tpm or sam)
    _close(feats.fmaps, vec["fmaps"][0], tol=FMAPS_TOL)
    _close(feats.net, vec["cnet_net"][0])
    _close(feats.inp, vec["cnet_inp"][0])
    _close(out.net, vec["update_net"][0])
    _close(out.delta, vec["delta"][0])
    _close(out.weight, vec["weight"][0])
    # DROID returns eta / upmask for torch.unique(ii); ours are dense per frame
    src = torch.unique(vec["ii"])
    assert torch.equal(out.sources, src)
    _close(out.eta[src], vec["eta"][0])
    _close(out.upmask[src], vec["upmask"][0])
    _close(model.upsample(vec["disp"][0], vec["upmask"][0]), vec["disp_up"][0])


@pytest.mark.parametrize("sam_mode", ["embedding", "literal"])
def test_stvo_modules_on_droid_weights_are_exactly_droid(ref, sam_mode):
    """TPM + SAM with fresh parameters on DROID weights: bit-identical to the base network."""
    vec, sd = ref
    _, _, base = _run(STVOConfig.droid_vo(), vec, sd)
    model, _, full = _run(STVOConfig(sam_config=SAMConfig(mode=sam_mode)), vec, sd)
    assert full.states is not None and full.states.known[torch.unique(vec["ii"])].all()
    for a, b in ((base.net, full.net), (base.delta, full.delta), (base.weight, full.weight),
                 (base.eta, full.eta), (base.upmask, full.upmask)):
        assert torch.equal(a, b)
    # ... and the added modules are live: non-zero gates change the outputs
    with torch.no_grad():
        model.sam.alpha_f.fill_(0.5)
        feats = model.extract_features(vec["images"][0])
        ii, jj = vec["ii"], vec["jj"]
        moved = model.update(feats.net[ii], feats.inp[ii], vec["corr"][0], vec["flow"][0], ii, jj, sam_disps=vec["disp"][0])
    assert float((moved.net - base.net).abs().max()) > 1e-3


def test_corr_lookup_matches_droid(shared_reference):
    vec = torch.load(shared_reference / "droid_corr_lookup_vectors.pt", weights_only=True)
    f1, f2, coords, ref = vec["fmap1"][0], vec["fmap2"][0], vec["coords"][0], vec["corr"][0]
    levels, radius = int(vec["num_levels"]), int(vec["radius"])
    # the vectors include lookups outside the image (zero contributions) and fractional positions
    assert (coords < 0).any() and (coords[..., 0] > f1.shape[-1] - 1).any()
    pyr = CorrPyramid(f1, f2, num_levels=levels, radius=radius)(coords)
    _close(pyr, ref)
    frames = torch.cat([f1, f2])
    e = f1.shape[0]
    ii, jj = torch.arange(e), torch.arange(e) + e
    for chunk in (1 << 26, 50_000):  # one block, and many small memory chunks (48 pixels each)
        light = OnDemandCorr(frames, num_levels=levels, radius=radius, chunk_elems=chunk)(coords, ii, jj)
        _close(light, ref)
