"""Training-time forward of STVONet (update iterations + dense BA) on a 4-frame 96x128 clip."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from stvo.geom import lie
from stvo.net.stvonet import STVOConfig, STVONet, motion_input

H, W = 96, 128
STEPS = 2  # >= 2 so that the motion states written in step 1 are read in step 2


def _clip(seed: int = 0):
    """4 frames of a smooth random texture seen by a camera translating along x."""
    g = torch.Generator().manual_seed(seed)
    tex = F.interpolate(torch.rand(1, 3, 24, 48, generator=g), size=(H, 2 * W), mode="bicubic", align_corners=False)
    tex = (tex.clamp(0, 1) * 255)[0]
    images = torch.stack([tex[:, :, 6 * k: 6 * k + W] for k in range(4)])  # 6 px per frame
    gt = torch.zeros(4, 7)
    gt[:, 6] = 1.0
    gt[:, 0] = -0.05 * torch.arange(4)  # world-to-camera translation
    poses = gt.clone()
    poses[2:] = gt[1]  # DROID: first poses GT, the others initialised at frame 1
    disps = torch.ones(4, H // 8, W // 8)
    intrinsics = torch.tensor([100.0, 100.0, 63.5, 47.5]).expand(4, 4) / 8.0
    ii, jj = zip(*[(i, j) for i in range(4) for j in range(4) if i != j and abs(i - j) <= 2])
    return images, poses, disps, intrinsics, torch.tensor(ii), torch.tensor(jj), gt


def _loss(out, gt, ii, jj):
    """A DROID-like loss: pose error, residual, and a smoothness term on the upsampled depth."""
    total = 0.0
    for k, (poses, disp_up, res) in enumerate(zip(out.poses_cw, out.disps_up, out.residuals)):
        wk = 0.9 ** (len(out.poses_cw) - k - 1)
        dT = lie.mul(lie.inv(gt), poses)
        pose = lie.log(dT).abs().mean()
        smooth = (disp_up[:, 1:] - disp_up[:, :-1]).abs().mean() + (disp_up[:, :, 1:] - disp_up[:, :, :-1]).abs().mean()
        total = total + wk * (10 * pose + 0.01 * res.abs().mean() + smooth)
    return total


def _model(seed: int = 0) -> STVONet:
    torch.manual_seed(seed)
    return STVONet(STVOConfig())


# parameters behind a zero gate at initialisation (SAM alphas = 0, TPM dF rows = 0)
GATED = ("sam.embed", "sam.to_q", "sam.to_k", "update.tpm.init_state", "update.tpm.encoder.conv1")


def test_every_parameter_gets_gradient():
    images, poses, disps, K, ii, jj, gt = _clip()
    keep = ((ii - jj).abs() == 1) | (ii == 0)  # 7 edges: neighbours in both directions + 0 -> 2
    ii, jj = ii[keep], jj[keep]
    model = _model()
    out = model(images, poses, disps, K, ii, jj, num_steps=STEPS)
    assert len(out.poses_cw) == STEPS and out.disps_up[0].shape == (4, H, W) and out.residuals[0].shape == (len(ii), 12, 16, 2)
    _loss(out, gt, ii, jj).backward()
    # At the DROID-equivalent init only the parameters behind the zero gates have zero gradient;
    # the gates themselves (alphas, TPM dF rows) do get one.
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        zero = float(p.grad.abs().max()) == 0.0
        if name.startswith(GATED):
            assert zero, f"{name} should be gated at init"
        elif name == "update.tpm.encoder.conv2.weight":
            assert p.grad[:128].abs().max() > 0  # the zero-initialised dF rows receive gradient
        else:
            assert not zero, f"{name} has zero gradient"
    for name in ("sam.alpha_c", "sam.alpha_f"):
        assert float(dict(model.named_parameters())[name].grad.abs()) > 0
    # after one optimiser step the gates are open: every parameter gets a finite non-zero gradient
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    opt.step()
    opt.zero_grad()
    out = model(images, poses, disps, K, ii, jj, num_steps=STEPS)
    _loss(out, gt, ii, jj).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert float(p.grad.abs().max()) > 0, f"{name} has zero gradient after one step"


def test_forward_is_deterministic_and_permutation_equivariant():
    images, poses, disps, K, ii, jj, _ = _clip(1)
    keep = (ii - jj).abs() == 1  # the 6 nearest edges keep this test light
    ii, jj = ii[keep], jj[keep]
    model = _model(3)
    with torch.no_grad():  # open the gates so that TPM and SAM take part
        model.sam.alpha_c.fill_(0.3)
        model.sam.alpha_f.fill_(0.3)
        model.update_block.tpm.encoder.conv2.weight.normal_(0, 0.02)
        a = model(images, poses, disps, K, ii, jj, num_steps=2)
        b = model(images, poses, disps, K, ii, jj, num_steps=2)
        perm = torch.randperm(len(ii), generator=torch.Generator().manual_seed(5))
        c = model(images, poses, disps, K, ii[perm], jj[perm], num_steps=2)
    for k in range(2):  # same seed, same inputs: bit-identical on CPU
        assert torch.equal(a.poses_cw[k], b.poses_cw[k]) and torch.equal(a.disps_up[k], b.disps_up[k])
        assert torch.equal(a.residuals[k], b.residuals[k])
        # permuted edges: same poses / depths (BA sums edges in another order: float rounding), residuals permuted
        assert torch.allclose(c.poses_cw[k], a.poses_cw[k], atol=1e-5)
        assert torch.allclose(c.disps_up[k], a.disps_up[k], atol=1e-4)
        assert torch.allclose(c.residuals[k], a.residuals[k][perm], atol=1e-4)


def test_update_is_bitwise_permutation_equivariant():
    torch.manual_seed(0)
    model = _model(4)
    with torch.no_grad():
        model.sam.alpha_f.fill_(0.5)
        model.sam.alpha_c.fill_(0.5)
        model.update_block.tpm.encoder.conv2.weight.normal_(0, 0.02)
    e, h, w = 6, 5, 7
    ii = torch.tensor([0, 1, 2, 0, 2, 3])
    jj = torch.tensor([1, 0, 1, 2, 3, 2])
    net = torch.tanh(torch.randn(e, 128, h, w))
    inp = torch.relu(torch.randn(4, 128, h, w))[ii]
    corr = torch.randn(e, 196, h, w)
    c0 = torch.stack(torch.meshgrid(torch.arange(w) * 1.0, torch.arange(h) * 1.0, indexing="xy"), -1)
    c1 = c0 + torch.randn(e, h, w, 2)
    motion = motion_input(c0, c1, c1 + 0.3 * torch.randn(e, h, w, 2))
    disps = torch.rand(4, h, w) + 0.2
    perm = torch.tensor([4, 2, 5, 0, 3, 1])
    with torch.no_grad():
        a = model.update(net, inp, corr, motion, ii, jj, sam_disps=disps)
        b = model.update(net[perm], inp[perm], corr[perm], motion[perm], ii[perm], jj[perm], sam_disps=disps)
        a2 = model.update(a.net, inp, corr, motion, ii, jj, states=a.states, sam_disps=disps)
    assert torch.equal(a.net[perm], b.net) and torch.equal(a.delta[perm], b.delta) and torch.equal(a.weight[perm], b.weight)
    assert torch.equal(a.eta, b.eta) and torch.equal(a.upmask, b.upmask) and torch.equal(a.states.data, b.states.data)
    # the states carried into the next iteration change its result (TPM is live)
    with torch.no_grad():
        a2_fresh = model.update(a.net, inp, corr, motion, ii, jj, states=None, sam_disps=disps)
    assert float((a2.delta - a2_fresh.delta).abs().max()) > 0


def test_sam_attention_is_computed_once_per_source_frame():
    model = _model(0)
    seen = []
    original = model.sam.attention

    def recording(d):
        seen.append(tuple(d.shape))
        return original(d)

    model.sam.attention = recording
    e, h, w = 5, 4, 6
    ii = torch.tensor([0, 0, 0, 1, 1])
    jj = torch.tensor([1, 2, 3, 0, 2])
    with torch.no_grad():
        model.update(torch.zeros(e, 128, h, w), torch.zeros(e, 128, h, w), torch.zeros(e, 196, h, w),
                     torch.zeros(e, 4, h, w), ii, jj, sam_disps=torch.ones(4, h, w))
    assert seen == [(2, h, w)]  # 2 source frames, not 5 edges


def test_forward_needs_sam_depth_when_external():
    images, poses, disps, K, ii, jj, _ = _clip()
    model = STVONet(STVOConfig(sam_depth="external"))
    with pytest.raises(ValueError, match="sam_disps"):
        model(images, poses, disps, K, ii, jj, num_steps=1)
    with torch.no_grad():
        out = model(images, poses, disps, K, ii, jj, num_steps=1, sam_disps=torch.rand(4, 12, 16) + 0.5)
    assert torch.isfinite(out.disps_up[0]).all()
