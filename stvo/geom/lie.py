"""Batched SE3 and Sim3 Lie groups on plain tensors.

Storage layout (DROID / lietorch):

* SE3:  ``[tx, ty, tz, qx, qy, qz, qw]``       shape ``(..., 7)``
* Sim3: ``[tx, ty, tz, qx, qy, qz, qw, s]``    shape ``(..., 8)``

A group element ``X = (s, R, t)`` acts on a point by ``X p = s R p + t`` (``s = 1`` for SE3).

Tangent layout: ``[translation(3), rotation(3)]`` for SE3 (``(..., 6)``) and
``[translation(3), rotation(3), log-scale(1)]`` for Sim3 (``(..., 7)``). The hat of a Sim3
tangent ``(v, w, sigma)`` is the 4x4 matrix ``[[ [w]x + sigma I, v ], [0, 0]]``.

Every operation works for any leading batch shape, float32 and float64, is differentiable with
autograd and stays finite (values and gradients) near the identity (Taylor expansions below
``SMALL_ANGLE``) and near a rotation angle of pi.

The module offers two namespaces, :class:`SE3` and :class:`Sim3`, and generic functions
(:func:`exp`, :func:`log`, :func:`inv`, :func:`mul`, :func:`act`, :func:`adj`, :func:`adjT`,
:func:`retr`, :func:`to_matrix`) that dispatch on the size of the last dimension
(7 -> SE3, 8 -> Sim3 for group elements; 6 -> SE3, 7 -> Sim3 for tangents).

Example:
    >>> xi = torch.tensor([0.1, 0.0, 0.0, 0.0, 0.0, 0.3])
    >>> X = SE3.exp(xi)                    # (7,)
    >>> torch.allclose(SE3.log(X), xi, atol=1e-6)
    True
"""
from __future__ import annotations

import torch

SE3_DIM = 7  # storage size of an SE3 element
SIM3_DIM = 8  # storage size of a Sim3 element
SE3_DOF = 6  # tangent size of SE3
SIM3_DOF = 7  # tangent size of Sim3

# Below this rotation angle (radians) the closed forms switch to Taylor series. The series are
# truncated after the theta^6 term: at theta = 0.2 the first dropped term is < 1e-13 relative,
# and the closed forms above it lose at most ~1e-13 (float64) / ~3e-5 (float32) to cancellation.
SMALL_ANGLE = 0.2
# Clamp for square roots / divisions that only matter on branches torch.where discards; keeps the
# discarded branch finite so that its zero gradient cannot turn into 0 * inf = NaN.
_SAFE_EPS = 1e-12
# The SO3 log needs no series for accuracy (atan2(n, qw) / n has no cancellation); its series only
# avoids 0/0 at the identity. Below |q_xyz| = sin(theta/2) < 1e-3 the series (error < x^8/9 ~ 1e-25)
# is used.
_LOG_SMALL_SIN_HALF = 1e-3


# ----------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------
def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product over the last dimension (broadcasting), written out to stay autograd-simple."""
    a1, a2, a3 = a.unbind(-1)
    b1, b2, b3 = b.unbind(-1)
    return torch.stack([a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1], dim=-1)


def hat(w: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix of a 3-vector.

    Args:
        w: ``(..., 3)``.
    Returns:
        ``(..., 3, 3)`` with ``hat(w) @ p == w x p``.
    """
    z = torch.zeros_like(w[..., 0])
    wx, wy, wz = w.unbind(-1)
    return torch.stack(
        [torch.stack([z, -wz, wy], -1), torch.stack([wz, z, -wx], -1), torch.stack([-wy, wx, z], -1)],
        dim=-2,
    )


def _sq_norm(w: torch.Tensor) -> torch.Tensor:
    return (w * w).sum(-1, keepdim=True)


# ----------------------------------------------------------------------------------------------
# SO3 on unit quaternions [qx, qy, qz, qw]
# ----------------------------------------------------------------------------------------------
def quat_mul(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Hamilton product of quaternions stored ``[qx, qy, qz, qw]``: ``(..., 4) x (..., 4) -> (..., 4)``."""
    v1, w1 = q1[..., :3], q1[..., 3:]
    v2, w2 = q2[..., :3], q2[..., 3:]
    v = w1 * v2 + w2 * v1 + _cross(v1, v2)
    w = w1 * w2 - (v1 * v2).sum(-1, keepdim=True)
    return torch.cat([v, w], dim=-1)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """Conjugate (= inverse for unit quaternions), ``(..., 4)``."""
    return torch.cat([-q[..., :3], q[..., 3:]], dim=-1)


def quat_rotate(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Rotate points ``p (..., 3)`` by unit quaternions ``q (..., 4)``: ``p + 2w (v x p) + 2 v x (v x p)``."""
    v, w = q[..., :3], q[..., 3:]
    uv = 2.0 * _cross(v, p)
    return p + w * uv + _cross(v, uv)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of unit quaternions ``(..., 4)`` (``qx qy qz qw``) -> ``(..., 3, 3)``."""
    x, y, z, w = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [
        torch.stack([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)], -1),
        torch.stack([2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)], -1),
        torch.stack([2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], -1),
    ]
    return torch.stack(rows, dim=-2)


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternion ``(..., 4)`` (``qx qy qz qw``, ``qw >= 0``) of rotation matrices ``(..., 3, 3)``.

    Shepperd's method: of the four algebraically equivalent formulas the one with the largest
    square-root argument is taken per element, so the result is accurate for every rotation.
    """
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    m01, m02, m10 = R[..., 0, 1], R[..., 0, 2], R[..., 1, 0]
    m12, m20, m21 = R[..., 1, 2], R[..., 2, 0], R[..., 2, 1]
    tr = m00 + m11 + m22
    # candidate "4 * component" values, each with its own well-conditioned sqrt
    cands = torch.stack([tr, m00, m11, m22], dim=-1)
    choice = cands.argmax(dim=-1)

    def safe_sqrt(x):
        return torch.sqrt(torch.clamp(x, min=_SAFE_EPS))

    s0 = safe_sqrt(1.0 + tr) * 2  # 4 qw
    q0 = torch.stack([(m21 - m12) / s0, (m02 - m20) / s0, (m10 - m01) / s0, 0.25 * s0], -1)
    s1 = safe_sqrt(1.0 + m00 - m11 - m22) * 2  # 4 qx
    q1 = torch.stack([0.25 * s1, (m01 + m10) / s1, (m02 + m20) / s1, (m21 - m12) / s1], -1)
    s2 = safe_sqrt(1.0 + m11 - m00 - m22) * 2  # 4 qy
    q2 = torch.stack([(m01 + m10) / s2, 0.25 * s2, (m12 + m21) / s2, (m02 - m20) / s2], -1)
    s3 = safe_sqrt(1.0 + m22 - m00 - m11) * 2  # 4 qz
    q3 = torch.stack([(m02 + m20) / s3, (m12 + m21) / s3, 0.25 * s3, (m10 - m01) / s3], -1)
    c = choice[..., None]
    q = torch.where(c == 0, q0, torch.where(c == 1, q1, torch.where(c == 2, q2, q3)))
    q = q * torch.where(q[..., 3:] < 0, -1.0, 1.0).to(q.dtype)
    return q / q.norm(dim=-1, keepdim=True)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Quaternion ``(..., 4)`` of the rotation vector ``w (..., 3)``."""
    th2 = _sq_norm(w)
    small = th2 < SMALL_ANGLE**2
    th = torch.sqrt(torch.where(small, torch.ones_like(th2), th2))
    # sin(th/2)/th and its series 1/2 - th^2/48 + th^4/3840 - th^6/645120
    k_big = torch.sin(0.5 * th) / th
    k_small = 0.5 - th2 / 48.0 + th2 * th2 / 3840.0 - th2 * th2 * th2 / 645120.0
    k = torch.where(small, k_small, k_big)
    c_small = 1.0 - th2 / 8.0 + th2 * th2 / 384.0 - th2 * th2 * th2 / 46080.0
    c = torch.where(small, c_small, torch.cos(0.5 * th))
    return torch.cat([k * w, c], dim=-1)


def _so3_log_parts(q: torch.Tensor):
    """Rotation vector of unit quaternions and ``theta^2``; stable at 0 and at pi.

    Returns ``(w (..., 3), theta2 (..., 1), half_cot (..., 1))`` where ``half_cot`` is
    ``(theta/2) * cot(theta/2)`` (used by the SE3 / Sim3 left-Jacobian inverse).
    """
    q = q * torch.where(q[..., 3:] < 0, -1.0, 1.0).to(q.dtype)  # q and -q: same rotation, take qw >= 0
    v, qw = q[..., :3], q[..., 3:]
    n2 = _sq_norm(v)
    small = n2 < _LOG_SMALL_SIN_HALF**2  # |v| = sin(theta/2)
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    half = torch.atan2(n, qw)  # theta / 2 in [0, pi/2]
    qw_safe = torch.where(small, qw, torch.ones_like(qw))
    # factor f with w = f v: f = 2 atan2(n, qw) / n; series in n around 0 (qw ~ 1):
    # atan(x)/x with x = n/qw: 1 - x^2/3 + x^4/5 - x^6/7, times 2/qw
    x2 = n2 / (qw_safe * qw_safe)
    f_small = 2.0 / qw_safe * (1.0 - x2 / 3.0 + x2 * x2 / 5.0 - x2 * x2 * x2 / 7.0)
    f_big = 2.0 * half / n
    f = torch.where(small, f_small, f_big)
    w = f * v
    th2 = _sq_norm(w)
    # (theta/2) cot(theta/2) = half * qw / n ; series 1 - th^2/12 - th^4/720 - th^6/30240
    hc_small = 1.0 - th2 / 12.0 - th2 * th2 / 720.0 - th2 * th2 * th2 / 30240.0
    hc_big = half * qw / n
    half_cot = torch.where(small, hc_small, hc_big)
    return w, th2, half_cot


def so3_log(q: torch.Tensor) -> torch.Tensor:
    """Rotation vector ``(..., 3)`` of unit quaternions ``(..., 4)``; angle in ``[0, pi]``."""
    return _so3_log_parts(q)[0]


# ----------------------------------------------------------------------------------------------
# shared SE3 / Sim3 pieces
# ----------------------------------------------------------------------------------------------
def _split(X: torch.Tensor):
    """``(t, q, s)`` of an SE3 (s = ones) or Sim3 element."""
    t, q = X[..., :3], X[..., 3:7]
    s = X[..., 7:8] if X.shape[-1] == SIM3_DIM else None
    return t, q, s


def _check_group(X: torch.Tensor) -> None:
    if X.shape[-1] not in (SE3_DIM, SIM3_DIM):
        raise ValueError(
            f"expected SE3 (..., {SE3_DIM}) or Sim3 (..., {SIM3_DIM}) elements, got shape {tuple(X.shape)}"
        )


def inv(X: torch.Tensor) -> torch.Tensor:
    """Group inverse, ``(..., 7|8) -> (..., 7|8)``."""
    _check_group(X)
    t, q, s = _split(X)
    qi = quat_conj(q)
    ti = -quat_rotate(qi, t)
    if s is None:
        return torch.cat([ti, qi], dim=-1)
    return torch.cat([ti / s, qi, 1.0 / s], dim=-1)


def mul(X: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """Composition ``X * Y`` (apply ``Y`` first), broadcasting over leading dims."""
    _check_group(X)
    if X.shape[-1] != Y.shape[-1]:
        raise ValueError(f"cannot compose elements of sizes {X.shape[-1]} and {Y.shape[-1]}")
    t1, q1, s1 = _split(X)
    t2, q2, s2 = _split(Y)
    q = quat_mul(q1, q2)
    rt2 = quat_rotate(q1, t2)
    if s1 is None:
        return torch.cat([rt2 + t1, q], dim=-1)
    return torch.cat([s1 * rt2 + t1, q, s1 * s2], dim=-1)


def act(X: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Apply transforms to points.

    Args:
        X: ``(..., 7|8)`` group elements.
        p: ``(..., 3)`` Euclidean points or ``(..., 4)`` homogeneous points ``[X, Y, Z, W]``
           (a homogeneous point is transformed as ``[s R xyz + t W, W]``).
    Returns:
        Points of the same size as ``p``.
    """
    _check_group(X)
    t, q, s = _split(X)
    if p.shape[-1] == 3:
        rp = quat_rotate(q, p)
        return (rp if s is None else s * rp) + t
    if p.shape[-1] == 4:
        xyz, w = p[..., :3], p[..., 3:]
        rp = quat_rotate(q, xyz)
        rp = rp if s is None else s * rp
        return torch.cat([rp + t * w, w], dim=-1)
    raise ValueError(f"points must be (..., 3) or (..., 4), got shape {tuple(p.shape)}")


def to_matrix(X: torch.Tensor) -> torch.Tensor:
    """4x4 matrices ``[[s R, t], [0, 1]]`` of group elements, ``(..., 7|8) -> (..., 4, 4)``."""
    _check_group(X)
    t, q, s = _split(X)
    R = quat_to_matrix(q)
    if s is not None:
        R = R * s[..., None]
    top = torch.cat([R, t[..., None]], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom = torch.cat([bottom[..., :3], torch.ones_like(bottom[..., 3:])], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def from_matrix(M: torch.Tensor, sim3: bool = False) -> torch.Tensor:
    """Group elements from 4x4 (or 3x4) matrices ``(..., 3|4, 4)``.

    Args:
        M: ``[[s R, t], ...]`` matrices.
        sim3: return Sim3 ``(..., 8)`` (scale = cube root of ``det(sR)``) instead of SE3 ``(..., 7)``.
    """
    A = M[..., :3, :3]
    t = M[..., :3, 3]
    if sim3:
        s = torch.linalg.det(A).clamp(min=_SAFE_EPS) ** (1.0 / 3.0)
        q = matrix_to_quat(A / s[..., None, None])
        return torch.cat([t, q, s[..., None]], dim=-1)
    return torch.cat([t, matrix_to_quat(A)], dim=-1)


def adjoint_matrix(X: torch.Tensor) -> torch.Tensor:
    """Adjoint matrices, ``(..., 7) -> (..., 6, 6)`` or ``(..., 8) -> (..., 7, 7)``.

    Defined by ``Exp(Ad_X v) = X Exp(v) X^-1``. SE3: ``[[R, [t]x R], [0, R]]``;
    Sim3: ``[[s R, [t]x R, -t], [0, R, 0], [0, 0, 1]]``.
    """
    _check_group(X)
    t, q, s = _split(X)
    R = quat_to_matrix(q)
    TR = hat(t) @ R
    Z = torch.zeros_like(R)
    if s is None:
        top = torch.cat([R, TR], dim=-1)
        bot = torch.cat([Z, R], dim=-1)
        return torch.cat([top, bot], dim=-2)
    top = torch.cat([s[..., None] * R, TR, -t[..., None]], dim=-1)
    mid = torch.cat([Z, R, torch.zeros_like(t[..., None])], dim=-1)
    last = torch.zeros_like(top[..., :1, :])
    last = torch.cat([last[..., :6], torch.ones_like(last[..., 6:])], dim=-1)
    return torch.cat([top, mid, last], dim=-2)


def adj(X: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Adjoint action ``Ad_X v`` on tangents ``(..., 6|7)``, broadcasting over leading dims."""
    _check_group(X)
    t, q, s = _split(X)
    vt, vw = v[..., :3], v[..., 3:6]
    rw = quat_rotate(q, vw)
    rt = quat_rotate(q, vt)
    if s is None:
        return torch.cat([rt + _cross(t, rw), rw], dim=-1)
    sig = v[..., 6:7]
    return torch.cat([s * rt + _cross(t, rw) - sig * t, rw, sig], dim=-1)


def adjT(X: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Transposed adjoint ``Ad_X^T u`` on cotangents ``(..., 6|7)`` (used for Jacobian rows)."""
    _check_group(X)
    t, q, s = _split(X)
    qi = quat_conj(q)
    a, b = u[..., :3], u[..., 3:6]
    ra = quat_rotate(qi, a)
    rb = quat_rotate(qi, b - _cross(t, a))
    if s is None:
        return torch.cat([ra, rb], dim=-1)
    c = u[..., 6:7]
    return torch.cat([s * ra, rb, c - (t * a).sum(-1, keepdim=True)], dim=-1)


# ----------------------------------------------------------------------------------------------
# exp / log
# ----------------------------------------------------------------------------------------------
def _so3_left_jacobian_coeffs(th2: torch.Tensor):
    """``B = (1 - cos th)/th^2`` and ``C = (th - sin th)/th^3`` with Taylor series near 0."""
    small = th2 < SMALL_ANGLE**2
    th2_safe = torch.where(small, torch.ones_like(th2), th2)
    th = torch.sqrt(th2_safe)
    B_big = 2.0 * torch.sin(0.5 * th) ** 2 / th2_safe  # 1 - cos = 2 sin^2(th/2): no cancellation
    C_big = (th - torch.sin(th)) / (th2_safe * th)
    B_small = 0.5 - th2 / 24.0 + th2 * th2 / 720.0 - th2 * th2 * th2 / 40320.0
    C_small = 1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0 - th2 * th2 * th2 / 362880.0
    return torch.where(small, B_small, B_big), torch.where(small, C_small, C_big)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """SE3 exponential ``(..., 6) -> (..., 7)``, tangent ``[v, w]``."""
    v, w = xi[..., :3], xi[..., 3:6]
    th2 = _sq_norm(w)
    B, C = _so3_left_jacobian_coeffs(th2)
    wv = _cross(w, v)
    t = v + B * wv + C * _cross(w, wv)
    return torch.cat([t, so3_exp(w)], dim=-1)


def se3_log(X: torch.Tensor) -> torch.Tensor:
    """SE3 logarithm ``(..., 7) -> (..., 6)``; rotation angle in ``[0, pi]``."""
    t, q = X[..., :3], X[..., 3:7]
    w, th2, half_cot = _so3_log_parts(q)
    small = th2 < SMALL_ANGLE**2
    th2_safe = torch.where(small, torch.ones_like(th2), th2)
    # V^-1 = I - 1/2 [w]x + D [w]x^2 with D = (1 - (th/2) cot(th/2)) / th^2
    D_big = (1.0 - half_cot) / th2_safe
    D_small = 1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0 + th2 * th2 * th2 / 1209600.0
    D = torch.where(small, D_small, D_big)
    wt = _cross(w, t)
    v = t - 0.5 * wt + D * _cross(w, wt)
    return torch.cat([v, w], dim=-1)


def _sim3_V(w: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """``V = int_0^1 exp(tau ([w]x + sigma I)) dtau`` as ``(..., 3, 3)``.

    Exact and smooth everywhere: the top-right block of ``expm([[G, I], [0, 0]])`` with
    ``G = [w]x + sigma I``.
    """
    G = hat(w) + sigma[..., None] * torch.eye(3, dtype=w.dtype, device=w.device)
    Z = torch.zeros_like(G)
    Id = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(G)
    block = torch.cat([torch.cat([G, Id], -1), torch.cat([Z, Z], -1)], -2)
    return torch.linalg.matrix_exp(block)[..., :3, 3:]


def sim3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Sim3 exponential ``(..., 7) -> (..., 8)``, tangent ``[v, w, sigma]``, scale ``s = e^sigma``."""
    v, w, sig = xi[..., :3], xi[..., 3:6], xi[..., 6:7]
    V = _sim3_V(w, sig)
    t = (V @ v[..., None])[..., 0]
    return torch.cat([t, so3_exp(w), torch.exp(sig)], dim=-1)


def sim3_log(X: torch.Tensor) -> torch.Tensor:
    """Sim3 logarithm ``(..., 8) -> (..., 7)``."""
    t, q, s = _split(X)
    w = so3_log(q)
    sig = torch.log(s)
    V = _sim3_V(w, sig)
    v = torch.linalg.solve(V, t[..., None])[..., 0]
    return torch.cat([v, w, sig], dim=-1)


def exp(xi: torch.Tensor) -> torch.Tensor:
    """Exponential map; tangent size 6 -> SE3, 7 -> Sim3."""
    if xi.shape[-1] == SE3_DOF:
        return se3_exp(xi)
    if xi.shape[-1] == SIM3_DOF:
        return sim3_exp(xi)
    raise ValueError(f"expected tangents (..., 6) or (..., 7), got shape {tuple(xi.shape)}")


def log(X: torch.Tensor) -> torch.Tensor:
    """Logarithm map; SE3 ``(..., 7) -> (..., 6)``, Sim3 ``(..., 8) -> (..., 7)``."""
    _check_group(X)
    return se3_log(X) if X.shape[-1] == SE3_DIM else sim3_log(X)


def retr(X: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    """Left retraction ``Exp(dx) * X`` (DROID's update of world-to-camera poses)."""
    return mul(exp(dx), X)


def identity(*batch: int, sim3: bool = False, dtype=torch.float32, device=None) -> torch.Tensor:
    """Identity elements of shape ``(*batch, 7)`` (or ``(*batch, 8)`` with ``sim3``)."""
    dim = SIM3_DIM if sim3 else SE3_DIM
    X = torch.zeros(*batch, dim, dtype=dtype, device=device)
    X[..., 6] = 1.0
    if sim3:
        X[..., 7] = 1.0
    return X


def se3_to_sim3(X: torch.Tensor) -> torch.Tensor:
    """Append unit scale: ``(..., 7) -> (..., 8)``."""
    return torch.cat([X, torch.ones_like(X[..., :1])], dim=-1)


def sim3_to_se3(X: torch.Tensor) -> torch.Tensor:
    """Drop the scale (the rigid part of ``s R p + t`` is ``(R, t)``): ``(..., 8) -> (..., 7)``."""
    return X[..., :7]


class _Group:
    """Namespace giving ``SE3.exp`` etc.; all functions are the module-level ones."""

    dim: int
    dof: int
    inv = staticmethod(inv)
    mul = staticmethod(mul)
    act = staticmethod(act)
    adj = staticmethod(adj)
    adjT = staticmethod(adjT)
    adjoint_matrix = staticmethod(adjoint_matrix)
    to_matrix = staticmethod(to_matrix)


class SE3(_Group):
    """SE3 helpers: ``SE3.exp``, ``SE3.log``, ``SE3.identity``, ``SE3.from_matrix`` and the generic ops."""

    dim = SE3_DIM
    dof = SE3_DOF
    exp = staticmethod(se3_exp)
    log = staticmethod(se3_log)

    @staticmethod
    def identity(*batch: int, dtype=torch.float32, device=None) -> torch.Tensor:
        return identity(*batch, sim3=False, dtype=dtype, device=device)

    @staticmethod
    def from_matrix(M: torch.Tensor) -> torch.Tensor:
        return from_matrix(M, sim3=False)

    @staticmethod
    def retr(X: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
        return mul(se3_exp(dx), X)


class Sim3(_Group):
    """Sim3 helpers: ``Sim3.exp``, ``Sim3.log``, ``Sim3.identity``, ``Sim3.from_matrix`` and the generic ops."""

    dim = SIM3_DIM
    dof = SIM3_DOF
    exp = staticmethod(sim3_exp)
    log = staticmethod(sim3_log)

    @staticmethod
    def identity(*batch: int, dtype=torch.float32, device=None) -> torch.Tensor:
        return identity(*batch, sim3=True, dtype=dtype, device=device)

    @staticmethod
    def from_matrix(M: torch.Tensor) -> torch.Tensor:
        return from_matrix(M, sim3=True)

    @staticmethod
    def retr(X: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
        return mul(sim3_exp(dx), X)
