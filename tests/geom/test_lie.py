"""SE3 / Sim3 against independent references (scipy Rotation, scipy expm) and autograd."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from stvo.geom import lie

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 2e-5, torch.float64: 1e-11}


def _gen(seed: int):
    g = torch.Generator().manual_seed(seed)
    return g


def _rand_tangent(n, dof, scale, dtype, seed=0):
    return torch.randn(n, dof, generator=_gen(seed), dtype=torch.float64).mul(scale).to(dtype)


def _near_pi_tangent(n, dof, dtype, eps=1e-6, seed=1):
    g = _gen(seed)
    axis = torch.randn(n, 3, generator=g, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    w = axis * (math.pi - eps)
    v = torch.randn(n, 3, generator=g, dtype=torch.float64)
    parts = [v, w] + ([0.3 * torch.randn(n, 1, generator=g, dtype=torch.float64)] if dof == 7 else [])
    return torch.cat(parts, -1).to(dtype)


def _twist_matrix(xi: np.ndarray) -> np.ndarray:
    """4x4 generator of an SE3 (6) or Sim3 (7) tangent [v, w (, sigma)]."""
    M = np.zeros((4, 4))
    w = xi[3:6]
    M[:3, :3] = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if xi.shape[0] == 7:
        M[:3, :3] += xi[6] * np.eye(3)
    M[:3, 3] = xi[:3]
    return M


# ---------------------------------------------------------------------------------------------
# rotations vs scipy
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", DTYPES)
def test_so3_exp_matches_scipy(dtype):
    w = _rand_tangent(200, 3, 1.0, torch.float64)
    q = lie.so3_exp(w.to(dtype))
    ref = Rotation.from_rotvec(w.numpy()).as_quat()  # scipy: x y z w
    ref = ref * np.sign(ref[:, 3:])
    got = q.double().numpy() * np.sign(q.double().numpy()[:, 3:])
    np.testing.assert_allclose(got, ref, atol=10 * TOL[dtype])
    R = lie.quat_to_matrix(q).double().numpy()
    np.testing.assert_allclose(R, Rotation.from_rotvec(w.numpy()).as_matrix(), atol=10 * TOL[dtype])


def test_matrix_to_quat_matches_scipy_including_near_pi():
    rots = Rotation.random(300, random_state=3)
    pis = Rotation.from_rotvec(_near_pi_tangent(50, 6, torch.float64)[:, 3:].numpy())
    exact_pi = Rotation.from_rotvec(np.array([[math.pi, 0, 0], [0, math.pi, 0], [0, 0, math.pi]]))
    for r in (rots, pis, exact_pi):
        q = lie.matrix_to_quat(torch.from_numpy(r.as_matrix()))
        back = lie.quat_to_matrix(q).numpy()
        np.testing.assert_allclose(back, r.as_matrix(), atol=1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
def test_act_matches_matrix(dtype):
    X = lie.se3_exp(_rand_tangent(50, 6, 1.0, dtype))
    p = torch.randn(50, 3, dtype=dtype)
    M = lie.to_matrix(X)
    ref = (M[:, :3, :3] @ p[..., None])[..., 0] + M[:, :3, 3]
    torch.testing.assert_close(lie.act(X, p), ref, atol=10 * TOL[dtype], rtol=0)
    # homogeneous: [X Y Z W] -> [R xyz + t W, W]
    ph = torch.cat([p, torch.rand(50, 1, dtype=dtype)], -1)
    refh = (M @ ph[..., None])[..., 0]
    torch.testing.assert_close(lie.act(X, ph), refh, atol=10 * TOL[dtype], rtol=0)
    S = lie.sim3_exp(_rand_tangent(50, 7, 0.5, dtype))
    MS = lie.to_matrix(S)
    torch.testing.assert_close(lie.act(S, ph), (MS @ ph[..., None])[..., 0], atol=10 * TOL[dtype], rtol=0)


# ---------------------------------------------------------------------------------------------
# exp against scipy.linalg.expm of the twist / Sim3 generator
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dof", [6, 7])
@pytest.mark.parametrize("scale", [1e-8, 1e-3, 0.3, 1.0])
def test_exp_matches_expm(dof, scale):
    xi = _rand_tangent(40, dof, scale, torch.float64, seed=int(scale * 1e3) + dof)
    M = lie.to_matrix(lie.exp(xi)).numpy()
    for k in range(xi.shape[0]):
        np.testing.assert_allclose(M[k], expm(_twist_matrix(xi[k].numpy())), atol=1e-12, rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# log(exp(x)) == x
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("dof", [6, 7])
@pytest.mark.parametrize("kind", ["random", "tiny", "near_pi"])
def test_log_exp_roundtrip(dtype, dof, kind):
    if kind == "random":
        xi = _rand_tangent(500, dof, 0.8, dtype)
        xi[:, 3:6] = xi[:, 3:6].clamp(-1.5, 1.5)  # angle < pi
        tol = TOL[dtype] * 10
    elif kind == "tiny":
        xi = _rand_tangent(500, dof, 1e-8, dtype)
        # Sim3 stores s = e^sigma: in float32, 1 + 1e-8 rounds to 1 (resolution 6e-8 near 1)
        tol = 1e-13 if dtype == torch.float64 else (1e-12 if dof == 6 else 1e-7)
    else:
        # float32 cannot represent pi - 1e-6 meaningfully: use 1e-3 there
        xi = _near_pi_tangent(200, dof, dtype, eps=1e-6 if dtype == torch.float64 else 1e-3)
        tol = 1e-7 if dtype == torch.float64 else 2e-3
    out = lie.log(lie.exp(xi))
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, xi, atol=tol, rtol=0)


def test_log_at_exact_pi_and_identity_is_finite_with_finite_gradients():
    for w in ([math.pi, 0, 0], [0, 0, 0], [0, -math.pi, 0]):
        X = torch.tensor([0.1, -0.2, 0.3] + list(Rotation.from_rotvec(w).as_quat()), dtype=torch.float64)
        X.requires_grad_(True)
        out = lie.se3_log(X)
        out.sum().backward()
        assert torch.isfinite(out).all() and torch.isfinite(X.grad).all()
        np.testing.assert_allclose(abs(out[3:].detach().numpy()), np.abs(w), atol=1e-12)


@pytest.mark.parametrize("dof", [6, 7])
def test_exp_gradients_finite_at_zero(dof):
    xi = torch.zeros(3, dof, dtype=torch.float64, requires_grad=True)
    lie.exp(xi).sum().backward()
    assert torch.isfinite(xi.grad).all()


# ---------------------------------------------------------------------------------------------
# group axioms and adjoint
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dof", [6, 7])
def test_inverse_compose_and_matrices(dof):
    X = lie.exp(_rand_tangent(30, dof, 0.7, torch.float64, seed=5))
    Y = lie.exp(_rand_tangent(30, dof, 0.7, torch.float64, seed=6))
    MX, MY = lie.to_matrix(X), lie.to_matrix(Y)
    torch.testing.assert_close(lie.to_matrix(lie.mul(X, Y)), MX @ MY)
    torch.testing.assert_close(lie.to_matrix(lie.inv(X)), torch.linalg.inv(MX))
    ident = lie.to_matrix(lie.mul(X, lie.inv(X)))
    torch.testing.assert_close(ident, torch.eye(4, dtype=torch.float64).expand_as(ident))
    back = lie.from_matrix(MX, sim3=(dof == 7))
    torch.testing.assert_close(lie.to_matrix(back), MX)
    # identity element
    I = lie.identity(30, sim3=(dof == 7), dtype=torch.float64)
    torch.testing.assert_close(lie.mul(I, X), X)


@pytest.mark.parametrize("dof", [6, 7])
def test_adjoint_identity(dof):
    """Exp(Ad_X v) == X Exp(v) X^-1, and the matrix / transpose forms agree."""
    X = lie.exp(_rand_tangent(25, dof, 0.8, torch.float64, seed=7))
    v = _rand_tangent(25, dof, 0.5, torch.float64, seed=8)
    lhs = lie.to_matrix(lie.exp(lie.adj(X, v)))
    rhs = lie.to_matrix(lie.mul(lie.mul(X, lie.exp(v)), lie.inv(X)))
    torch.testing.assert_close(lhs, rhs)
    A = lie.adjoint_matrix(X)
    torch.testing.assert_close((A @ v[..., None])[..., 0], lie.adj(X, v))
    torch.testing.assert_close((A.transpose(-1, -2) @ v[..., None])[..., 0], lie.adjT(X, v))


@pytest.mark.parametrize("dof", [6, 7])
def test_retraction_is_left(dof):
    X = lie.exp(_rand_tangent(10, dof, 0.5, torch.float64, seed=9))
    dx = _rand_tangent(10, dof, 0.1, torch.float64, seed=10)
    torch.testing.assert_close(
        lie.to_matrix(lie.retr(X, dx)), lie.to_matrix(lie.exp(dx)) @ lie.to_matrix(X)
    )


def test_any_leading_batch_shape():
    xi = _rand_tangent(24, 6, 0.5, torch.float64).reshape(2, 3, 4, 6)
    X = lie.exp(xi)
    assert X.shape == (2, 3, 4, 7)
    p = torch.randn(3, 4, 3, dtype=torch.float64)
    assert lie.act(X, p).shape == (2, 3, 4, 3)
    torch.testing.assert_close(lie.log(X), xi)
    with pytest.raises(ValueError, match="SE3"):
        lie.inv(torch.zeros(3, 5))


# ---------------------------------------------------------------------------------------------
# gradcheck of every op (float64)
# ---------------------------------------------------------------------------------------------
# gradcheck's cost grows with (batch x dof)^2 (one perturbation per input, one backward per
# output): 2 elements still check the batched code paths, at a quarter of the cost of 4
GRADCHECK_BATCH = 2


@pytest.fixture
def _one_torch_thread():
    """Tiny tensors: one intra-op thread is as fast, and avoids the slowdown of oversubscribed
    threads on the shared cores (the Sim3 gradchecks took 7-13 s each under load with 2 threads)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _gradcheck(fn, *inputs):
    inputs = [x.detach().clone().requires_grad_(True) for x in inputs]
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5)


@pytest.mark.usefixtures("_one_torch_thread")
@pytest.mark.parametrize("dof", [6, 7])
@pytest.mark.parametrize("scale", [1e-9, 0.5, "near_pi"])
def test_gradcheck_exp_log(dof, scale):
    if scale == "near_pi":
        xi = _near_pi_tangent(GRADCHECK_BATCH, dof, torch.float64, eps=1e-3)
    else:
        xi = _rand_tangent(GRADCHECK_BATCH, dof, scale, torch.float64, seed=11)
    _gradcheck(lie.exp, xi)
    X = lie.exp(xi).detach()

    def log_normalised(data):
        # keep the quaternion on the unit sphere so the finite differences stay in the group
        t, q = data[..., :3], data[..., 3:7]
        q = q / q.norm(dim=-1, keepdim=True)
        return lie.log(torch.cat([t, q, data[..., 7:]], -1))

    _gradcheck(log_normalised, X)


@pytest.mark.usefixtures("_one_torch_thread")
@pytest.mark.parametrize("dof", [6, 7])
def test_gradcheck_group_ops(dof):
    n = GRADCHECK_BATCH
    X = lie.exp(_rand_tangent(n, dof, 0.6, torch.float64, seed=12))
    Y = lie.exp(_rand_tangent(n, dof, 0.6, torch.float64, seed=13))
    v = _rand_tangent(n, dof, 0.6, torch.float64, seed=14)
    p3 = torch.randn(n, 3, generator=_gen(15), dtype=torch.float64)
    p4 = torch.randn(n, 4, generator=_gen(16), dtype=torch.float64)
    _gradcheck(lie.inv, X)
    _gradcheck(lie.mul, X, Y)
    _gradcheck(lie.act, X, p3)
    _gradcheck(lie.act, X, p4)
    _gradcheck(lie.adj, X, v)
    _gradcheck(lie.adjT, X, v)
    _gradcheck(lie.adjoint_matrix, X)
    _gradcheck(lie.to_matrix, X)
    _gradcheck(lambda M: lie.from_matrix(M, sim3=(dof == 7)), lie.to_matrix(X))
    _gradcheck(lie.retr, X, 0.1 * v)
