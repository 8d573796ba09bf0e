"""The compiled correlation lookup (stvo/net/_corr_c.c) against the torch path of window_lookup."""
import pytest
import torch

from stvo.net import corr as corr_mod
from stvo.net.corr import CorrPyramid, OnDemandCorr, coords_grid, window_lookup


def _volume_and_coords(e: int, h: int, w: int, levels: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    f1, f2 = torch.randn(e, 16, h, w, generator=g), torch.randn(e, 16, h, w, generator=g)
    pyr = CorrPyramid(f1, f2, num_levels=levels, radius=3)
    # inside, near the border (partial windows) and far outside the target frame, fractional
    base = coords_grid(h, w).expand(e, h, w, 2)
    coords = base + torch.randn(e, h, w, 2, generator=g) * torch.tensor([w / 2.0, h / 2.0])
    coords[0, 0, 0] = torch.tensor([-1e12, 3.5])  # far outside: zeros
    coords[0, 0, 1] = torch.tensor([w - 0.25, -2.75])  # partly outside
    return pyr, coords.reshape(-1, 2).contiguous()


@pytest.mark.parametrize("radius,levels", [(3, 4), (1, 2), (4, 3)])
def test_compiled_lookup_equals_torch_bit_for_bit(radius, levels):
    pyr, coords = _volume_and_coords(3, 12, 16, levels, seed=radius)
    ref = window_lookup(pyr.volume, pyr.sizes, coords, radius, impl="torch")
    out = window_lookup(pyr.volume, pyr.sizes, coords, radius, impl="c")
    assert out.shape == ref.shape == (coords.shape[0], levels, 2 * radius + 1, 2 * radius + 1)
    assert torch.equal(out, ref)
    assert bool((out[0] == 0).all())  # the far-outside window: every corner outside -> 0
    assert float(out.abs().sum()) > 0


def test_compiled_lookup_nan_coordinate_gives_nan_window_as_torch():
    pyr, coords = _volume_and_coords(1, 8, 8, 2, seed=0)
    coords[5] = float("nan")
    ref = window_lookup(pyr.volume, pyr.sizes, coords, 3, impl="torch")
    out = window_lookup(pyr.volume, pyr.sizes, coords, 3, impl="c")
    assert bool(torch.isnan(out[5]).all()) and bool(torch.isnan(ref[5]).all())
    keep = torch.arange(coords.shape[0]) != 5
    assert torch.equal(out[keep], ref[keep])


def test_auto_lookup_uses_torch_when_a_gradient_is_needed():
    """Training looks up with autograd: the auto choice must keep the graph (the C loop has no backward)."""
    f1 = torch.randn(2, 8, 8, 10, requires_grad=True)
    f2 = torch.randn(2, 8, 8, 10)
    coords = (coords_grid(8, 10).expand(2, 8, 10, 2) + 0.3).contiguous()
    out = CorrPyramid(f1, f2, num_levels=2, radius=2)(coords)
    out.square().sum().backward()
    assert f1.grad is not None and float(f1.grad.abs().sum()) > 0
    with torch.no_grad():  # without autograd the auto choice is the C loop: the same values
        again = CorrPyramid(f1, f2, num_levels=2, radius=2)(coords)
    assert torch.equal(again, out.detach())


def test_compiled_pyramid_lookup_matches_on_demand_correlation():
    """The VO's cached-volume lookup (C) against the memory-light one, which never builds the volume."""
    g = torch.Generator().manual_seed(3)
    fmaps = torch.randn(3, 32, 15, 20, generator=g)
    ii, jj = torch.tensor([0, 1, 2, 0]), torch.tensor([1, 2, 0, 2])
    coords = coords_grid(15, 20).expand(4, 15, 20, 2) + torch.randn(4, 15, 20, 2, generator=g) * 3
    with torch.no_grad():
        fast = CorrPyramid.from_frames(fmaps, ii, jj)(coords)
        light = OnDemandCorr(fmaps)(coords, ii, jj)
    torch.testing.assert_close(fast, light, atol=1e-4, rtol=1e-4)


def test_lookup_impl_checks():
    pyr, coords = _volume_and_coords(1, 8, 8, 2, seed=1)
    with pytest.raises(ValueError, match="impl"):
        window_lookup(pyr.volume, pyr.sizes, coords, 3, impl="cuda")
    with pytest.raises(ValueError, match="float32"):
        window_lookup(pyr.volume.double(), pyr.sizes, coords.double(), 3, impl="c")
    with pytest.raises(ValueError, match="level sizes"):  # sizes that do not tile the volume's rows
        corr_mod._CORR_C.window_lookup(pyr.volume.numpy(), coords.numpy(), torch.tensor([[8, 8], [2, 2]]).numpy(),
                                       coords.shape[0], pyr.volume.shape[1], 2, 3,
                                       torch.empty(coords.shape[0], 2, 7, 7).numpy())


def test_compiled_lookup_split_over_threads_gives_the_same_bits():
    pyr, coords = _volume_and_coords(4, 30, 40, 4, seed=5)  # 4,800 pixels: two threads' share each
    one = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        single = window_lookup(pyr.volume, pyr.sizes, coords, 3, impl="c")
        torch.set_num_threads(2)
        split = window_lookup(pyr.volume, pyr.sizes, coords, 3, impl="c")
    finally:
        torch.set_num_threads(one)
    assert torch.equal(single, split)
    assert torch.equal(split, window_lookup(pyr.volume, pyr.sizes, coords, 3, impl="torch"))
