"""Sparse point bundle adjustment (stvo.geom.point_ba) on a synthetic scene with known poses and points."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stvo.geom.point_ba import (RelativePosePrior, _prior_terms, point_ba, point_ba_vce, reprojection, se3_exp,
                                   se3_log)
from tests.geom.point_scene import K, point_scene


def _scene(n_frames=25, n_points=500, seed=0):
    """World-to-camera poses, points and every visible point's exact observation, flattened."""
    T_wc, X, views, rng = point_scene(n_frames, n_points, seed)
    f = np.concatenate([np.full(len(ids), k) for k, (ids, _, _) in enumerate(views)])
    p = np.concatenate([ids for ids, _, _ in views])
    uv = np.concatenate([uv for _, uv, _ in views])
    return np.linalg.inv(T_wc), X, f, p, uv, rng


def test_se3_exp_rotation_matches_scipy_and_small_angle_is_continuous():
    xi = np.array([[0.3, -0.2, 0.5, 1.0, 2.0, -1.0], [1e-10, 0, 0, 0.1, 0, 0]])
    T = se3_exp(xi)
    np.testing.assert_allclose(T[:, :3, :3], Rotation.from_rotvec(xi[:, :3]).as_matrix(), atol=1e-12)
    # translation: V v with V = sum_n W^n / (n+1)!  (series, to high order)
    w = xi[0, :3]
    Wm = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    V, term = np.eye(3), np.eye(3)
    for n in range(1, 25):
        term = term @ Wm / (n + 1)
        V = V + term
    np.testing.assert_allclose(T[0, :3, 3], V @ xi[0, 3:], atol=1e-12)
    np.testing.assert_allclose(T[1, :3, 3], xi[1, 3:], atol=1e-9)


def test_noise_free_observations_recover_the_true_poses_from_a_perturbed_start():
    T_cw, X, f, p, uv, rng = _scene()
    T0 = se3_exp(rng.normal(0, 0.01, (len(T_cw), 6))) @ T_cw
    T0[:2] = T_cw[:2]  # two fixed poses fix the gauge including the scale
    X0 = X + rng.normal(0, 0.1, X.shape)
    assert np.abs(reprojection(T0, X0, f, p, uv, K)[0]).max() > 5.0
    res = point_ba(T0, X0, f, p, uv, K, fixed=[0, 1], iterations=50)
    assert res.rms_px[1] < 1e-6
    np.testing.assert_allclose(res.T_cw, T_cw, atol=1e-6)
    seen = np.nonzero(np.bincount(p, minlength=len(X)) >= 2)[0]  # a single ray does not fix a depth
    np.testing.assert_allclose(res.X[seen], X[seen], atol=1e-5)
    np.testing.assert_array_equal(res.T_cw[:2], T0[:2])


def _numeric_system(T_cw, X, f, p, uv, fixed, delta=1.0, eps=1e-6):
    """The IRLS normal equations built the slow way, for the compiled ones to match: the full
    (2M, 6F + 3P) Jacobian of :func:`reprojection` by central differences (left twists of the free
    poses, then the points), Huber weights from the residuals."""
    free = [k for k in range(len(T_cw)) if k not in fixed]
    F, P, M = len(free), len(X), len(f)
    r0 = reprojection(T_cw, X, f, p, uv, K)[0].ravel()
    J = np.zeros((2 * M, 6 * F + 3 * P))
    for c, k in enumerate(free):
        for i in range(6):
            xi = np.zeros((1, 6))
            xi[0, i] = eps
            Tp, Tm = T_cw.copy(), T_cw.copy()
            Tp[k] = se3_exp(xi)[0] @ T_cw[k]
            Tm[k] = se3_exp(-xi)[0] @ T_cw[k]
            J[:, 6 * c + i] = (reprojection(Tp, X, f, p, uv, K)[0] - reprojection(Tm, X, f, p, uv, K)[0]).ravel() / (2 * eps)
    for q in range(P):
        for i in range(3):
            Xp, Xm = X.copy(), X.copy()
            Xp[q, i] += eps
            Xm[q, i] -= eps
            J[:, 6 * F + 3 * q + i] = (reprojection(T_cw, Xp, f, p, uv, K)[0]
                                       - reprojection(T_cw, Xm, f, p, uv, K)[0]).ravel() / (2 * eps)
    n = np.linalg.norm(r0.reshape(-1, 2), axis=1)
    w = np.repeat(np.where(n <= delta, 1.0, delta / n), 2)
    return J.T @ (w[:, None] * J), J.T @ (w * r0), F


def _small_problem(seed=2):
    T_cw, X, f, p, uv, rng = _scene(n_frames=6, n_points=40, seed=seed)
    noisy = uv + rng.normal(0, 0.5, uv.shape)
    noisy[::7] += 4.0  # beyond the Huber threshold: down-weighted observations
    T0 = se3_exp(rng.normal(0, 0.003, (len(T_cw), 6))) @ T_cw
    X0 = X + rng.normal(0, 0.02, X.shape)
    return T0, X0, f, p, noisy


def test_compiled_normal_equations_match_a_numerical_jacobian():
    from stvo.geom import point_ba_kernels as kern

    T, X, f, p, uv = _small_problem()
    fixed = [0, 1]
    H, g, F = _numeric_system(T, X, f, p, uv, fixed)
    col = np.array([-1, -1] + list(range(len(T) - 2)))
    Hcc, gc, Hpp, gp, Hcp = kern.normal_equations(T, X, f, p, uv, *K, 1.0, col[f], F)
    n6 = 6 * F
    scale = np.abs(H).max()
    block_diag = np.kron(np.eye(F), np.ones((6, 6))) > 0  # a pose's own block; other pose pairs share nothing
    np.testing.assert_allclose(Hcc[block_diag], H[:n6, :n6][block_diag], atol=1e-5 * scale)
    assert not Hcc[~block_diag].any() and not H[:n6, :n6][~block_diag].any()
    np.testing.assert_allclose(gc, g[:n6], atol=1e-5 * np.abs(g).max())
    P = len(X)
    Hpp_ref = np.stack([H[n6 + 3 * q:n6 + 3 * q + 3, n6 + 3 * q:n6 + 3 * q + 3] for q in range(P)])
    np.testing.assert_allclose(Hpp, Hpp_ref, atol=1e-5 * scale)
    np.testing.assert_allclose(gp.ravel(), g[n6:], atol=1e-5 * np.abs(g).max())
    # the coupling, scattered per observation into (free pose, point) blocks
    Hcp_ref = np.zeros((n6, 3 * P))
    for m in np.nonzero(col[f] >= 0)[0]:
        Hcp_ref[6 * col[f[m]]:6 * col[f[m]] + 6, 3 * p[m]:3 * p[m] + 3] += Hcp[m]
    np.testing.assert_allclose(Hcp_ref, H[:n6, n6:], atol=1e-5 * scale)
    assert not Hcp[col[f] < 0].any()
    r = reprojection(T, X, f, p, uv, K)[0]
    n = np.linalg.norm(r, axis=1)
    assert kern.robust_cost(T, X, f, p, uv, *K, 1.0) == pytest.approx(
        np.sum(np.where(n <= 1.0, 0.5 * n ** 2, n - 0.5)), rel=1e-12)


def test_schur_complement_and_back_substitution_solve_the_full_damped_system():
    from stvo.geom import point_ba_kernels as kern

    T, X, f, p, uv = _small_problem(seed=5)
    col = np.array([-1] + list(range(len(T) - 1)))
    F, P = len(T) - 1, len(X)
    Hcc, gc, Hpp, gp, Hcp = kern.normal_equations(T, X, f, p, uv, *K, 1.0, col[f], F)
    n6 = 6 * F
    H = np.zeros((n6 + 3 * P, n6 + 3 * P))  # the full system, assembled densely from the blocks
    H[:n6, :n6] = Hcc
    for q in range(P):
        H[n6 + 3 * q:n6 + 3 * q + 3, n6 + 3 * q:n6 + 3 * q + 3] = Hpp[q]
    for m in np.nonzero(col[f] >= 0)[0]:
        H[6 * col[f[m]]:6 * col[f[m]] + 6, n6 + 3 * p[m]:n6 + 3 * p[m] + 3] = Hcp[m]
    H[n6:, :n6] = H[:n6, n6:].T
    lam = 0.3 * np.mean(np.diag(H))
    full = -np.linalg.solve(H + lam * np.eye(len(H)), np.r_[gc, gp.ravel()])
    order, indptr = kern.point_groups(p, P)
    red, rhs, Hinv = kern.schur_complement(Hcp, Hpp, gp, lam, col[f], order, indptr, F)
    np.testing.assert_allclose(red, red.T, atol=1e-9 * np.abs(red).max())
    np.testing.assert_allclose(Hinv, np.linalg.inv(Hpp + lam * np.eye(3)), rtol=1e-9, atol=1e-12)
    dc = -np.linalg.solve(Hcc - red + lam * np.eye(n6), gc - rhs).reshape(F, 6)
    dX = kern.back_substitute(Hcp, Hinv, gp, dc, col[f], order, indptr)
    step = np.abs(full).max()
    np.testing.assert_allclose(dc.ravel(), full[:n6], atol=1e-8 * step)
    np.testing.assert_allclose(dX.ravel(), full[n6:], atol=1e-8 * step)


def test_kernels_refuse_wrong_sizes_and_indices_out_of_range():
    """The compiled loops read through raw pointers: every size and index is checked first."""
    from stvo.geom import point_ba_kernels as kern

    T, X, f, p, uv = _small_problem()
    col = np.array([-1] + list(range(len(T) - 1)))
    with pytest.raises(ValueError, match="uv"):
        kern.robust_cost(T, X, f, p, uv[:-1], *K, 1.0)
    bad_f = f.copy()
    bad_f[3] = len(T)
    with pytest.raises(ValueError, match="out of range"):
        kern.normal_equations(T, X, bad_f, p, uv, *K, 1.0, col[f], len(T) - 1)
    bad_p = p.copy()
    bad_p[0] = -1
    with pytest.raises(ValueError, match="out of range"):
        kern.robust_cost(T, X, f, bad_p, uv, *K, 1.0)
    with pytest.raises(ValueError, match="out of range"):
        point_ba(T, X, bad_f, p, uv, K, fixed=[0])
    Hcc, gc, Hpp, gp, Hcp = kern.normal_equations(T, X, f, p, uv, *K, 1.0, col[f], len(T) - 1)
    order, indptr = kern.point_groups(p, len(X))
    bad_order = order.copy()
    bad_order[5] = len(f)
    with pytest.raises(ValueError, match="point groups"):
        kern.schur_complement(Hcp, Hpp, gp, 1.0, col[f], bad_order, indptr, len(T) - 1)
    with pytest.raises(ValueError, match="point groups"):
        kern.back_substitute(Hcp, Hpp, gp, np.zeros((len(T) - 1, 6)), col[f], order, indptr[::-1].copy())


def test_noisy_observations_reach_the_least_squares_optimum():
    T_cw, X, f, p, uv, rng = _scene(seed=4)
    noisy = uv + rng.normal(0, 0.3, uv.shape)
    T0 = se3_exp(rng.normal(0, 0.01, (len(T_cw), 6))) @ T_cw
    T0[:2] = T_cw[:2]
    X0 = X + rng.normal(0, 0.05, X.shape)
    res = point_ba(T0, X0, f, p, noisy, K, fixed=[0, 1], iterations=30)

    def pos_err(T):
        return np.abs(np.linalg.inv(T)[:, :3, 3] - np.linalg.inv(T_cw)[:, :3, 3]).max()

    assert pos_err(res.T_cw) < 0.05  # path length ~3 units, 0.3 px noise (measured 0.024)
    # the optimum reprojects at least as well as the truth does (the noise's own RMS)
    r_true = reprojection(T_cw, X, f, p, noisy, K)[0]
    assert res.rms_px[1] <= np.sqrt(np.mean(np.sum(r_true ** 2, axis=1)))


def test_huber_keeps_gross_outliers_from_bending_the_poses():
    T_cw, X, f, p, uv, rng = _scene(seed=1)
    noisy = uv + rng.normal(0, 0.3, uv.shape)
    out = rng.random(len(uv)) < 0.05
    noisy[out] += rng.uniform(-25, 25, (out.sum(), 2))
    T0 = se3_exp(rng.normal(0, 0.005, (len(T_cw), 6))) @ T_cw
    T0[:2] = T_cw[:2]

    def pos_err(T):
        return np.abs(np.linalg.inv(T)[:, :3, 3] - np.linalg.inv(T_cw)[:, :3, 3]).max()

    robust = point_ba(T0, X, f, p, noisy, K, fixed=[0, 1], iterations=50)
    plain = point_ba(T0, X, f, p, noisy, K, fixed=[0, 1], iterations=50, huber_px=1e9)
    assert pos_err(robust.T_cw) < 0.05  # path length ~3 units
    assert pos_err(robust.T_cw) < 0.5 * pos_err(plain.T_cw)


def test_needs_a_fixed_pose():
    T_cw, X, f, p, uv, _ = _scene(n_frames=5, n_points=50)
    with pytest.raises(ValueError, match="fix at least one pose"):
        point_ba(T_cw, X, f, p, uv, K, fixed=[])


def _prior_from(T_cw, pairs, rng=None, sig_rot=0.0, sig_t=0.0):
    """Relative-motion priors ``T_cw[j] T_cw[i]^-1`` of the true poses, optionally with noise."""
    T_rel = T_cw[pairs[:, 1]] @ np.linalg.inv(T_cw[pairs[:, 0]])
    if rng is not None:
        n = np.c_[rng.normal(0, sig_rot, (len(pairs), 3)), rng.normal(0, sig_t, (len(pairs), 3))]
        T_rel = se3_exp(n) @ T_rel
    return T_rel


def test_se3_log_inverts_exp():
    rng = np.random.default_rng(3)
    xi = np.r_[rng.normal(0, 0.8, (20, 6)), [[1e-9, 0, 0, 0.2, 0.1, 0], [0, 0, 0, 1.0, 2.0, 3.0], [0, 2.9, 0, 1, 0, 0]]]
    np.testing.assert_allclose(se3_log(se3_exp(xi)), xi, atol=1e-8)


def test_relative_pose_prior_jacobians_match_finite_differences():
    T_cw, *_ = _scene(n_frames=6, n_points=10)
    pairs = np.array([[0, 1], [1, 2], [4, 2], [3, 5]])
    prior = RelativePosePrior(pairs, _prior_from(T_cw, pairs), np.repeat(np.eye(6)[None], 4, 0))
    e, Ji, Jj, cost, _ = _prior_terms(T_cw, prior)
    assert np.abs(e).max() < 1e-9 and cost < 1e-15
    h = 1e-7
    for q, (i, j) in enumerate(pairs):
        for k in range(6):
            d = np.zeros((1, 6))
            d[0, k] = h
            for frame, J in ((i, Ji), (j, Jj)):
                T2 = T_cw.copy()
                T2[frame] = se3_exp(d)[0] @ T_cw[frame]
                np.testing.assert_allclose((_prior_terms(T2, prior)[0][q] - e[q]) / h, J[q][:, k], atol=1e-5)


def test_prior_fixes_what_the_points_cannot_see():
    """Two halves of a sequence that share no point: the scale and pose of the second half are
    free for the reprojection cost; exact relative-motion priors put it back on the truth."""
    T_cw, X, f, p, uv, rng = _scene(n_frames=20, n_points=600, seed=4)
    second = f >= 10
    p = np.where(second, p + len(X), p)  # the second half sees other (copied) points
    X2 = np.r_[X, X]
    seen = np.bincount(p, minlength=len(X2)) >= 2
    T0 = se3_exp(np.r_[np.zeros((10, 6)), np.tile([[0.0, 0.02, 0.0, 0.3, 0.0, 0.1]], (10, 1))]) @ T_cw
    X0 = X2.copy()
    X0[len(X):] = (np.linalg.inv(T0[10]) @ T_cw[10] @ np.c_[X, np.ones(len(X))].T).T[:, :3]  # consistent with T0
    pairs = np.c_[np.arange(19), np.arange(1, 20)]
    prior = RelativePosePrior(pairs, _prior_from(T_cw, pairs), np.repeat(np.eye(6)[None] * 1e2, 19, 0))
    without = point_ba(T0, X0, f, p, uv, K, fixed=[0, 1], iterations=30)
    with_prior = point_ba(T0, X0, f, p, uv, K, fixed=[0, 1], iterations=50, prior=prior)
    assert np.abs(without.T_cw[10:] - T_cw[10:]).max() > 0.1  # the reprojections alone keep the wrong half
    np.testing.assert_allclose(with_prior.T_cw, T_cw, atol=1e-5)
    assert with_prior.rms_px[1] < 1e-5 and seen.sum() > 0


def test_variance_components_recover_the_true_weight_of_noisy_priors():
    """Pixels with 0.5 px noise, priors with known rotation / translation noise: the estimated
    information of each part comes within 30 % of the true (0.5 px / sigma)^2, from a start 100x
    too strong and from one 100x too weak."""
    T_cw, X, f, p, uv, rng = _scene(n_frames=30, n_points=150, seed=5)
    sig_px, sig_rot, sig_t = 0.5, 0.002, 0.01
    noisy = uv + rng.normal(0, sig_px, uv.shape)
    pairs = np.c_[np.arange(29), np.arange(1, 30)]
    T_rel = _prior_from(T_cw, pairs, rng, sig_rot, sig_t)
    truth = np.array([(sig_px / sig_rot) ** 2, (sig_px / sig_t) ** 2])
    for start in (100.0, 0.01):
        info = np.zeros((29, 6, 6))
        info[:, [0, 1, 2], [0, 1, 2]] = truth[0] * start
        info[:, [3, 4, 5], [3, 4, 5]] = truth[1] * start
        res, est, log = point_ba_vce(T_cw, X, f, p, noisy, K, [0], RelativePosePrior(pairs, T_rel, info),
                                     rounds=10, iterations=30)
        got = np.array([est.info[0, 0, 0], est.info[0, 3, 3]])
        assert len(log) >= 2
        np.testing.assert_allclose(got / truth, 1.0, atol=0.3)


def test_variance_components_tell_two_prior_groups_apart():
    """Two groups of priors, one three times noisier than the other: each gets its own weight,
    within 40 % of its true (0.5 px / sigma)^2 (about 20 redundant equations per component)."""
    T_cw, X, f, p, uv, rng = _scene(n_frames=40, n_points=200, seed=6)
    sig_px = 0.5
    noisy = uv + rng.normal(0, sig_px, uv.shape)
    pairs = np.c_[np.arange(39), np.arange(1, 40)]
    group = np.arange(39) % 2
    sig_rot, sig_t = np.array([0.002, 0.006])[group], np.array([0.01, 0.03])[group]
    T_rel = T_cw[pairs[:, 1]] @ np.linalg.inv(T_cw[pairs[:, 0]])
    n = np.c_[rng.normal(0, 1, (39, 3)) * sig_rot[:, None], rng.normal(0, 1, (39, 3)) * sig_t[:, None]]
    T_rel = se3_exp(n) @ T_rel
    info = np.zeros((39, 6, 6))
    info[:, [0, 1, 2], [0, 1, 2]] = 1e4  # the same wrong start for both groups
    info[:, [3, 4, 5], [3, 4, 5]] = 1e3
    res, est, log = point_ba_vce(T_cw, X, f, p, noisy, K, [0], RelativePosePrior(pairs, T_rel, info, group),
                                 rounds=10, iterations=30)
    for g in (0, 1):
        q = int(np.nonzero(group == g)[0][0])
        got = np.array([est.info[q, 0, 0], est.info[q, 3, 3]])
        truth = np.array([(sig_px / sig_rot[q]) ** 2, (sig_px / sig_t[q]) ** 2])
        np.testing.assert_allclose(got / truth, 1.0, atol=0.4)


def test_a_robust_prior_outvotes_one_gross_prior_error():
    """Exact relative-motion priors but one 20-degree-wrong one: with Huber on the priors the
    poses stay on the truth (within 0.2 degrees), without it the wrong prior bends them."""
    T_cw, X, f, p, uv, rng = _scene(n_frames=20, n_points=100, seed=7)
    pairs = np.c_[np.arange(19), np.arange(1, 20)]
    T_rel = _prior_from(T_cw, pairs)
    T_rel[9] = se3_exp(np.array([[0.0, np.deg2rad(20.0), 0.0, 0.0, 0.0, 0.0]]))[0] @ T_rel[9]
    info = np.repeat(np.eye(6)[None] * 1e6, 19, 0)

    def rot_err_deg(T):
        R = np.einsum("nji,njk->nik", T[:, :3, :3], T_cw[:, :3, :3])
        return np.degrees(np.arccos(np.clip((np.einsum("nii->n", R) - 1) / 2, -1, 1))).max()

    plain = point_ba(T_cw, X, f, p, uv, K, [0], iterations=30, prior=RelativePosePrior(pairs, T_rel, info))
    robust = point_ba(T_cw, X, f, p, uv, K, [0], iterations=30, prior=RelativePosePrior(pairs, T_rel, info, huber=2.0))
    assert rot_err_deg(plain.T_cw) > 1.0
    assert rot_err_deg(robust.T_cw) < 0.2


def test_variance_components_of_a_step_length_prior_count_one_equation_per_prior():
    """Priors on the step length alone (rank-1 translation information along each step, no
    rotation part), noisy along the step: VCE recovers their weight, (0.5 px / sigma)^2 of the
    noise actually drawn, within 10 % (measured 2-6 %) from starts 10x too strong and 100x too weak
    (100x too strong leaves fewer than VCE_MIN_REDUNDANCY redundant equations: kept as it is).
    Counting three equations per part instead of its rank (one) would put it off by about 3x."""
    from stvo.geom.point_ba import prior_ranks

    T_cw, X, f, p, uv, rng = _scene(n_frames=40, n_points=150, seed=7)
    sig_px, sig_t = 0.5, 0.01
    noisy = uv + rng.normal(0, sig_px, uv.shape)
    pairs = np.c_[np.arange(39), np.arange(1, 40)]
    T_rel = _prior_from(T_cw, pairs)
    u = T_rel[:, :3, 3] / np.linalg.norm(T_rel[:, :3, 3], axis=1, keepdims=True)
    noise = rng.normal(0, sig_t, 39)
    T_rel[:, :3, 3] += noise[:, None] * u  # along the step only
    truth = (sig_px / sig_t) ** 2
    drawn = sig_px ** 2 / np.mean(noise ** 2)
    for start in (10.0, 0.01):
        info = np.zeros((39, 6, 6))
        info[:, 3:, 3:] = truth * start * u[:, :, None] * u[:, None, :]
        prior = RelativePosePrior(pairs, T_rel, info)
        np.testing.assert_array_equal(prior_ranks(prior), np.tile([0.0, 1.0], (39, 1)))
        res, est, log = point_ba_vce(T_cw, X, f, p, noisy, K, [0], prior, rounds=10, iterations=30)
        got = float(u[0] @ est.info[0, 3:, 3:] @ u[0])
        assert len(log) >= 2 and np.abs(est.info[:, :3, :3]).max() == 0.0  # the free part stays free
        assert abs(got / drawn - 1.0) < 0.1, got / drawn
