"""The global bundle adjustment (stvo.globalopt.bundle) on keyframes rendered by the synthetic
generator's ray caster: the keyframes at half the rendered size (the VO's working size), the BA on
the rendered frames (twice the linear resolution), the poses drifted as a VO's are."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from stvo.globalopt import GlobalOptConfig, sim3
from stvo.globalopt.bundle import (BAFrames, covisible_pairs, global_bundle_adjust, pycolmap_ba, reprojection_px,
                                   triangulate)
from stvo.globalopt.features import Features, match
from stvo.geom.projective import scale_intrinsics
from tests.globalopt.conftest import ate, drifted, keyframe_set, render, room_centre

N_KF = 10
STEP_M = 0.12  # keyframe step (m): a baseline of 1.1 m in front of walls about 3 m away
# VO-like drift per keyframe step (degrees of yaw, log-scale): 1.6 cm ATE over the 10 keyframes.
DRIFT_YAW_DEG = 1.0
DRIFT_LOG_SCALE = 0.03


def strafe_poses(n: int = N_KF) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses moving sideways on a shallow curve across the room, turning
    from -20 to +20 degrees (OpenCV axes, y down)."""
    c0 = room_centre(0)
    T = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        a = np.radians(-20.0 + 40.0 * k / (n - 1))
        z = np.array([np.sin(a), 0.0, np.cos(a)])
        y = np.array([0.0, 1.0, 0.0])
        T[k, :3, :3] = np.stack([np.cross(y, z), y, z], 1)
        x = STEP_M * (k - (n - 1) / 2)
        T[k, :3, 3] = c0 + np.array([x, 0.3 * x * x, -0.5 + 0.5 * x * x])
    return T


@pytest.fixture(scope="module")
def scene():
    """True poses, the drifted ones and their depth scales, the keyframes at half the rendered size
    (true depths in the drifted units) and the BA frames at the rendered size."""
    T = strafe_poses()
    images, depths, K, _ = render(T, seed=0)
    H, W = depths.shape[1:]
    small = np.stack([cv2.resize(im, (W // 2, H // 2), interpolation=cv2.INTER_AREA) for im in images])
    K_small = np.asarray(scale_intrinsics(K, 0.5, 0.5), np.float64)
    Td, lam = drifted(T, np.radians(DRIFT_YAW_DEG), DRIFT_LOG_SCALE)
    kf = keyframe_set(small, depths[:, ::2, ::2], K_small, Td, lam)
    frames = BAFrames(np.stack([cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in images]), np.asarray(K, np.float64))
    return T, Td, kf, frames


def _ba(kf, Td, frames, cfg=None, refine_focal=False, s0=None):
    s0 = np.ones(len(Td)) if s0 is None else s0
    r = global_bundle_adjust(kf, Td, s0, np.zeros(len(Td), np.int64), [], cfg or GlobalOptConfig(), frames,
                             refine_focal)
    return r.T_wc, r.s_kf, r.focal_ratio, r.record


def test_ba_at_higher_resolution_lowers_the_pose_error(scene):
    """The drifted poses (1.6 cm ATE): the BA on SIFT tracks of the full-size frames brings them to a
    third of that, and closer than the same BA on the keyframes' half-size images; the reprojection
    error falls, the focal length is not touched."""
    T, Td, kf, frames = scene
    out, s, ratio, rec = _ba(kf, Td, frames)
    assert rec["kept"] and rec["size"] == [frames.images.shape[2], frames.images.shape[1]]
    assert rec["rms_px"][1] < rec["rms_px"][0] and ratio == 1.0
    out_lo, _, _, rec_lo = _ba(kf, Td, None)
    assert rec_lo["kept"] and rec_lo["size"] == [kf.image_size[1], kf.image_size[0]]
    before, after, after_lo = ate(Td, T), ate(out, T), ate(out_lo, T)
    assert after < 0.5 * before, (before, after)
    assert after < 0.7 * after_lo, (after, after_lo)
    # each keyframe's depth scale follows its refined points: the drifted depth units (lam) undone
    # up to the one scale of the whole (the gauge keeps the input's overall size)
    lam_est = s / np.median(s)
    lam_true = np.exp(DRIFT_LOG_SCALE * np.arange(N_KF))
    assert np.abs(np.log(lam_est * np.median(1.0 / lam_true) * lam_true)).max() < 0.5 * DRIFT_LOG_SCALE * (N_KF - 1)


def test_ba_refines_an_estimated_focal_length():
    """Exact projections (0.3 px noise) of points 1.5-6 m away into the drifted poses' true cameras,
    the camera given 3 % too long (an estimated calibration): with the focal length refined it comes
    back to the true one (0.5 %) and the poses to about a millimetre; held at the wrong value the
    poses stay ten times farther."""
    rng = np.random.default_rng(0)
    T = strafe_poses()
    T[:, :3, 3] -= T[:, :3, 3].mean(0)
    intr = np.array([192.0, 192.0, 159.5, 119.5])
    X = np.column_stack([rng.uniform(-3, 3, 2000), rng.uniform(-2, 2, 2000), rng.uniform(1.5, 6, 2000)])
    T_cw = sim3.inverse(T)
    Xc = np.einsum("kij,pj->kpi", T_cw[:, :3, :3], X) + T_cw[:, None, :3, 3]
    u = intr[0] * Xc[..., 0] / Xc[..., 2] + intr[2]
    v = intr[1] * Xc[..., 1] / Xc[..., 2] + intr[3]
    seen = (Xc[..., 2] > 0) & (u >= 0) & (u < 320) & (v >= 0) & (v < 240) & (rng.random(u.shape) < 0.5)
    f_obs, p_obs = np.nonzero(seen)
    two = (np.bincount(p_obs, minlength=len(X)) >= 2)[p_obs]
    f_obs, p_obs = f_obs[two], np.unique(p_obs[two], return_inverse=True)[1]
    uv = np.column_stack([u[seen][two], v[seen][two]]) + rng.normal(0.0, 0.3, (int(two.sum()), 2))
    Td, _ = drifted(T, np.radians(DRIFT_YAW_DEG), DRIFT_LOG_SCALE)
    wrong = intr * np.array([1.03, 1.03, 1.0, 1.0])
    Xt = triangulate(sim3.inverse(Td), f_obs, p_obs, uv, wrong)
    err = {}
    for refine in (False, True):
        T1, _, f1 = pycolmap_ba(sim3.inverse(Td), Xt, f_obs, p_obs, uv, wrong, (240, 320), refine, GlobalOptConfig())
        err[refine] = ate(sim3.inverse(T1), T)
        assert f1 == (pytest.approx(intr[0], rel=0.005) if refine else wrong[0])
    assert err[True] < 0.2 * ate(Td, T) and err[True] < 0.2 * err[False], err


def test_ba_not_kept_when_the_error_does_not_fall(scene):
    """No solver iteration: the reprojection error cannot fall, so the poses and scales come back as
    they went in and the record says the BA was not kept."""
    T, Td, kf, frames = scene
    s0 = np.full(N_KF, 1.3)
    out, s, ratio, rec = _ba(kf, Td, frames, GlobalOptConfig(ba_iterations=0), refine_focal=True, s0=s0)
    assert rec["points"] > 0 and not rec["kept"]
    assert rec["rms_px"][1] >= rec["rms_px"][0]
    assert out is Td and s is s0 and ratio == 1.0


def test_covisible_pairs_by_overlap_view_angle_and_group(scene):
    """Neighbours overlap; a keyframe turned 90 degrees away is paired with none; keyframes of two
    groups (maps not joined) are never paired."""
    T, _, kf, _ = scene
    cfg = GlobalOptConfig()
    pairs = covisible_pairs(kf, T, np.zeros(N_KF, np.int64), cfg)
    assert {(k, k + 1) for k in range(N_KF - 1)} <= pairs
    turned = T.copy()
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    turned[4, :3, :3] = turned[4, :3, :3] @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    assert not any(4 in p for p in covisible_pairs(kf, turned, np.zeros(N_KF, np.int64), cfg))
    split = (np.arange(N_KF) >= 5).astype(np.int64)
    got = covisible_pairs(kf, T, split, cfg)
    assert got and all(split[i] == split[j] for i, j in got)


def test_triangulation_exact_on_exact_projections():
    """DLT over 2-4 views of random points, exact pixels: the points come back (1e-8 m) and reproject
    with no error."""
    rng = np.random.default_rng(0)
    T_wc = strafe_poses(4)
    T_cw = sim3.inverse(T_wc)
    intr = np.array([300.0, 310.0, 160.0, 120.0])
    P = 40
    X = T_wc[0, :3, 3] + rng.uniform(-0.5, 0.5, (P, 3)) + np.array([0.0, 0.0, 2.5])  # in front of every camera
    n_views = rng.integers(2, 5, P)
    f_obs = np.concatenate([np.arange(n) for n in n_views])
    p_obs = np.repeat(np.arange(P), n_views)
    Xc = np.einsum("mij,mj->mi", T_cw[f_obs, :3, :3], X[p_obs]) + T_cw[f_obs, :3, 3]
    uv = np.column_stack([intr[0] * Xc[:, 0] / Xc[:, 2] + intr[2], intr[1] * Xc[:, 1] / Xc[:, 2] + intr[3]])
    Xt = triangulate(T_cw, f_obs, p_obs, uv, intr)
    assert np.abs(Xt - X).max() < 1e-8
    err, z = reprojection_px(T_cw, Xt, f_obs, p_obs, uv, intr)
    assert err.max() < 1e-6 and (z > 0).all()


def test_match_equals_brute_force():
    """Mutual ratio-test matching against a per-descriptor loop over the distances."""
    rng = np.random.default_rng(1)

    def feats(d):
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        return Features(np.zeros((len(d), 2)), d.astype(np.float32), np.zeros(len(d)))

    a = rng.random((60, 128)) ** 4
    b = np.concatenate([a[:30] + 0.05 * rng.random((30, 128)), rng.random((40, 128)) ** 4])
    fa, fb = feats(a), feats(b)
    D = np.linalg.norm(fa.desc[:, None].astype(np.float64) - fb.desc[None], axis=2)
    ref = []
    for i in range(len(D)):
        j = int(np.argmin(D[i]))
        d1, d2 = np.sort(D[i])[:2]
        col = np.sort(D[:, j])[:2]
        if d1 < 0.8 * d2 and int(np.argmin(D[:, j])) == i and col[0] < 0.8 * col[1]:
            ref.append((i, j))
    got = match(fa, fb, 0.8)
    assert len(ref) >= 20
    assert [tuple(r) for r in got.tolist()] == ref


def test_frames_from_input_resized_and_indexed_by_raw_number(tmp_path):
    """The BA's frames read again from an image folder: at most the pixel budget (the aspect ratio
    kept, never upscaled), grey, the frame of each raw number, the intrinsics scaled as cv2.resize
    maps pixels."""
    from stvo.globalopt.bundle import frames_from_input

    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 255, (4, 240, 320, 3), dtype=np.uint8)
    for n, im in enumerate(imgs):
        cv2.imwrite(str(tmp_path / f"{n:03d}.png"), im)
    K = [200.0, 200.0, 159.5, 119.5]
    fr = frames_from_input(tmp_path, intrinsics=K, pixels=120 * 160)([3, 1])
    assert fr.images.shape == (2, 120, 160)
    assert np.allclose(fr.intrinsics, scale_intrinsics(np.array(K), 0.5, 0.5))
    want = cv2.cvtColor(cv2.resize(imgs[3], (160, 120), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY)
    assert np.array_equal(fr.images[0], want)
    native = frames_from_input(tmp_path, intrinsics=K, pixels=10 * 240 * 320)([0])  # within the budget: as it is
    assert native.images.shape == (1, 240, 320) and np.allclose(native.intrinsics, K)
    assert np.array_equal(native.images[0], cv2.cvtColor(imgs[0], cv2.COLOR_BGR2GRAY))
