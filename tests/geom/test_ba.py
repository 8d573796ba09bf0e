"""Tests of stvo.geom.ba: exactness of the Schur solve, convergence on an analytic scene,
gradients (gradcheck) and robustness to degenerate input."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stvo.geom import ba, lie
from stvo.geom import projective as P

from ba_scene import camera_rig, ray_cast_depth  # tests/geom is on sys.path (pytest rootdir import)

DT = torch.float64


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Small tensors: one intra-op thread is as fast, and avoids oversubscribing the shared 2 cores."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ----------------------------------------------------------------------------------------------
# problems
# ----------------------------------------------------------------------------------------------
def _random_problem(sim3=False, seed=0, N=4, h=5, w=6, edges=((0, 1), (1, 2), (2, 3), (3, 2), (1, 0), (2, 1), (0, 2))):
    g = torch.Generator().manual_seed(seed)
    poses = lie.exp(0.1 * torch.randn(N, 7 if sim3 else 6, generator=g, dtype=DT))
    disps = 0.4 + 0.5 * torch.rand(N, h, w, generator=g, dtype=DT)
    K = torch.tensor([[1.3 * w, 1.3 * w, (w - 1) / 2, (h - 1) / 2]], dtype=DT).expand(N, 4).contiguous()
    ii = torch.tensor([e[0] for e in edges])
    jj = torch.tensor([e[1] for e in edges])
    E = len(ii)
    targets = P.reproject(poses, disps, K, ii, jj).coords + 0.5 * torch.randn(E, h, w, 2, generator=g, dtype=DT)
    weights = torch.rand(E, h, w, 2, generator=g, dtype=DT)
    eta = 0.01 * torch.rand(N, h, w, generator=g, dtype=DT)
    return poses, disps, K, targets, weights, eta, ii, jj


BASELINE = 0.25  # metres between consecutive cameras of the synthetic rig
OUTLIER_PX = (2.0, 6.0)  # outlier displacement range (pixels at the 30x40 grid)


def _scene_problem(N=5, h=30, w=40, sim3=False, seed=1, outliers=0.0):
    """GT poses/disps of the analytic room, exact targets, and poses/depths perturbed as in issue 4."""
    K = np.array([0.8 * w, 0.8 * w, (w - 1) / 2, (h - 1) / 2])
    T_wc = camera_rig(N, baseline=BASELINE)
    depth = np.stack([ray_cast_depth(T, K, h, w) for T in T_wc])
    assert np.isfinite(depth).all() and depth.min() > 1.0
    poses_gt = lie.from_matrix(torch.tensor(np.linalg.inv(T_wc)), sim3=sim3)
    disps_gt = torch.tensor(1.0 / depth)
    Kt = torch.tensor(K).expand(N, 4).contiguous()
    pairs = [(i, j) for i in range(N) for j in range(N) if i != j and abs(i - j) <= 2]
    ii = torch.tensor([p[0] for p in pairs])
    jj = torch.tensor([p[1] for p in pairs])
    rp = P.reproject(poses_gt, disps_gt, Kt, ii, jj)
    targets = rp.coords
    inside = (targets[..., 0] >= 0) & (targets[..., 0] <= w - 1) & (targets[..., 1] >= 0) & (targets[..., 1] <= h - 1)
    weights = (inside & (rp.valid > 0)).to(DT)[..., None].expand(-1, -1, -1, 2).contiguous()
    rng = np.random.default_rng(seed)
    if outliers > 0:
        bad = torch.tensor(rng.random(targets.shape[:3]) < outliers)
        # gross flow errors: 2..6 px (16..48 px at full resolution) in a random direction
        mag = rng.uniform(OUTLIER_PX[0], OUTLIER_PX[1], targets.shape[:3])
        ang = rng.uniform(0, 2 * np.pi, targets.shape[:3])
        offs = torch.tensor(np.stack([mag * np.cos(ang), mag * np.sin(ang)], -1))
        targets = torch.where(bad[..., None], targets + offs, targets)
        weights = torch.where(bad[..., None], 0.01 * weights, weights)
    # perturb the free poses (2..N-1) by 5 degrees and 10 % of the baseline, in the camera frame
    poses0 = poses_gt.clone()
    for k in range(2, N):
        ax = rng.normal(size=3)
        dt = rng.normal(size=3)
        xi = np.r_[0.1 * BASELINE * dt / np.linalg.norm(dt), np.deg2rad(5.0) * ax / np.linalg.norm(ax)]
        if sim3:
            xi = np.r_[xi, 0.05]
        T_wc_k = lie.mul(lie.inv(poses_gt[k]), lie.exp(torch.tensor(xi)))
        poses0[k] = lie.inv(T_wc_k)
    disps0 = disps_gt / torch.tensor(rng.uniform(0.7, 1.3, size=disps_gt.shape))  # depths +-30 %
    return dict(poses_gt=poses_gt, disps_gt=disps_gt, K=Kt, ii=ii, jj=jj, targets=targets, weights=weights,
                poses0=poses0, disps0=disps0, T_wc=torch.tensor(T_wc))


def _pose_errors(poses_cw, T_wc_gt):
    """Max rotation error (deg) and max camera-centre error (fraction of the baseline)."""
    T = lie.to_matrix(lie.inv(poses_cw))
    if poses_cw.shape[-1] == lie.SIM3_DIM:
        s = poses_cw[:, 7]
        R = T[:, :3, :3] * s[:, None, None]  # inv(Sim3) scales by 1/s
    else:
        R = T[:, :3, :3]
    Rd = R.transpose(1, 2) @ T_wc_gt[:, :3, :3]
    cos = ((Rd.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
    rot = torch.rad2deg(torch.arccos(cos)).max().item()
    trans = ((T[:, :3, 3] - T_wc_gt[:, :3, 3]).norm(dim=-1) / BASELINE).max().item()
    return rot, trans


# ----------------------------------------------------------------------------------------------
# exactness
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("sim3", [False, True])
@pytest.mark.parametrize("t0,t1", [(1, 4), (2, 4), (0, 3)])
def test_schur_step_equals_dense_full_system(sim3, t0, t1):
    poses, disps, K, targets, weights, eta, ii, jj = _random_problem(sim3, seed=t0 + 3 * t1)
    dx, dz, kx = ba.ba_step(poses, disps, K, targets, weights, eta, ii, jj, t0, t1)
    dx_f, dz_f, _ = ba.ba_step(poses, disps, K, targets, weights, eta, ii, jj, t0, t1, solver="full")
    assert (dx - dx_f).norm() <= 1e-8 * dx_f.norm()
    assert (dz - dz_f).norm() <= 1e-8 * dz_f.norm()
    assert dx_f.norm() > 1e-3 and dz_f.norm() > 1e-3


@pytest.mark.parametrize("sim3,t0,t1", [(False, 1, 4), (False, 0, 3), (True, 1, 4)])
def test_schur_step_equals_autograd_normal_equations(sim3, t0, t1):
    """Independent reference: the full system built from autograd Jacobians of the residuals."""
    poses, disps, K, targets, weights, eta, ii, jj = _random_problem(sim3, seed=t0 + 3 * t1, h=4, w=5)
    dx, dz, kx = ba.ba_step(poses, disps, K, targets, weights, eta, ii, jj, t0, t1)
    cfg = ba.BAConfig()
    D = 7 if sim3 else 6
    Pn = t1 - t0
    M, hw = kx.numel(), disps[0].numel()

    def coords_of(x):
        d_pose = torch.cat([torch.zeros(t0, D, dtype=DT), x[: Pn * D].view(Pn, D),
                            torch.zeros(poses.shape[0] - t1, D, dtype=DT)])
        d_disp = torch.zeros_like(disps).index_put((kx,), x[Pn * D:].view(M, *disps.shape[1:]))
        return P.reproject(lie.retr(poses, d_pose), disps + d_disp, K, ii, jj).coords.reshape(-1)

    x0 = torch.zeros(Pn * D + M * hw, dtype=DT)
    J = torch.autograd.functional.jacobian(coords_of, x0, vectorize=True)  # (E*h*w*2, n)
    valid = P.reproject(poses, disps, K, ii, jj).valid
    W = (cfg.weight_scale * valid[..., None] * weights).reshape(-1)
    r = (targets.reshape(-1) - coords_of(x0))
    A = J.T @ (W[:, None] * J)
    b = J.T @ (W * r)
    n_pose = Pn * D
    diag = torch.diagonal(A).clone()
    damp = torch.zeros_like(diag)
    damp[:n_pose] = cfg.ep + cfg.lm * diag[:n_pose]
    damp[n_pose:] = eta[kx].reshape(-1) + cfg.depth_eps
    x = torch.linalg.solve(A + torch.diag(damp), b)
    assert (dx.reshape(-1) - x[:n_pose]).norm() <= 1e-8 * x[:n_pose].norm()
    assert (dz.reshape(-1) - x[n_pose:]).norm() <= 1e-8 * x[n_pose:].norm()


def test_full_system_baseline_iterates_like_schur():
    poses, disps, K, targets, weights, eta, ii, jj = _random_problem(seed=11)
    p1, d1 = ba.dense_ba(poses, disps, K, targets, weights, eta, ii, jj, 1, 4, iters=3)
    p2, d2 = ba.dense_ba_full_system(poses, disps, K, targets, weights, eta, ii, jj, 1, 4, iters=3)
    torch.testing.assert_close(p1, p2, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(d1, d2, rtol=1e-10, atol=1e-10)


# ----------------------------------------------------------------------------------------------
# convergence on the analytic scene
# ----------------------------------------------------------------------------------------------
# Inverse-depth damping used by the convergence tests: DROID's frontend passes 0.2 * eta + 1e-7 with
# eta = 0.01 * softplus(.) ~ 0.007, i.e. about 1e-3.
ETA_FRONTEND = 1e-3


@pytest.mark.parametrize("sim3", [False, True])
def test_converges_to_ground_truth(sim3):
    s = _scene_problem(sim3=sim3)
    N, h, w = s["disps_gt"].shape
    rot0, trans0 = _pose_errors(s["poses0"], s["T_wc"])
    assert rot0 > 4.9 and trans0 > 0.09
    eta = torch.full((N, h, w), ETA_FRONTEND, dtype=DT)
    poses, disps = ba.dense_ba(s["poses0"], s["disps0"], s["K"], s["targets"], s["weights"], eta,
                               s["ii"], s["jj"], 2, N, iters=15)
    rot, trans = _pose_errors(poses, s["T_wc"])
    assert rot < 0.05 and trans < 0.005, (rot, trans)
    # held poses are untouched (they fix the gauge)
    assert torch.equal(poses[:2], s["poses0"][:2])
    # depths of pixels seen in another frame are recovered
    seen = torch.zeros(N, h, w, dtype=torch.bool).index_put((s["ii"],), s["weights"][..., 0] > 0, accumulate=True)
    if sim3:
        # per free Sim3 frame (scale s_k, disp_k / s_k) is a gauge of the joint problem: the
        # metric inverse depth is disp * s_k
        disps = disps * poses[:, 7, None, None]
    rel = ((disps - s["disps_gt"]).abs() / s["disps_gt"])[seen]
    assert rel.median() < 1e-3, rel.median()


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_converges_with_outliers(seed):
    """Plain weighted least squares (as DROID): outliers down-weighted to 0.01 bias the fixed point
    only slightly; the bias grows with the outlier magnitude (measured: ~2 % of the baseline with
    offsets uniform in +-8 px, 0.2-1.3 % with the 2..6 px used here)."""
    s = _scene_problem(outliers=0.3, seed=seed)
    N, h, w = s["disps_gt"].shape
    eta = torch.full((N, h, w), ETA_FRONTEND, dtype=DT)
    poses, _ = ba.dense_ba(s["poses0"], s["disps0"], s["K"], s["targets"], s["weights"], eta,
                           s["ii"], s["jj"], 2, N, iters=15)
    rot, trans = _pose_errors(poses, s["T_wc"])
    assert rot < 0.2 and trans < 0.02, (rot, trans)


def test_heavy_depth_damping_needs_a_fading_schedule():
    """eta acts as a prior on the current (wrong) depths: with a heavy constant damping (0.1) the
    15 iterations stall; letting it fade (config.depth_damping_decay) restores convergence."""
    s = _scene_problem(seed=1, h=21, w=28)
    N, h, w = s["disps_gt"].shape
    eta = torch.full((N, h, w), 0.1, dtype=DT)
    args = (s["K"], s["targets"], s["weights"], eta, s["ii"], s["jj"], 2, N)
    p_const, _ = ba.dense_ba(s["poses0"], s["disps0"], *args, iters=15)
    p_fade, _ = ba.dense_ba(s["poses0"], s["disps0"], *args, iters=15, config=ba.BAConfig(depth_damping_decay=0.5))
    rot_c, trans_c = _pose_errors(p_const, s["T_wc"])
    rot_f, trans_f = _pose_errors(p_fade, s["T_wc"])
    assert rot_f < 0.05 and trans_f < 0.005, (rot_f, trans_f)
    assert rot_c > 10 * rot_f and trans_c > 10 * trans_f


def test_motion_only_ba_recovers_poses_with_known_depth():
    s = _scene_problem(seed=3)
    N = s["disps_gt"].shape[0]
    poses = ba.motion_only_ba(s["poses0"], s["disps_gt"], s["K"], s["targets"], s["weights"],
                              s["ii"], s["jj"], 2, N, iters=8)
    rot, trans = _pose_errors(poses, s["T_wc"])
    assert rot < 1e-3 and trans < 1e-4, (rot, trans)
    assert torch.equal(poses[:2], s["poses0"][:2])


# ----------------------------------------------------------------------------------------------
# gradients
# ----------------------------------------------------------------------------------------------
def test_gradcheck_one_step_wrt_targets_weights_eta():
    poses, disps, K, targets, weights, eta, ii, jj = _random_problem(
        N=3, h=3, w=4, seed=5, edges=((0, 1), (1, 2), (2, 0), (1, 0))
    )
    targets = targets.clone().requires_grad_(True)
    weights = (0.2 + weights).clone().requires_grad_(True)
    eta = eta.clone().requires_grad_(True)

    def step(tg, wt, et):
        p, d = ba.dense_ba(poses, disps, K, tg, wt, et, ii, jj, 1, 3, iters=1)
        return p, d

    # fast mode checks v^T J u for random u, v against finite differences (all inputs at once)
    assert torch.autograd.gradcheck(step, (targets, weights, eta), eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)
    # and the full Jacobian w.r.t. the damping
    assert torch.autograd.gradcheck(lambda et: step(targets.detach(), weights.detach(), et), (eta,),
                                    eps=1e-6, atol=1e-6, rtol=1e-4)


def test_full_gradcheck_one_step_all_inputs_tiny():
    """Full (non-fast) gradcheck of every Jacobian entry w.r.t. targets, weights and eta at once,
    on a problem small enough for it: 3 frames, 3x4 pixels, 2 edges (132 inputs, 57 outputs)."""
    poses, disps, K, targets, weights, eta, ii, jj = _random_problem(N=3, h=3, w=4, seed=7, edges=((0, 1), (2, 1)))
    targets = targets.clone().requires_grad_(True)
    weights = (0.2 + weights).clone().requires_grad_(True)
    eta = eta.clone().requires_grad_(True)

    def step(tg, wt, et):
        return ba.dense_ba(poses, disps, K, tg, wt, et, ii, jj, 1, 3, iters=1)

    p, d = step(targets, weights, eta)
    g = torch.autograd.grad((p.sum() + d.sum()), (targets, weights, eta))
    assert all(x.abs().sum() > 0 for x in g)  # every input matters: the check is not vacuous
    assert torch.autograd.gradcheck(step, (targets, weights, eta), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradients_flow_through_iterations():
    s = _scene_problem(N=4, h=12, w=16, seed=4)
    N, h, w = s["disps_gt"].shape
    targets = s["targets"].clone().requires_grad_(True)
    weights = s["weights"].clone().requires_grad_(True)
    eta = torch.full((N, h, w), ETA_FRONTEND, dtype=DT, requires_grad=True)
    poses, disps = ba.dense_ba(s["poses0"], s["disps0"], s["K"], targets, weights, eta, s["ii"], s["jj"], 2, N,
                               iters=3)
    loss = lie.log(lie.mul(poses, lie.inv(s["poses_gt"]))).norm() + (disps - s["disps_gt"]).abs().mean()
    loss.backward()
    for g in (targets.grad, weights.grad, eta.grad):
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0


# ----------------------------------------------------------------------------------------------
# robustness
# ----------------------------------------------------------------------------------------------
def _finite(*ts):
    return all(bool(torch.isfinite(t).all()) for t in ts)


def test_edges_touching_no_free_pose():
    poses, disps, K, targets, weights, eta, ii, jj = _random_problem(N=5, seed=6)
    # edges among frames 0..3 only, free window [4, 5): the free pose is in no edge
    p, d = ba.dense_ba(poses, disps, K, targets, weights, eta, ii, jj, 4, 5, iters=2)
    assert _finite(p, d) and torch.equal(p, poses)
    assert not torch.equal(d, disps)  # the depths still move
    # empty window
    p, d = ba.dense_ba(poses, disps, K, targets, weights, eta, ii, jj, 2, 2, iters=2)
    assert _finite(p, d) and torch.equal(p, poses)
    pm = ba.motion_only_ba(poses, disps, K, targets, weights, ii, jj, 4, 5, iters=2)
    assert torch.equal(pm, poses)


def test_zero_weights_give_zero_step():
    poses, disps, K, targets, weights, eta, ii, jj = _random_problem(seed=7)
    p, d = ba.dense_ba(poses, disps, K, targets, torch.zeros_like(weights), eta, ii, jj, 1, 4, iters=2)
    assert _finite(p, d)
    torch.testing.assert_close(p, poses, rtol=0, atol=1e-15)
    torch.testing.assert_close(d, disps, rtol=0, atol=1e-15)


def test_singular_system_falls_back_to_zero_step():
    poses, disps, K, targets, weights, eta, ii, jj = _random_problem(seed=8)
    cfg = ba.BAConfig(ep=0.0, lm=0.0)  # no damping: with zero weights S = 0 exactly
    p, d = ba.dense_ba(poses, disps, K, targets, torch.zeros_like(weights), torch.zeros_like(eta), ii, jj, 1, 4,
                       iters=2, config=cfg)
    assert _finite(p, d) and torch.equal(p, poses)
    dx, _, _ = ba.ba_step(poses, disps, K, targets, torch.zeros_like(weights), eta, ii, jj, 1, 4, config=cfg)
    assert torch.equal(dx, torch.zeros_like(dx))
    # a rank-deficient pose block (one pixel observed): undamped normal equations are singular
    w1 = torch.zeros_like(weights)
    w1[:, 0, 0] = 1.0
    p, d = ba.dense_ba(poses, disps, K, targets, w1, eta, ii, jj, 1, 4, iters=2, config=cfg)
    assert _finite(p, d)
    pm = ba.motion_only_ba(poses, disps, K, targets, w1, ii, jj, 1, 4, iters=2, config=cfg)
    assert _finite(pm)


def test_nan_targets_are_masked_not_propagated():
    poses, disps, K, targets, weights, eta, ii, jj = _random_problem(seed=9)
    bad = torch.zeros(targets.shape[:3], dtype=torch.bool)
    bad[0, 1, 2] = bad[3, 0, 0] = bad[5, 4, 5] = True
    t_nan = targets.clone()
    t_nan[bad] = float("nan")
    t_nan[2, 2, 2, 0] = float("inf")
    bad[2, 2, 2] = True
    w_nan = weights.clone()
    w_nan[1, 1, 1, 1] = float("nan")
    p, d = ba.dense_ba(poses, disps, K, t_nan, w_nan, eta, ii, jj, 1, 4, iters=2)
    assert _finite(p, d)
    # same result as giving those pixels zero weight
    w_ref = weights.clone()
    w_ref[bad] = 0.0
    w_ref[1, 1, 1, 1] = 0.0
    p_ref, d_ref = ba.dense_ba(poses, disps, K, targets, w_ref, eta, ii, jj, 1, 4, iters=2)
    torch.testing.assert_close(p, p_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(d, d_ref, rtol=1e-12, atol=1e-12)
    # the gradient w.r.t. the targets is finite too
    tg = t_nan.clone().requires_grad_(True)
    p, d = ba.dense_ba(poses, disps, K, tg, w_nan, eta, ii, jj, 1, 4, iters=1)
    (p.sum() + d.sum()).backward()
    assert _finite(tg.grad) and tg.grad[bad].abs().max() == 0


def test_inverse_depth_clamp_and_untouched_frames():
    poses, disps, K, targets, weights, eta, ii, jj = _random_problem(seed=10)
    # a huge depth step towards negative inverse depth is clamped at DROID's 0.001
    far = targets.clone()
    far[..., 0] = far[..., 0] + 50.0
    _, d = ba.dense_ba(poses, disps, K, far, weights, torch.zeros_like(eta), ii, jj, 4, 4, iters=3)
    assert d.min() >= ba.BAConfig().min_disp
    # frames that are no edge source keep their depths
    ii2, jj2 = torch.tensor([0, 1]), torch.tensor([1, 2])
    _, d = ba.dense_ba(poses, disps, K, targets[:2], weights[:2], eta, ii2, jj2, 1, 4, iters=1)
    assert torch.equal(d[2:], disps[2:]) and not torch.equal(d[:2], disps[:2])


def test_edge_indices_any_integer_type_list_or_device():
    """ii / jj as int64 or int32 tensors, numpy arrays or lists: bit-identical results (as documented)."""
    poses, disps, K, targets, weights, eta, ii, jj = _random_problem(seed=13, N=3, h=3, w=4,
                                                                     edges=((0, 1), (1, 2), (2, 0)))
    ref_p, ref_d = ba.dense_ba(poses, disps, K, targets, weights, eta, ii, jj, 1, 3, iters=1)
    ref_m = ba.motion_only_ba(poses, disps, K, targets, weights, ii, jj, 1, 3, iters=1)
    ref_dx, ref_dz, _ = ba.ba_step(poses, disps, K, targets, weights, eta, ii, jj, 1, 3)
    assert not torch.equal(ref_p, poses) and not torch.equal(ref_m, poses)
    variants = [(ii.int(), jj.int()), (ii.tolist(), jj.tolist()), (ii.numpy().astype(np.int32), jj.numpy()),
                (ii.to(torch.int16), jj.to(torch.uint8))]
    for a, b in variants:
        p, d = ba.dense_ba(poses, disps, K, targets, weights, eta, a, b, 1, 3, iters=1)
        assert torch.equal(p, ref_p) and torch.equal(d, ref_d), type(a)
        assert torch.equal(ba.motion_only_ba(poses, disps, K, targets, weights, a, b, 1, 3, iters=1), ref_m)
        dx, dz, _ = ba.ba_step(poses, disps, K, targets, weights, eta, a, b, 1, 3)
        assert torch.equal(dx, ref_dx) and torch.equal(dz, ref_dz)
    with pytest.raises(TypeError, match="ii must hold integer indices"):
        ba.dense_ba(poses, disps, K, targets, weights, eta, ii.double(), jj, 1, 3)
    with pytest.raises(TypeError, match="jj must hold integer indices"):
        ba.motion_only_ba(poses, disps, K, targets, weights, ii, jj.bool(), 1, 3)
    # indices follow the poses' device (CUDA poses with CPU indices); the meta device stands in here
    moved = ba._as_index(ii.int(), "ii", torch.device("meta"))
    assert moved.device.type == "meta" and moved.dtype == torch.long and moved.shape == ii.shape


def test_bad_shapes_raise():
    poses, disps, K, targets, weights, eta, ii, jj = _random_problem(seed=12)
    with pytest.raises(ValueError, match="targets"):
        ba.dense_ba(poses, disps, K, targets[:, :-1], weights, eta, ii, jj, 1, 4)
    with pytest.raises(ValueError, match="eta"):
        ba.dense_ba(poses, disps, K, targets, weights, eta[:2], ii, jj, 1, 4)
