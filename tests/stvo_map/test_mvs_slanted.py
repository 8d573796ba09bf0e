"""MVS depth uncertainty, the dominant slanted plane, the second sweep direction, and fusion's
uncertainty-following agreement tolerance."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stvo.geom.pinhole import invert_poses
from stvo_map.fusion.tsdf import consistency_counts
from stvo_map.mvs import MVSConfig
from stvo_map.mvs.planes import dominant_plane, gravity_from_cameras, ground_family, plane_family
from stvo_map.mvs.sweep import _warp_params, plane_sweep
from stvo_map.mvs.uncertainty import MATCH_SIGMA_PX, inverse_depth_sigma, parallax_rate

CPU = torch.device("cpu")
H, W = 96, 160
INTR = np.array([100.0, 100.0, 79.5, 47.5])
CAM_HEIGHT = 1.5  # the road plane y = CAM_HEIGHT in the camera frame (OpenCV: y down)
FAR_WALL = 40.0  # a textured fronto-parallel wall closes the view above the horizon


def _pose(t):
    T = np.eye(4)
    T[:3, 3] = t
    return T


def _texture(seed=0, n=256):
    """A smooth random texture in [0, 1] (noise blurred over 2 texels)."""
    import cv2

    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((n, n)).astype(np.float32), (0, 0), 2.0)
    return (tex - tex.min()) / (tex.max() - tex.min())


def _sample(tex, a, b, texel):
    """Bilinear texture lookup at plane coordinates (a, b) in metres, wrapping around."""
    n = tex.shape[0]
    x, y = a / texel, b / texel
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    i0, j0 = y0.astype(int) % n, x0.astype(int) % n
    i1, j1 = (i0 + 1) % n, (j0 + 1) % n
    return ((1 - fy) * ((1 - fx) * tex[i0, j0] + fx * tex[i0, j1]) + fy * ((1 - fx) * tex[i1, j0] + fx * tex[i1, j1]))


def _road_view(T_wc, tex_road, tex_wall):
    """Grey image and depth of a camera over a textured road with a far wall (world = first camera)."""
    fx, fy, cx, cy = INTR
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays_c = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
    R, t = T_wc[:3, :3], T_wc[:3, 3]
    rays_w = rays_c @ R.T
    s_road = np.where(rays_w[..., 1] > 1e-9, (CAM_HEIGHT - t[1]) / np.maximum(rays_w[..., 1], 1e-9), np.inf)
    s_wall = (FAR_WALL - t[2]) / rays_w[..., 2]
    road = s_road < s_wall
    s = np.where(road, s_road, s_wall)
    X = t + rays_w * s[..., None]
    img = np.where(road, _sample(tex_road, X[..., 0], X[..., 2], 0.05), _sample(tex_wall, X[..., 0], X[..., 1], 0.3))
    depth = s * 1.0  # the rays have r_z = 1 in the camera frame: s is the z-depth
    return img.astype(np.float32), depth, road


@pytest.fixture(scope="module")
def road():
    """A reference camera and three source cameras behind it on a straight road (forward motion,
    as a car's keyframes: KITTI), with the true depth of the reference."""
    tex_road, tex_wall = _texture(0), _texture(1)
    poses = [_pose([0, 0, 0])] + [_pose([0.05 * k, 0, -0.6 * k]) for k in (1, 2, 3)]
    views = [_road_view(T, tex_road, tex_wall) for T in poses]
    imgs = torch.as_tensor(np.stack([v[0] for v in views]))
    return imgs, np.stack(poses), views[0][1], views[0][2]


def test_parallax_rate_matches_finite_differences():
    import cv2

    T = _pose([0.3, -0.1, 0.2])
    T[:3, :3] = cv2.Rodrigues(np.array([0.02, -0.03, 0.01]))[0]
    A, b = _warp_params(H, W, INTR, INTR[None], T[None], CPU)
    A, b = A.double(), b.double()
    inv = torch.full((H * W,), 0.25, dtype=torch.float64)

    def proj(w):
        x = A + b[:, :, None] * w.reshape(1, 1, -1)
        return x[:, :2] / x[:, 2:3]

    eps = 1e-6
    fd = (proj(inv + eps) - proj(inv - eps)) / (2 * eps)  # (1, 2, P)
    rate = parallax_rate(A, b, inv, H, W)
    seen = rate > 0
    assert seen.float().mean() > 0.5
    np.testing.assert_allclose(rate[seen].numpy(), fd.norm(dim=1)[seen].numpy(), rtol=1e-5)


def test_inverse_depth_sigma_of_a_lateral_baseline_is_analytic():
    """A pure sideways baseline b moves every pixel by fx * b per unit of inverse depth."""
    depth = torch.full((H, W), 4.0)
    b = 0.2
    T = np.stack([_pose([-b, 0, 0]), _pose([0, 0, 0])])  # the second source has no baseline
    s = inverse_depth_sigma(depth, INTR, np.stack([INTR, INTR]), T).numpy()
    inner = s[:, 30:-30]  # pixels that stay inside the first source image
    np.testing.assert_allclose(inner, MATCH_SIGMA_PX / (INTR[0] * b), rtol=1e-5)
    none = inverse_depth_sigma(depth, INTR, INTR[None], T[1:]).numpy()
    assert np.isinf(none).all()  # no parallax: no depth information at all


def test_dominant_plane_finds_the_road_and_not_a_wall(road):
    _, _, depth, on_road = road
    valid = np.isfinite(depth) & (depth > 0)
    found = dominant_plane(depth, valid, INTR)
    assert found is not None
    n, rho, nr = found
    assert np.degrees(np.arccos(abs(n[1]))) < 1.0  # the road normal is the camera's y axis
    assert rho == pytest.approx(CAM_HEIGHT, rel=0.01)
    wall = np.full((H, W), 3.0)  # a fronto-parallel wall: already what the planes sweep
    assert dominant_plane(wall, np.ones_like(wall, bool), INTR) is None
    fam = plane_family(depth, valid, INTR, 0.01, 64)
    assert fam is not None and fam.rho_min < CAM_HEIGHT < fam.rho_max


def test_slanted_sweep_recovers_the_road_under_forward_motion(road):
    imgs, poses, depth, on_road = road
    T_cw = invert_poses(poses)
    T_src_ref = T_cw[1:] @ poses[0]
    d_min, d_max = 1.0, 2 * FAR_WALL
    cfg = MVSConfig(device="cpu", progress=False)
    inv_step = (1 / d_min - 1 / d_max) / (cfg.num_planes - 1)
    fam = plane_family(depth, np.isfinite(depth), INTR, inv_step, cfg.num_planes)
    intr_src = np.stack([INTR] * 3)
    errs = {}
    for name, f in (("fronto", None), ("slanted", fam)):
        res = plane_sweep(imgs[0], imgs[1:], INTR, intr_src, T_src_ref, d_min, d_max, cfg, f)
        rel = np.abs(res.depth.numpy() - depth) / depth
        near = on_road & (depth < 12.0)  # the road where the sources still see it
        near[-4:] = False
        errs[name] = (np.median(rel[near]), np.mean(rel[near] < 0.05))
    # measured: fronto-parallel median error 0.00X, slanted 0.00X
    assert errs["slanted"][0] < 0.02
    assert errs["slanted"][1] > 0.8
    assert errs["slanted"][0] < errs["fronto"][0]


def test_fusion_tolerance_follows_the_depth_uncertainty():
    """Two keyframes see a wall 4 m away; the second's depth is 5 % too far. With a 2 % relative
    tolerance they disagree; with inverse-depth uncertainties that make 5 % a 1.2-sigma
    difference they agree; the cap (the TSDF band, 6.25 % of the depth) still rejects a 10 % error
    however uncertain."""
    depth = np.full((2, H, W), 4.0)
    poses = np.stack([_pose([0, 0, 0]), _pose([0.2, 0, 0])])
    intr = np.stack([INTR, INTR])
    valid = np.ones_like(depth, bool)
    far = depth.copy()
    far[1] *= 1.05
    c0, _ = consistency_counts(far, valid, poses, intr, 1, 0.02)
    inside = c0[0] > -1
    inside[:, :30] = False  # pixels of keyframe 0 that keyframe 1 sees (inside its pixel grid)
    inside[-1] = False
    inside[:, -1] = False
    assert c0[0][inside].max() == 0
    sigma_z = 0.03 * 4.0  # 3 % of the depth per keyframe: the difference has sd 4.2 %
    inv_sigma = np.full_like(depth, sigma_z / 4.0**2)
    c1, _ = consistency_counts(far, valid, poses, intr, 1, 0.02, inv_sigma=inv_sigma, sigma_tol=2.0)
    assert c1[0][inside].min() == 1
    wrong = depth.copy()
    wrong[1] *= 1.1
    c2, _ = consistency_counts(wrong, valid, poses, intr, 1, 0.02, inv_sigma=np.full_like(depth, np.inf))
    assert c2[0][inside].max() == 0


def test_family_sweep_on_its_band_of_rows_equals_the_whole_image(road):
    """The family is swept only on the rows whose rays meet its planes (plus the filters' reach):
    those rows get exactly what a sweep of the whole image gives them."""
    from stvo_map.mvs.sweep import _family_hypotheses, _sweep_family, _sweep_level

    imgs, poses, depth, _ = road
    T_src_ref = invert_poses(poses)[1:] @ poses[0]
    cfg = MVSConfig(device="cpu", progress=False, num_planes=16)
    fam = plane_family(depth, np.isfinite(depth), INTR, 0.06, cfg.num_planes)
    intr_src = np.stack([INTR] * 3)
    band = _sweep_family(imgs[0], imgs[1:], INTR, intr_src, T_src_ref, fam, cfg.num_planes, cfg)
    hyp, step, ok = _family_hypotheses(fam, INTR, H, W, cfg.num_planes, CPU)
    full = _sweep_level(imgs[0], imgs[1:], INTR, intr_src, T_src_ref, hyp, step, cfg, peak_ratio=True, hyp_ok=ok)
    rows = ok.reshape(H, W).any(1).numpy()
    assert 0.3 < rows.mean() < 0.7  # the road: the rows below the horizon
    assert torch.equal(band.ok[rows], full.ok[rows])
    m = full.ok[rows]
    # equal up to float rounding: the box filters' running sums start at another row (measured:
    # 0.8 % of the pixels differ, by at most 0.13 % of the inverse depth, through the parabola)
    d_inv = ((band.inv[rows][m] - full.inv[rows][m]).abs() / full.inv[rows][m]).numpy()
    assert np.median(d_inv) < 1e-6 and d_inv.max() < 5e-3
    torch.testing.assert_close(band.cost[rows][m], full.cost[rows][m], rtol=1e-4, atol=1e-4)
    assert not band.ok[~rows].any()


def test_gravity_from_upright_cameras_and_none_from_rolled_ones():
    import cv2

    rng = np.random.default_rng(0)
    down = np.array([0.1, 0.99, -0.1])
    down /= np.linalg.norm(down)
    # cameras whose y axis is within ~6 degrees of `down`, yawing freely about it
    R_align = cv2.Rodrigues(np.cross([0, 1, 0], down) / np.linalg.norm(np.cross([0, 1, 0], down))
                            * np.arccos(down[1]))[0]
    T = []
    for _ in range(20):
        yaw = cv2.Rodrigues(np.array([0, rng.uniform(-np.pi, np.pi), 0]))[0]
        tilt = cv2.Rodrigues(rng.normal(0, 0.05, 3))[0]
        Tk = np.eye(4)
        Tk[:3, :3] = R_align @ yaw @ tilt
        T.append(Tk)
    T = np.stack(T)
    # two outliers held sideways
    T[0, :3, :3] = T[0, :3, :3] @ cv2.Rodrigues(np.array([0, 0, np.pi / 2]))[0]
    T[1, :3, :3] = T[1, :3, :3] @ cv2.Rodrigues(np.array([0, 0, -np.pi / 2]))[0]
    g = gravity_from_cameras(T)
    assert np.degrees(np.arccos(g @ down)) < 3.0
    rolled = T.copy()
    for k in range(20):  # every roll angle: no consensus
        rolled[k, :3, :3] = T[k, :3, :3] @ cv2.Rodrigues(np.array([0, 0, 2 * np.pi * k / 20]))[0]
    assert gravity_from_cameras(rolled) is None


def test_ground_family_holds_the_road_and_the_sweep_recovers_it(road):
    imgs, poses, depth, on_road = road
    down_c = poses[0, :3, :3].T @ gravity_from_cameras(poses)  # upright cameras: the camera's y axis
    np.testing.assert_allclose(down_c, [0, 1, 0], atol=1e-9)
    # a blurred, biased depth (as the BA's) still centres the family near the true height
    rough = np.where(np.isfinite(depth), depth * 1.2, 0.0)
    fam = ground_family(down_c, rough, rough > 0, INTR, 0.016, 64)
    assert fam.rho_min < CAM_HEIGHT < fam.rho_max
    T_src_ref = invert_poses(poses)[1:] @ poses[0]
    cfg = MVSConfig(device="cpu", progress=False)
    res = plane_sweep(imgs[0], imgs[1:], INTR, np.stack([INTR] * 3), T_src_ref, 1.0, 2 * FAR_WALL, cfg, fam)
    rel = np.abs(res.depth.numpy() - depth) / depth
    near = on_road & (depth < 12.0)
    near[-4:] = False
    assert np.median(rel[near]) < 0.02  # measured 0.006 (fronto-parallel planes only: 0.029)


def test_view_scoring_depth_takes_the_ground_where_the_ba_depth_misses_or_overshoots_it(road):
    from stvo_map.mvs.pipeline import _with_planes
    from stvo_map.mvs.planes import PlaneFamily

    _, _, depth, on_road = road
    fam = PlaneFamily(normal=np.array([0.0, 1.0, 0.0]), rho_min=0.5, rho_max=5.0, rho=CAM_HEIGHT, num_planes=8)
    g = fam.depth(INTR, H, W)
    truth = np.where(on_road, depth, 0.0)
    np.testing.assert_allclose(g[on_road], truth[on_road], rtol=1e-9)  # rho / (n . r): the road itself
    assert (g[: int(INTR[3]) + 1] == 0).all()  # rays at or above the horizon miss it
    ba = np.where(np.isfinite(depth), depth, 0.0)
    ba[70:] = 0.0  # the BA depth misses the near road ...
    ba[60:70] *= 2.0  # ... or is twice too far there
    valid = ba > 0
    out = _with_planes(ba[None], valid[None], [fam], INTR[None])[0]
    np.testing.assert_allclose(out[60:][on_road[60:]], depth[60:][on_road[60:]], rtol=1e-9)
    assert (out[~on_road & valid] == ba[~on_road & valid]).all()  # the wall above the horizon is kept
    assert (_with_planes(ba[None], valid[None], [None], INTR[None])[0] == ba).all()


def test_grazing_truncation_widens_for_the_road_and_not_for_a_wall(road):
    """A ray at angle theta to a surface sees a voxel one voxel off it at voxel / tan(theta) along
    the ray: the band must be that wide for marching cubes to find a sign change there."""
    from stvo_map.fusion.tsdf import MAX_TRUNC_VOXELS, TRUNC_VOXELS, grazing_sines, grazing_truncation

    _, _, depth, on_road = road
    d = np.where(np.isfinite(depth), depth, 0.0)
    s = grazing_sines(d, on_road, INTR)
    # on the road plane y = h the angle of the ray r to it has sin = r_y / |r| exactly
    v = np.arange(H, dtype=float)[:, None].repeat(W, 1)
    u = np.arange(W, dtype=float)[None].repeat(H, 0)
    r = np.stack([(u - INTR[2]) / INTR[0], (v - INTR[3]) / INTR[1], np.ones_like(u)], -1)
    truth = (r[..., 1] / np.linalg.norm(r, axis=-1))[1:-1, 1:-1][on_road[1:-1, 1:-1] & on_road[1:-1, 2:]
                                                                 & on_road[1:-1, :-2] & on_road[2:, 1:-1]
                                                                 & on_road[:-2, 1:-1]]
    np.testing.assert_allclose(np.sort(s), np.sort(truth), atol=1e-6)
    voxel = 0.05
    wall = np.full((H, W), 3.0)
    t = grazing_truncation(np.stack([d, wall]), np.stack([on_road, np.ones_like(on_road)]), np.stack([INTR] * 2),
                           voxel)
    sin10 = np.percentile(truth, 10)
    expect = np.clip(np.sqrt(1 - sin10**2) / sin10, TRUNC_VOXELS, MAX_TRUNC_VOXELS) * voxel
    assert t[0] == pytest.approx(expect, rel=1e-6) and t[0] > 2 * TRUNC_VOXELS * voxel
    assert t[1] == pytest.approx(TRUNC_VOXELS * voxel)  # a wall facing the camera: the usual band
