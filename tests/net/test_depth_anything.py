"""Depth Anything V2: key-for-key and number-for-number against tensors from its own code.

The reference (``../shared/reference/dav2``) was made with weights defined by a rule over the key
names (no checkpoint file is needed); the rule is reproduced here to build the state dict.
"""
from __future__ import annotations

import math
import zlib

import numpy as np
import pytest
import torch

from stvo.errors import InputError
from stvo.net.depth_anything import (
    DepthAnything, DepthAnythingConfig, DepthAnythingV2, input_shape, preprocess, read_state_dict,
    sam_disp_from_inverse_depth,
)

REL_TOL = 1e-4  # issue 17: intermediate tensors within 1e-4 relative (to the tensor's max magnitude)
ABS_TOL_DEPTH_FULL = 1e-4  # issue 17: depth_full within 1e-4
# Published parameter counts (Depth Anything V2 paper: 24.8M, 97.5M, 335.3M); vits is exact from
# the reference key list (24,785,089 parameters in 239 tensors).
VITS_PARAMS = 24_785_089
PUBLISHED_MILLIONS = {"vitb": 97.5, "vitl": 335.3}


def rule_tensor(name: str, shape: tuple[int, ...]) -> torch.Tensor:
    """The reference's weight of key ``name``: seeded by crc32 of the name (see the module docstring)."""
    g = torch.Generator().manual_seed(zlib.crc32(name.encode("utf-8")))
    x = torch.randn(shape, generator=g, dtype=torch.float32)
    if len(shape) <= 1:
        is_scale = ("norm" in name or ".bn" in name or "ls1" in name or "ls2" in name)
        if is_scale and (name.endswith("weight") or name.endswith("gamma")):
            return 1.0 + 0.1 * x
        return 0.02 * x
    return x / math.sqrt(math.prod(shape[1:]))


def rule_state_dict(keys_shapes: dict[str, tuple[int, ...]]) -> dict[str, torch.Tensor]:
    return {k: rule_tensor(k, s) for k, s in keys_shapes.items()}


def official_vits_keys(ref_dir) -> dict[str, tuple[int, ...]]:
    """``name (d0, d1, ...) dtype`` lines of the official ViT-S checkpoint."""
    out = {}
    for line in (ref_dir / "dav2_vits_state_dict_keys.txt").read_text().splitlines():
        if not line.strip():
            continue
        name, rest = line.split(" ", 1)
        shape = rest[rest.index("(") + 1: rest.index(")")]
        out[name] = tuple(int(v) for v in shape.split(",") if v.strip())
    return out


@pytest.fixture(scope="module")
def dav2_ref(shared_reference):
    d = shared_reference / "dav2"
    return d, torch.load(d / "dav2_vits_rule_vectors.pt", weights_only=True), official_vits_keys(d)


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


def test_official_key_set_and_rule_weights_reproduce_reference(dav2_ref, tmp_path):
    torch.set_num_threads(1)
    ref_dir, ref, keys = dav2_ref
    model = DepthAnythingV2("vits")
    # the official key set, shapes included, loads with no missing or unexpected keys
    assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == keys
    assert sum(math.prod(s) for s in keys.values()) == VITS_PARAMS
    sd = rule_state_dict(keys)
    path = tmp_path / "depth_anything_v2_vits.pth"
    torch.save(sd, path)
    est = DepthAnything.from_checkpoint(path, encoder="vits", device="cpu")  # strict load through the checker

    image = ref["image_bgr"].numpy()
    assert tuple(ref["input_hw"].tolist()) == image.shape[:2]
    x = preprocess(image, 518)
    assert x.shape == tuple(ref["input"].shape[1:]) == (3, *input_shape(image.shape[:2], 518))
    np.testing.assert_allclose(x, ref["input"][0].numpy(), rtol=0, atol=1e-5)

    # one pass through infer(), recording the encoder's outputs and the last conv's output
    seen = {}
    enc = est.model.pretrained
    orig = enc.get_intermediate_layers

    def recording(t, indices):
        seen["feats"] = orig(t, indices)
        return seen["feats"]

    enc.get_intermediate_layers = recording
    hook = est.model.depth_head.scratch.output_conv2[2].register_forward_hook(
        lambda m, i, o: seen.__setitem__("pre", o.clone()))
    head_out = {}
    hook2 = est.model.register_forward_hook(lambda m, i, o: head_out.__setitem__("depth", o))
    try:
        full = est.infer(image[None])
    finally:
        hook.remove()
        hook2.remove()
        enc.get_intermediate_layers = orig

    assert list(ref["layer_indices"].tolist()) == list(est.model.layer_indices)
    feats = seen["feats"]
    assert rel_err(feats[0][0], ref["intermediate_first"]) < REL_TOL
    assert rel_err(feats[-1][0], ref["intermediate_last"]) < REL_TOL
    assert rel_err(torch.stack([f[1] for f in feats]), ref["cls"]) < REL_TOL
    assert rel_err(seen["pre"], ref["head_pre_relu"]) < REL_TOL
    assert rel_err(head_out["depth"], ref["depth"]) < REL_TOL
    assert full.shape[1:] == tuple(ref["depth_full"].shape)
    np.testing.assert_allclose(full[0], ref["depth_full"].numpy(), rtol=0, atol=ABS_TOL_DEPTH_FULL)

    # batching: two images in one chunk of 2 and in chunks of 1 give the same maps
    est.config.batch_size = 1
    est.config.input_size = 266  # a smaller input (the CPU option) keeps this cheap
    small = image[::2, ::2].copy()  # 120 x 160, cheap
    a = est.infer(np.stack([small, small[:, ::-1].copy()]))
    est.config.batch_size = 2
    b = est.infer(np.stack([small, small[:, ::-1].copy()]))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-5 * float(np.abs(a).max()))


@pytest.mark.parametrize("encoder", ["vitb", "vitl"])
def test_larger_encoders_have_the_official_structure(encoder):
    with torch.device("meta"):  # structure only: no memory, no weights
        model = DepthAnythingV2(encoder)
    sd = model.state_dict()
    D = {"vitb": 768, "vitl": 1024}[encoder]
    depth = {"vitb": 12, "vitl": 24}[encoder]
    feat, oc = {"vitb": (128, (96, 192, 384, 768)), "vitl": (256, (256, 512, 1024, 1024))}[encoder]
    assert model.layer_indices == {"vitb": (2, 5, 8, 11), "vitl": (4, 11, 17, 23)}[encoder]
    assert tuple(sd["pretrained.pos_embed"].shape) == (1, 1370, D)
    assert tuple(sd["pretrained.patch_embed.proj.weight"].shape) == (D, 3, 14, 14)
    assert tuple(sd[f"pretrained.blocks.{depth - 1}.attn.qkv.weight"].shape) == (3 * D, D)
    assert tuple(sd[f"pretrained.blocks.{depth - 1}.mlp.fc1.weight"].shape) == (4 * D, D)
    assert f"pretrained.blocks.{depth}.norm1.weight" not in sd
    for i in range(4):
        assert tuple(sd[f"depth_head.projects.{i}.weight"].shape) == (oc[i], D, 1, 1)
        assert tuple(sd[f"depth_head.scratch.layer{i + 1}_rn.weight"].shape) == (feat, oc[i], 3, 3)
    assert tuple(sd["depth_head.resize_layers.0.weight"].shape) == (oc[0], oc[0], 4, 4)
    assert tuple(sd["depth_head.resize_layers.3.weight"].shape) == (oc[3], oc[3], 3, 3)
    assert tuple(sd["depth_head.scratch.output_conv1.weight"].shape) == (feat // 2, feat, 3, 3)
    assert tuple(sd["depth_head.scratch.output_conv2.0.weight"].shape) == (32, feat // 2, 3, 3)
    n = sum(v.numel() for v in sd.values())
    assert abs(n / 1e6 - PUBLISHED_MILLIONS[encoder]) < 0.05


def test_same_key_pattern_across_sizes(dav2_ref):
    """ViT-B's key set is ViT-S's (same depth); ViT-L's has the blocks 12..23 in addition."""
    _, _, keys = dav2_ref
    with torch.device("meta"):
        b = DepthAnythingV2("vitb").state_dict()
        l_ = DepthAnythingV2("vitl").state_dict()
    assert set(b) == set(keys)
    block0 = [k[len("pretrained.blocks.0."):] for k in keys if k.startswith("pretrained.blocks.0.")]
    extra = {f"pretrained.blocks.{i}.{s}" for i in range(12, 24) for s in block0}
    assert set(l_) == set(keys) | extra


def test_input_shape_rule():
    # lower bound: the shorter side becomes input_size, each side a multiple of 14 (rounded)
    assert input_shape((240, 320), 518) == (518, 686)
    assert input_shape((240, 320), 266) == (266, 350)
    assert input_shape((370, 1226), 392) == (392, 1302)  # 1298.8 -> 1302
    h, w = input_shape((480, 640), 392)
    assert h % 14 == 0 and w % 14 == 0 and min(h, w) >= 392


def test_bad_weights_files(tmp_path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(InputError, match="depth_anything_v2_vits.pth"):
        read_state_dict(missing, "vits")
    text = tmp_path / "notes.pth"
    text.write_text("not a checkpoint")
    with pytest.raises(InputError, match="not a PyTorch state dict.*depth_anything_v2_vits.pth"):
        read_state_dict(text, "vits")
    other = tmp_path / "droid.pth"
    torch.save({"fnet.conv1.weight": torch.zeros(2, 3)}, other)
    with pytest.raises(InputError, match="not a Depth Anything V2 checkpoint.*depth_anything_v2_vits.pth"):
        read_state_dict(other, "vits")
    lst = tmp_path / "list.pth"
    torch.save([torch.zeros(1)], lst)
    with pytest.raises(InputError, match="not a state dict"):
        read_state_dict(lst, "vits")
    # a ViT-S file with --depth-encoder vitb: wrong model size
    with torch.device("meta"):
        shapes = {k: tuple(v.shape) for k, v in DepthAnythingV2("vits").state_dict().items()}
    small = tmp_path / "depth_anything_v2_vits.pth"
    torch.save({k: torch.zeros(s) for k, s in shapes.items()}, small)
    with pytest.raises(InputError, match="ViT-S.*depth_anything_v2_vitb.pth"):
        read_state_dict(small, "vitb")
    # a truncated ViT-S file
    cut = tmp_path / "cut.pth"
    torch.save({k: torch.zeros(s) for k, s in shapes.items() if "depth_head" not in k}, cut)
    with pytest.raises(InputError, match="missing"):
        read_state_dict(cut, "vits")


def test_sam_disp_is_area_mean_normalised():
    torch.manual_seed(0)
    inv = torch.rand(2, 16, 24) + 0.5
    out = sam_disp_from_inverse_depth(inv, (2, 3))
    blocks = inv.reshape(2, 2, 8, 3, 8).mean(dim=(2, 4))
    expected = blocks / blocks.mean(dim=(1, 2), keepdim=True)
    torch.testing.assert_close(out, expected)
    assert torch.allclose(out.mean(dim=(1, 2)), torch.ones(2))


def test_config_checks():
    with torch.device("meta"):
        m = DepthAnythingV2("vits")
    with pytest.raises(InputError):
        DepthAnything(m, "meta", DepthAnythingConfig(input_size=10))


# ----------------------------------------------------------------------------------------------
# the SAM's external depth in the stvo matcher, and `stvo-map run --depth-prior dav2`
# ----------------------------------------------------------------------------------------------
def _small_dav2(seed: int = 0) -> DepthAnything:
    torch.manual_seed(seed)  # random weights: the wiring is under test, not the depth
    return DepthAnything(DepthAnythingV2("vits"), "cpu", DepthAnythingConfig(input_size=70, batch_size=1))


def test_stvo_matcher_feeds_dav2_depth_to_the_sam():
    from stvo.vo.config import STVOMatcherConfig, preset
    from stvo.vo.matchers.stvo import STVOMatcher
    from tests.vo.conftest import run_vo, synthetic

    torch.set_num_threads(1)
    dav2 = _small_dav2()
    seq = synthetic("handheld", frames=8, height=96, width=128)
    m = STVOMatcher(STVOMatcherConfig(weights="", allow_random_init=True), "cpu", depth_prior=dav2)
    seen = []
    hook = m.model.sam.register_forward_pre_hook(lambda mod, a: seen.append(a[0].clone()))
    calls = {"n": 0}
    infer = dav2.infer

    def counting(images, progress=False):
        calls["n"] += len(images)
        return infer(images, progress)

    dav2.infer = counting
    cfg = preset("default", filter_thresh=0.0, keyframe_thresh=0.0, warmup=5, frontend_window=6).override(
        warmup_iters=1, iters1=1, iters2=1, filler_iters=1, max_factors=12)
    try:
        res = run_vo(seq.images, seq.timestamps, seq.intrinsics, matcher=m, config=cfg)
    finally:
        hook.remove()
    kf = res.keyframes
    assert np.isfinite(res.T_wc).all()
    assert calls["n"] == m.n_prior_keyframes >= len(kf)  # once per keyframe, never per frame / update
    h, w = kf.disps.shape[1:]
    expected = sam_disp_from_inverse_depth(torch.from_numpy(infer(kf.images)), (h, w))  # (K, h, w)
    rows = torch.cat(seen)
    rows = rows[~(rows == 1.0).all(dim=(1, 2))]  # the motion filter's constant depth
    assert len(rows) > 0
    dist = (rows[:, None] - expected[None]).abs().amax(dim=(2, 3))  # (rows, K)
    assert (dist.min(dim=1).values < 1e-5).all()  # every SAM input is a keyframe's DAv2 map
    assert (dist.min(dim=0).values < 1e-5).sum() >= 2  # ... of several keyframes


def test_stvo_matcher_depth_prior_needs_a_sam():
    from stvo.net.stvonet import STVOConfig, STVONet
    from stvo.vo.matchers.stvo import STVOMatcher

    with pytest.raises(InputError, match="Spatial Activation Module"):
        STVOMatcher(model=STVONet(STVOConfig.droid_vo()), depth_prior=_small_dav2())


def _run_cli(args, capsys):
    from stvo_map.cli import main

    rc = main(["run", *map(str, args)])
    return rc, capsys.readouterr().err.strip()


def test_run_depth_prior_bad_inputs(shared_data, tmp_path, capsys):
    seq = shared_data / "tartanair" / "P000_320x240"
    base = [seq, "--out", tmp_path / "o", "--max-frames", 12, "--quiet", "--device", "cpu"]
    cases = [
        (["--matcher", "stvo", "--depth-prior", "dav2"], "needs --depth-weights.*depth_anything_v2_vits.pth"),
        (["--matcher", "stvo", "--depth-prior", "dav2", "--depth-weights", tmp_path / "none.pth"],
         "not found.*depth_anything_v2_vits.pth"),
        (["--matcher", "dis", "--depth-prior", "dav2", "--depth-weights", tmp_path / "none.pth"], "stvo matcher"),
        (["--matcher", "stvo", "--depth-weights", tmp_path / "none.pth"], "needs --depth-prior dav2"),
    ]
    text = tmp_path / "depth_anything_v2_vits.pth"
    text.write_text("not a checkpoint")
    cases.append((["--matcher", "stvo", "--depth-prior", "dav2", "--depth-weights", text],
                  "not a PyTorch state dict.*depth_anything_v2_vits.pth"))
    with torch.device("meta"):
        shapes = {k: tuple(v.shape) for k, v in DepthAnythingV2("vits").state_dict().items()}
    vits = tmp_path / "small.pth"
    torch.save({k: torch.zeros(s) for k, s in shapes.items()}, vits)
    cases.append((["--matcher", "stvo", "--depth-prior", "dav2", "--depth-weights", vits, "--depth-encoder", "vitl"],
                  "ViT-S.*depth_anything_v2_vitl.pth"))
    import re

    for extra, pattern in cases:
        rc, err = _run_cli(base + extra, capsys)
        assert rc == 2, (extra, err)
        assert len(err.splitlines()) == 1 and re.search(pattern, err), (extra, err)
    assert not (tmp_path / "o").exists()  # nothing written
