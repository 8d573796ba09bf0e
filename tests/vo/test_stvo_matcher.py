"""The ``stvo`` network matcher end to end (untrained weights: no accuracy bar, no NaN, every frame posed)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stvo.data.frame import Frame
from stvo.errors import InputError
from stvo.vo.config import STVOMatcherConfig, preset
from stvo.vo.matchers.stvo import STVOMatcher
from stvo.vo.dense.odometry import VisualOdometry
from tests.vo.conftest import run_vo, synthetic

FRAMES = 10


def _untrained_config():
    # an untrained network predicts ~zero flow revisions: with DROID's motion filter nothing would
    # become a keyframe; accept every frame (filter 0) and never remove keyframes to exercise the
    # full frontend (init, sliding window, archiving, filler).
    return preset("default", filter_thresh=0.0, keyframe_thresh=0.0, warmup=6, frontend_window=8, refine__enabled=False)


def _check(res, n):
    assert res.T_wc.shape == (n, 4, 4) and np.isfinite(res.T_wc).all()
    kf = res.keyframes
    for name in ("disps", "disps_up", "confidence"):
        assert np.isfinite(getattr(kf, name)).all(), name
    assert kf.disps_up.shape[1:] == (96, 128)


# The cheap end-to-end variant of the four synthetic trajectories: a few updates per keyframe
# (an untrained network's revisions carry no information; the test checks that the machinery -
# init, sliding window, archiving, filler, TPM state bookkeeping - stays finite and poses every frame).
SMOKE_FRAMES = 12
SMOKE_ITERS = {"warmup_iters": 2, "iters1": 1, "iters2": 1, "filler_iters": 2, "max_factors": 16}


@pytest.mark.parametrize("trajectory", ["handheld", "forward", "rotation", "pause"])
def test_stvo_matcher_runs_every_synthetic_trajectory(trajectory):
    seq = synthetic(trajectory, frames=SMOKE_FRAMES, height=96, width=128)
    m = STVOMatcher(STVOMatcherConfig(weights="", allow_random_init=True), "cpu")
    cfg = _untrained_config().override(**SMOKE_ITERS)
    vo = VisualOdometry(cfg, m, "cpu", intrinsics=seq.intrinsics)
    for k, (t, im) in enumerate(zip(seq.timestamps, seq.images)):
        vo.track(Frame(float(t), im, seq.intrinsics, index=k, source_index=k))
    # the TPM motion states live in the window and follow its slots (at most one per slot)
    assert vo.window.slot_states is not None and 0 < len(vo.window.slot_states) <= vo.window.n
    res = vo.finish()
    assert vo.window.slot_states is None  # every slot archived
    _check(res, SMOKE_FRAMES)
    assert len(res.keyframes) >= cfg.warmup


@pytest.mark.shared_data
def test_stvo_matcher_with_droid_reference_weights(shared_reference):
    seq = synthetic("handheld", frames=FRAMES, height=96, width=128)
    m = STVOMatcher(STVOMatcherConfig(weights=str(shared_reference / "droidnet_seed0_state_dict.pt")), "cpu")
    assert m.load_report is not None and m.weights_path.endswith("droidnet_seed0_state_dict.pt")
    res = run_vo(seq.images, seq.timestamps, seq.intrinsics, matcher=m, config=_untrained_config())
    _check(res, FRAMES)


def test_stvo_matcher_missing_weights(tmp_path):
    """No weights file: a clear InputError unless random initialisation is explicitly allowed
    (the random network itself runs end to end in test_stvo_matcher_runs_every_synthetic_trajectory)."""
    m = STVOMatcher(STVOMatcherConfig(weights=str(tmp_path / "none.pth"), allow_random_init=True), "cpu")
    assert m.weights_path is None and m.load_report is None
    with pytest.raises(InputError, match="weights not found"):
        STVOMatcher(STVOMatcherConfig(weights=str(tmp_path / "none.pth")), "cpu")
    with pytest.raises(InputError, match="--matcher dis"):
        STVOMatcher(STVOMatcherConfig(), "cpu", weights=str(tmp_path / "none.pth"))


def test_cached_volumes_match_on_demand_lookup():
    """Edges that keep DROID's all-pairs pyramid give the same update as the memory-light lookup,
    also after the graph drops and reorders edges (the cached volumes follow their edges)."""
    seq = synthetic("handheld", frames=4, height=96, width=128)
    # float32: the two lookups agree to float rounding (1.5e-5 on these random features), which a
    # random network in bfloat16 amplifies to 2e-3 in the targets
    cached = STVOMatcher(STVOMatcherConfig(weights="", allow_random_init=True, precision="fp32"), "cpu")
    light = STVOMatcher(STVOMatcherConfig(weights="", allow_random_init=True, corr_cache_mb=0.0, precision="fp32"), "cpu")
    assert cached.caches_volumes(12, 16) and not light.caches_volumes(12, 16)
    data = [cached.prepare(im, k) for k, im in enumerate(seq.images)]
    ii, jj = torch.tensor([0, 1, 2, 3, 1]), torch.tensor([1, 0, 3, 2, 3])
    s_c, s_l = cached.init_edges(data, ii, jj), light.init_edges(data, ii, jj)
    # the 4 levels 12x16, 6x8, 3x4, 1x2 side by side per source pixel
    assert "corr" in s_c and "corr" not in s_l and s_c["corr"].shape == (5, 12 * 16, 12 * 16 + 6 * 8 + 3 * 4 + 1 * 2)
    # a subset in a new order, as after removals / renumbering
    keep = torch.tensor([4, 0, 2])
    s_c = {k: v[keep] for k, v in s_c.items()}
    s_l = {k: v[keep] for k, v in s_l.items()}
    ii, jj = ii[keep], jj[keep]
    g = torch.Generator().manual_seed(1)
    coords1 = torch.stack(torch.meshgrid(torch.arange(16.0), torch.arange(12.0), indexing="xy"), -1)
    coords1 = coords1[None].expand(3, 12, 16, 2) + 3.0 * torch.randn(3, 12, 16, 2, generator=g)
    valid = torch.ones(3, 12, 16)
    out_c = cached.step(s_c, data, ii, jj, coords1, valid, temporal=False)
    out_l = light.step(s_l, data, ii, jj, coords1, valid, temporal=False)
    assert torch.allclose(out_c.targets, out_l.targets, atol=1e-4)
    assert torch.allclose(out_c.weights, out_l.weights, atol=1e-4)
    assert torch.equal(out_c.state["corr"], s_c["corr"])


def _shifted_pair(dx: int, dy: int, seed: int = 0):
    """Two 96x128 crops of one smooth random texture, the second ``(dx, dy)`` pixels further on:
    the content moves by ``(-dx, -dy)``, a mean flow of ``hypot(dx, dy) / 8`` grid pixels."""
    rng = np.random.default_rng(seed)
    import cv2
    big = cv2.GaussianBlur((rng.random((160, 200)) * 255).astype(np.uint8), (0, 0), 2.0)
    big = cv2.normalize(big, None, 0, 255, cv2.NORM_MINMAX)
    ref = big[20:116, 20:148]
    new = big[20 + dy:116 + dy, 20 + dx:148 + dx]
    return np.repeat(ref[..., None], 3, -1), np.repeat(new[..., None], 3, -1)


def test_motion_filter_by_tracked_dis_flow_measures_the_shift():
    from stvo.vo.matchers.dis_motion import TrackedDISMotion

    torch.manual_seed(0)
    m = STVOMatcher(STVOMatcherConfig(allow_random_init=True, weights="", motion="dis"))
    ref, new = _shifted_pair(12, 4)
    truth = np.hypot(12, 4) / 8
    got = m.motion(m.prepare(ref, 0), m.prepare(new, 1))
    assert got == pytest.approx(truth, rel=0.05)
    # tracked: the next frame starts from the last flow and still measures the full shift from the keyframe
    _, far = _shifted_pair(20, 6)
    assert m.motion(m.prepare(ref, 0), m.prepare(far, 2)) == pytest.approx(np.hypot(20, 6) / 8, rel=0.05)
    assert m._dis_motion.flow_calls == 2
    # the network's own measurement (DROID) is another number; a pending frame keeps its grey image
    net = STVOMatcher(STVOMatcherConfig(allow_random_init=True, weights="", motion="network"))
    assert np.isfinite(net.motion(net.prepare(ref, 0), net.prepare(new, 1)))
    assert "gray" not in net.prepare(ref, 0)
    packed = m.unpack(m.pack(m.prepare(new, 1)))
    assert np.array_equal(packed["gray"], new[..., 0])
    with pytest.raises(ValueError):
        TrackedDISMotion("slow")


def test_stvo_motion_option_is_validated():
    with pytest.raises(InputError, match="stvo.motion"):
        preset("default", stvo__motion="both")
    assert preset("droid").stvo.motion == "network"
    assert preset("default").stvo.motion == "dis"


def test_stvo_matcher_initialises_at_termination_with_the_shipped_checkpoint():
    """Fewer keyframes than ``warmup`` when the stream ends: finish() promotes pending frames to
    keyframes and initialises then. The network's pending frames keep only their matching features,
    so a promoted slot must get its context (``net`` / ``inp``) again (it crashed with KeyError 'net')."""
    from stvo.vo.config import DEFAULT_STVO_CHECKPOINT

    frames = 16
    seq = synthetic("handheld", frames=frames, height=96, width=128)
    # the DIS motion filter: which frames become keyframes does not depend on the checkpoint's weights;
    # 0.3 (1/8 px) keeps a few of the 16 frames, fewer than warmup=12, at least min_init_keyframes
    cfg = preset("default", warmup=12, filter_thresh=0.3, stvo__motion="dis", refine__enabled=False, **SMOKE_ITERS)
    m = STVOMatcher(cfg.stvo, "cpu", weights=DEFAULT_STVO_CHECKPOINT)
    vo = VisualOdometry(cfg, m, "cpu", intrinsics=seq.intrinsics)
    for k, (t, im) in enumerate(zip(seq.timestamps, seq.images)):
        vo.track(Frame(float(t), im, seq.intrinsics, index=k, source_index=k))
    n_kf = vo.window.n
    assert not vo.frontend.initialized and cfg.min_init_keyframes <= n_kf < cfg.warmup
    res = vo.finish()
    assert any("initialised with them and" in w for w in res.warnings)
    assert len(res.keyframes) > n_kf  # pending frames were promoted
    _check(res, frames)


def _warm_matcher(**kw):
    torch.manual_seed(0)
    return STVOMatcher(STVOMatcherConfig(allow_random_init=True, weights="", precision="fp32", warm_start="dis", **kw))


def test_warm_start_begins_at_the_dis_flow():
    """``warm_start="dis"``: before any update (the lookup of the first one) a new edge starts at the
    dis matcher's targets for the same pair, which on a pure shift are the shift; cells without a
    reliable DIS pixel keep the induced flow; after ``warm_updates`` updates the edge
    starts at the induced flow again (DROID), and nothing carries gradients."""
    from stvo.geom.projective import coords_grid
    from stvo.vo.matchers.dis import DISMatcher

    dx, dy = 12, 4
    ref, new = _shifted_pair(dx, dy)
    m = _warm_matcher(warm_updates=1)
    data = [m.prepare(ref, 0), m.prepare(new, 1)]
    ii, jj = torch.tensor([0]), torch.tensor([1])
    state = m.init_edges(data, ii, jj)
    coords1 = coords_grid(12, 16)[None].clone()  # identity: the induced flow of a new keyframe at the last pose
    start, prev = m.start_coords(state, coords1, coords1.clone())
    dis = DISMatcher(m._warm.cfg)
    dd = [dis.prepare(ref, 0), dis.prepare(new, 1)]
    ref_t = dis.init_edges(dd, ii, jj)
    ok = ref_t["base_weight"].amax(-1) > 0
    assert ok.float().mean() > 0.5
    assert torch.equal(start[ok], ref_t["target"][ok]) and torch.equal(start[~ok], coords1[~ok])
    # the previous target of a warm cell is the induced flow: the motion input's second half is
    # coords1 - target_dis (how far the geometry is from DIS), as STVONet.forward trains it
    prev_in = coords1.clone() + 0.5
    _, prev = m.start_coords(state, coords1, prev_in)
    assert torch.equal(prev[ok], coords1[ok]) and torch.equal(prev[~ok], prev_in[~ok])
    # the content moves by (-dx, -dy): interior cells start at that flow (1/8 pixels)
    flow = (start - coords1)[0, 3:-3, 3:-3]
    assert torch.allclose(flow.mean(dim=(0, 1)), torch.tensor([-dx / 8, -dy / 8]), atol=0.05)
    out = m.step(state, data, ii, jj, coords1, torch.ones(1, 12, 16), temporal=False)
    assert int(out.state["warm_left"][0]) == 0
    again, _ = m.start_coords(out.state, coords1, coords1)
    assert torch.equal(again, coords1)
    for t in (out.targets, out.weights, out.state["net"], out.eta):
        assert not t.requires_grad and t.grad_fn is None
    assert not any(p.requires_grad for p in m.model.parameters())
    # without the warm start: the induced flow, and no warm state
    cold = STVOMatcher(STVOMatcherConfig(allow_random_init=True, weights="", precision="fp32"))
    cs = cold.init_edges([cold.prepare(ref, 0), cold.prepare(new, 1)], ii, jj)
    assert "warm_target" not in cs and cold.start_coords(cs, coords1)[0] is coords1


def test_warm_start_keeps_the_keyframe_choice_and_takes_the_dis_schedule():
    """The motion filter measures the same tracked DIS flow with and without the warm start (the
    same keyframes); the warm start's frontend schedule is the dis matcher's (``warm_schedule``)."""
    from stvo.vo.matchers.dis import DISMatcher

    ref, new = _shifted_pair(12, 4)
    _, far = _shifted_pair(20, 6)
    m, plain = _warm_matcher(), STVOMatcher(STVOMatcherConfig(allow_random_init=True, weights="", motion="dis"))
    for a in (m, plain):
        a.kf = a.prepare(ref, 0)
    got = [m.motion(m.kf, m.prepare(x, k)) for k, x in ((1, new), (2, far))]
    want = [plain.motion(plain.kf, plain.prepare(x, k)) for k, x in ((1, new), (2, far))]
    assert got == want
    assert m.schedule == DISMatcher.schedule and plain.schedule.prealign_iters == 0
    assert _warm_matcher(warm_schedule=False).schedule == plain.schedule  # the lookups only: DROID's schedule
    with pytest.raises(InputError, match="warm_start"):
        preset("default", stvo__warm_start="raft")
    with pytest.raises(InputError, match="warm_updates"):
        preset("default", stvo__warm_updates=-1)


def test_warm_start_every_update_and_auto(tmp_path):
    """``warm_updates=0`` keeps every update of an edge warm; ``warm_start="auto"`` starts weights
    trained on warm clips (training config ``data.warm_prob`` > 0) at the DIS flow and the others,
    or a model passed in, at DROID's state."""
    from stvo.geom.projective import coords_grid
    from stvo.net.checkpoint import save_checkpoint

    ref, new = _shifted_pair(12, 4)
    m = _warm_matcher()  # warm_updates default 0: every update
    data = [m.prepare(ref, 0), m.prepare(new, 1)]
    ii, jj = torch.tensor([0]), torch.tensor([1])
    state = m.init_edges(data, ii, jj)
    coords1 = coords_grid(12, 16)[None].clone()
    for _ in range(30):  # more than an edge's life (max_age 25)
        out = m.step(state, data, ii, jj, coords1, torch.ones(1, 12, 16), temporal=False)
        state = out.state
    start, _ = m.start_coords(state, coords1, coords1)
    ok = state["warm_ok"]
    assert ok.any() and torch.equal(start[ok], state["warm_target"][ok])

    model = m.model
    paths = {}
    for name, wp in (("warm", 0.8), ("droid", 0.0)):
        paths[name] = tmp_path / f"{name}.pth"
        save_checkpoint(paths[name], model, extra={"train": {"config": {"data": {"warm_prob": wp}}}})
    auto = lambda **kw: STVOMatcher(STVOMatcherConfig(precision="fp32", **kw))
    assert auto(weights=str(paths["warm"])).warm_start == "dis"
    assert auto(weights=str(paths["warm"]))._warm is not None
    assert auto(weights=str(paths["droid"])).warm_start == "none"
    assert auto(weights=str(paths["warm"]), warm_start="none")._warm is None
    assert STVOMatcher(STVOMatcherConfig(precision="fp32"), model=model).warm_start == "none"


def test_warm_started_stvo_matcher_poses_every_frame():
    """The warm start end to end (initialisation with consecutive edges first, pre-alignment, the
    sliding window, the filler's edges from pending frames): every frame posed, all finite."""
    seq = synthetic("forward", frames=SMOKE_FRAMES, height=96, width=128)
    m = _warm_matcher()
    cfg = _untrained_config().override(**SMOKE_ITERS)
    vo = VisualOdometry(cfg, m, "cpu", intrinsics=seq.intrinsics)
    for k, (t, im) in enumerate(zip(seq.timestamps, seq.images)):
        vo.track(Frame(float(t), im, seq.intrinsics, index=k, source_index=k))
    res = vo.finish()
    _check(res, SMOKE_FRAMES)
    assert m._warm.flow_calls > 0
