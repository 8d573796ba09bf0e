"""Tests of stvo.geom.projective: Jacobians vs autograd and finite differences, identity warps,
intrinsics helpers vs cv2.resize, and photo-consistency of a ground-truth warp on TartanAir."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from stvo.geom import lie
from stvo.geom import projective as P

DT = torch.float64


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Small tensors: one intra-op thread is as fast, and avoids oversubscribing the shared 2 cores."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _random_problem(sim3: bool, seed: int, N: int = 3, h: int = 5, w: int = 6):
    g = torch.Generator().manual_seed(seed)
    xi = torch.randn(N, 7 if sim3 else 6, generator=g, dtype=DT) * 0.15
    poses = lie.exp(xi)
    disps = 0.4 + 0.6 * torch.rand(N, h, w, generator=g, dtype=DT)  # depths 1..2.5
    K = torch.stack(
        [
            torch.tensor([w * 1.1, w * 0.9, (w - 1) / 2, (h - 1) / 2], dtype=DT)
            + 0.3 * torch.randn(4, generator=g, dtype=DT)
            for _ in range(N)
        ]
    )
    ii = torch.tensor([0, 1, 2, 0, 2])
    jj = torch.tensor([1, 2, 0, 2, 1])
    return poses, disps, K, ii, jj


def _coords_perturbed(poses, disps, K, ii, jj, delta, ddisp):
    """coords with T_k <- Exp(delta_k) T_k and disps + ddisp."""
    return P.reproject(lie.retr(poses, delta), disps + ddisp, K, ii, jj).coords


@pytest.mark.parametrize("sim3", [False, True])
def test_jacobians_match_autograd(sim3):
    poses, disps, K, ii, jj = _random_problem(sim3, seed=1)
    out = P.reproject(poses, disps, K, ii, jj, jacobian=True)
    assert out.valid.min() == 1.0
    D = 7 if sim3 else 6
    assert out.Ji.shape == (5, 5, 6, 2, D) and out.Jz.shape == (5, 5, 6, 2, 1)
    N = poses.shape[0]
    delta0 = torch.zeros(N, D, dtype=DT)
    dd0 = torch.zeros_like(disps)
    Jpose, Jdisp = torch.autograd.functional.jacobian(
        lambda d, z: _coords_perturbed(poses, disps, K, ii, jj, d, z), (delta0, dd0), vectorize=True
    )  # (E,h,w,2,N,D), (E,h,w,2,N,h,w)
    e = torch.arange(len(ii))
    Ji_auto = Jpose[e, :, :, :, ii]  # (E,h,w,2,D)
    Jj_auto = Jpose[e, :, :, :, jj]
    torch.testing.assert_close(out.Ji, Ji_auto, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(out.Jj, Jj_auto, rtol=1e-9, atol=1e-9)
    h, w = disps.shape[-2:]
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    # coords[e, y, x] depends on disps[ii[e], y, x] only
    Jz_auto = Jdisp[e[:, None, None], yy, xx, :, ii[:, None, None], yy, xx]  # (E,h,w,2)
    torch.testing.assert_close(out.Jz[..., 0], Jz_auto, rtol=1e-9, atol=1e-9)
    # and nothing else: the off-diagonal depth derivatives vanish
    mask = torch.ones_like(Jdisp, dtype=torch.bool)
    mask[e[:, None, None], yy, xx, :, ii[:, None, None], yy, xx] = False
    assert Jdisp[mask].abs().max() == 0


@pytest.mark.parametrize("sim3", [False, True])
def test_jacobians_match_central_differences(sim3):
    poses, disps, K, ii, jj = _random_problem(sim3, seed=2)
    out = P.reproject(poses, disps, K, ii, jj, jacobian=True)
    D = 7 if sim3 else 6
    N = poses.shape[0]
    eps = 1e-6
    zero_d = torch.zeros(N, D, dtype=DT)
    e = torch.arange(len(ii))
    for k in range(D):
        for which, J in (("i", out.Ji), ("j", out.Jj)):
            idx = ii if which == "i" else jj
            # perturb, per edge, only the pose on that side: do it edge by edge through a delta on
            # every pose, then keep edges whose other pose is different (all edges here have ii != jj)
            fd = torch.empty_like(out.coords)
            for n in range(N):
                dp = zero_d.clone()
                dp[n, k] = eps
                cp = _coords_perturbed(poses, disps, K, ii, jj, dp, 0.0)
                cm = _coords_perturbed(poses, disps, K, ii, jj, -dp, 0.0)
                sel = idx == n
                fd[sel] = ((cp - cm) / (2 * eps))[sel]
            torch.testing.assert_close(J[..., k], fd, rtol=1e-6, atol=1e-6)
    cp = _coords_perturbed(poses, disps, K, ii, jj, zero_d, eps)
    cm = _coords_perturbed(poses, disps, K, ii, jj, zero_d, -eps)
    torch.testing.assert_close(out.Jz[..., 0], (cp - cm) / (2 * eps), rtol=1e-6, atol=1e-6)
    assert e.numel() == 5


@pytest.mark.parametrize("sim3", [False, True])
def test_identity_motion_returns_pixel_grid(sim3):
    poses, disps, K, _, _ = _random_problem(sim3, seed=3, h=7, w=9)
    same = torch.stack([poses[1], poses[1]])  # two frames with the same pose: G_ij = identity
    d2 = disps[:2]
    K2 = torch.stack([K[0], K[0]])
    ii, jj = torch.tensor([0, 1]), torch.tensor([1, 0])
    out = P.reproject(same, d2, K2, ii, jj)
    grid = P.coords_grid(7, 9, dtype=DT)
    torch.testing.assert_close(out.coords, grid.expand(2, 7, 9, 2), rtol=0, atol=1e-12)
    assert out.valid.min() == 1.0
    flow, valid = P.induced_flow(same, d2, K2, ii, jj)
    assert flow.abs().max() < 1e-12
    # zero motion -> zero frame distance
    assert P.frame_distance(same, d2, K2, ii, jj).abs().max() < 1e-12


def test_coords_grid_and_backproject_project_roundtrip():
    g = P.coords_grid(3, 4)
    assert g.shape == (3, 4, 2) and g[2, 3].tolist() == [3.0, 2.0]
    K = torch.tensor([50.0, 60.0, 1.7, 1.2], dtype=DT)
    disps = torch.full((3, 4), 0.5, dtype=DT)
    X = P.backproject(disps, K)
    assert X.shape == (3, 4, 4)
    torch.testing.assert_close(X[..., 2], torch.ones(3, 4, dtype=DT))
    torch.testing.assert_close(P.project(X, K), g.to(DT))
    # metric point: xyz / disp is the 3D point at depth 2
    pt = X[1, 2, :3] / X[1, 2, 3]
    assert pt[2] == 2.0 and abs(50.0 * pt[0] / pt[2] + 1.7 - 2.0) < 1e-12


def test_validity_and_depth_clamp():
    """Points behind camera j are invalid; DROID's Z clamp keeps coordinates finite."""
    poses = torch.stack([lie.SE3.identity(dtype=DT), lie.SE3.identity(dtype=DT)])
    poses[1, 2] = -1.5  # camera j is 1.5 m further along +z (world-to-camera translation)
    depth = torch.tensor([[1.0, 2.0, 1.55, 1.6]], dtype=DT)  # z_j = z_i - 1.5
    disps = torch.stack([1.0 / depth, 1.0 / depth])
    K = torch.tensor([[10.0, 10.0, 1.5, 0.0]], dtype=DT).expand(2, 4)
    out = P.reproject(poses, disps, K, torch.tensor([0]), torch.tensor([1]), jacobian=True)
    ratio = (depth - 1.5) / depth  # homogeneous depth z_j / z_i
    torch.testing.assert_close(out.valid[0], (ratio > P.MIN_DEPTH).to(DT))
    assert out.valid[0].tolist() == [[0.0, 1.0, 0.0, 0.0]]
    assert torch.isfinite(out.coords).all() and torch.isfinite(out.Ji).all() and torch.isfinite(out.Jz).all()


def test_translation_only_flow_and_frame_distance():
    """Pure rotation: translation-only flow is 0, full flow is not; the distance mixes them by beta."""
    g = torch.Generator().manual_seed(4)
    rot = lie.SE3.exp(torch.tensor([0.0, 0.0, 0.0, 0.0, 0.02, 0.0], dtype=DT))
    poses = torch.stack([lie.SE3.identity(dtype=DT), rot])
    disps = 0.5 + 0.5 * torch.rand(2, 6, 8, generator=g, dtype=DT)
    K = torch.tensor([[8.0, 8.0, 3.5, 2.5]], dtype=DT).expand(2, 4)
    ii, jj = torch.tensor([0]), torch.tensor([1])
    ft, _ = P.induced_flow(poses, disps, K, ii, jj, translation_only=True)
    assert ft.abs().max() < 1e-12
    ff, vf = P.induced_flow(poses, disps, K, ii, jj)
    mean_full = ff.norm(dim=-1).mean()
    assert vf.min() == 1.0 and mean_full > 0.1
    for beta in (0.3, 0.5, 1.0):
        d = P.frame_distance(poses, disps, K, ii, jj, beta=beta, bidirectional=False)
        torch.testing.assert_close(d[0], beta * mean_full, rtol=1e-12, atol=1e-12)
    # an edge whose points all land behind camera j -> DROID's 1000
    back = torch.stack([lie.SE3.identity(dtype=DT), lie.SE3.identity(dtype=DT)])
    back[1, 2] = -10.0
    d = P.frame_distance(back, disps, K, ii, jj, bidirectional=False)
    assert d.item() == P.FRAME_DISTANCE_FAR
    with pytest.raises(ValueError):
        P.reproject(poses, disps, K, ii, jj, jacobian=True, translation_only=True)


def _blob_image(h, w, u, v, sigma):
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.exp(-((xs - u) ** 2 + (ys - v) ** 2) / (2 * sigma**2)).astype(np.float32)


def _centroid(img):
    ys, xs = np.mgrid[0 : img.shape[0], 0 : img.shape[1]].astype(np.float64)
    m = img.astype(np.float64)
    return (m * xs).sum() / m.sum(), (m * ys).sum() / m.sum()


@pytest.mark.parametrize("interp", [cv2.INTER_LINEAR, cv2.INTER_AREA, cv2.INTER_CUBIC])
@pytest.mark.parametrize("size", [(64, 48), (100, 75), (320, 240)])
def test_scale_intrinsics_matches_cv2_resize(interp, size):
    """A known 3D point rendered as a blob lands, after cv2.resize, where the scaled K projects it."""
    W, H = 160, 120
    K = np.array([150.0, 140.0, 79.3, 61.1])
    point = np.array([0.21, -0.13, 2.0])
    u, v = K[0] * point[0] / point[2] + K[2], K[1] * point[1] / point[2] + K[3]
    img = _blob_image(H, W, u, v, sigma=6.0)
    new_w, new_h = size
    out = cv2.resize(img, (new_w, new_h), interpolation=interp)
    Ks = P.scale_intrinsics(K, new_w / W, new_h / H)
    u2, v2 = Ks[0] * point[0] / point[2] + Ks[2], Ks[1] * point[1] / point[2] + Ks[3]
    cu, cv_ = _centroid(out)
    assert abs(cu - u2) < 0.02 and abs(cv_ - v2) < 0.02
    # the naive K * s is off by (s - 1) / 2 pixels: the test can tell the two apart
    s = new_w / W
    if abs(s - 1) > 0.2:
        assert abs(cu - (K[0] * s * point[0] / point[2] + K[2] * s)) > 0.05
    # torch in, torch out, same numbers
    Kt = P.scale_intrinsics(torch.tensor(K), new_w / W, new_h / H)
    np.testing.assert_allclose(Kt.numpy(), Ks, rtol=0, atol=1e-12)


def test_crop_and_downsample_intrinsics():
    W, H = 160, 120
    K = np.array([150.0, 140.0, 79.3, 61.1])
    img = _blob_image(H, W, 90.25, 70.5, sigma=4.0)
    x0, y0 = 17, 9
    crop = img[y0 : y0 + 96, x0 : x0 + 128]
    Kc = P.crop_intrinsics(K, x0, y0)
    cu, cv_ = _centroid(crop)
    # same ray -> same normalised coordinates before and after the crop
    assert abs((cu - Kc[2]) / Kc[0] - (90.25 - K[2]) / K[0]) < 1e-6
    assert abs((cv_ - Kc[3]) / Kc[1] - (70.5 - K[3]) / K[1]) < 1e-6
    Kd = P.downsample_intrinsics(torch.tensor([160.0, 160.0, 160.0, 120.0]))
    assert Kd.tolist() == [20.0, 20.0, 20.0, 15.0]  # DROID: K / 8, no half-pixel shift
    assert P.downsample_intrinsics(K, 4).tolist() == (K / 4).tolist()


# ----------------------------------------------------------------------------------------------
# real data: TartanAir P000, ground-truth depth and poses
# ----------------------------------------------------------------------------------------------
# OpenCV camera axes (x right, y down, z forward) expressed in TartanAir's NED camera axes
# (x forward, y right, z down): columns are the NED coordinates of the OpenCV axes.
_CV_TO_NED = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _tartanair_T_wc_cv(row: np.ndarray) -> np.ndarray:
    """4x4 camera-to-world (OpenCV camera axes, NED world) from a ``tx ty tz qx qy qz qw`` row."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(row[3:7]).as_matrix()
    T[:3, 3] = row[:3]
    Pm = np.eye(4)
    Pm[:3, :3] = _CV_TO_NED
    return T @ Pm


def _tartanair_warp_errors(root, poses_txt, i, j, T_wc_fn):
    """Warp frame j into frame i with GT depth of i; abs grey errors at valid pixels, valid mask."""
    grey = [
        cv2.imread(str(root / "image_left" / f"{k:06d}_left.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
        for k in (i, j)
    ]
    depth = np.load(root / "depth_left" / f"{i:06d}_left_depth.npy").astype(np.float64)
    T_cw = np.stack([np.linalg.inv(T_wc_fn(poses_txt[k])) for k in (i, j)])
    poses_cw = lie.from_matrix(torch.tensor(T_cw))
    disps = torch.tensor(1.0 / depth)[None].expand(2, -1, -1).contiguous()
    K = torch.tensor([[160.0, 160.0, 160.0, 120.0]], dtype=DT).expand(2, 4)
    out = P.reproject(poses_cw, disps, K, torch.tensor([0]), torch.tensor([1]))
    coords = out.coords[0].numpy().astype(np.float32)
    warped = cv2.remap(grey[1], coords[..., 0], coords[..., 1], cv2.INTER_LINEAR)
    inside = (coords[..., 0] >= 0) & (coords[..., 0] <= 319) & (coords[..., 1] >= 0) & (coords[..., 1] <= 239)
    valid = (out.valid[0].numpy() > 0) & inside
    return np.abs(warped - grey[0]), np.abs(grey[1] - grey[0]), valid, grey[0]


def _tartanair_T_wc_ned_as_cv(row: np.ndarray) -> np.ndarray:
    """The classic mistake: NED camera axes taken for OpenCV axes."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(row[3:7]).as_matrix()
    T[:3, 3] = row[:3]
    return T


@pytest.mark.parametrize("pair", [(0, 2), (10, 13), (30, 34)])
def test_tartanair_ground_truth_warp_is_photo_consistent(shared_data, pair):
    root = shared_data / "tartanair" / "P000_320x240"
    poses_txt = np.loadtxt(root / "pose_left.txt")
    err, err_identity, valid, grey0 = _tartanair_warp_errors(root, poses_txt, *pair, _tartanair_T_wc_cv)
    assert valid.mean() > 0.9
    med = float(np.median(err[valid]))
    assert med < 10.0, f"median grey difference {med:.2f}"
    # the warp explains the motion: on textured pixels (top gradient quartile) the un-warped
    # images differ several times more than the warped ones
    gm = np.hypot(cv2.Sobel(grey0, cv2.CV_32F, 1, 0), cv2.Sobel(grey0, cv2.CV_32F, 0, 1))
    tex = valid & (gm > np.percentile(gm, 75))
    med_tex, med_tex_identity = float(np.median(err[tex])), float(np.median(err_identity[tex]))
    assert med_tex < 0.6 * med_tex_identity, (med_tex, med_tex_identity)
    # a wrong axis convention breaks it: fewer valid pixels or a larger error
    werr, _, wvalid, _ = _tartanair_warp_errors(root, poses_txt, *pair, _tartanair_T_wc_ned_as_cv)
    wtex = wvalid & (gm > np.percentile(gm, 75))
    assert wvalid.mean() < 0.5 or float(np.median(werr[wtex])) > 1.3 * med_tex


@pytest.mark.parametrize("sim3", [False, True])
def test_reproject_planar_equals_reproject(sim3):
    """The BA's planar layout holds the same values as reproject(jacobian=True), clamped points included."""
    poses, disps, K, ii, jj = _random_problem(sim3, seed=7)
    tz = float(lie.mul(poses[1], lie.inv(poses[0]))[2])
    disps[0, 0, 0] = -5.0 / tz  # homogeneous depth ~1 - 5 in camera 1: clamp and validity exercised
    ref = P.reproject(poses, disps, K, ii, jj, jacobian=True)
    out = P.reproject_planar(poses, disps, K, ii, jj)
    E, h, w = ref.coords.shape[:3]
    D = ref.Jj.shape[-1]
    assert out.Jj.shape == (E, D, 2, h * w) and out.Jz.shape == (E, 2, h * w)
    torch.testing.assert_close(out.coords, ref.coords.reshape(E, h * w, 2).transpose(1, 2), rtol=0, atol=1e-12)
    torch.testing.assert_close(out.valid, ref.valid.reshape(E, h * w), rtol=0, atol=0)
    assert float(ref.valid.min()) == 0.0  # the clamped point is exercised
    torch.testing.assert_close(out.Jj, ref.Jj.reshape(E, h * w, 2, D).permute(0, 3, 2, 1), rtol=0, atol=1e-12)
    torch.testing.assert_close(out.Jz, ref.Jz.reshape(E, h * w, 2).transpose(1, 2), rtol=0, atol=1e-12)
    torch.testing.assert_close(lie.to_matrix(out.Gij), lie.to_matrix(lie.mul(poses[jj], lie.inv(poses[ii]))))
