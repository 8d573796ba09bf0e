"""Multi-view keyframe depth (stvo_map.mvs) on a synthetic scene with known geometry."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stvo.geom.pinhole import invert_poses
from stvo_map.mvs import MVSConfig, refine_keyframe_depths
from stvo_map.mvs.consistency import consistent_views
from stvo_map.mvs.filters import box_mean, edge_aware_smooth, flying_pixels
from stvo_map.mvs.prior import fill_depth
from stvo_map.mvs.sweep import NCC_EPS, _mean_of_best_half, _zncc_cost, half_resolution, plane_sweep, to_grey
from stvo_map.mvs.views import select_views, view_score_matrix

CPU = torch.device("cpu")
REF = 10  # reference keyframe of the synthetic set (20 keyframes, every 2nd frame of a 1.3 s clip)
# Sources with baselines of 0.2-0.3 m at 3.4 m median depth (3-5 degrees): adjacent keyframes
# (3 cm) give sub-pixel parallax for a 10 % depth change, no depth test could pass on them.
WIDE = np.array([0, 4, 16, 19])


def _sweep(kfs, depths, i, views, images=None, coarse_to_fine=True):
    cfg = MVSConfig(device="cpu", progress=False, coarse_to_fine=coarse_to_fine)
    grey = to_grey(kfs.images if images is None else images, CPU)
    T_cw = invert_poses(kfs.T_wc)
    gt = depths[i][depths[i] > 0]
    # the range a BA depth would give: the true range widened by the stage's own margins
    d_min, d_max = gt.min() / cfg.near_margin, gt.max() * cfg.depth_margin
    res = plane_sweep(grey[i], grey[views], kfs.intrinsics[i], kfs.intrinsics[views], T_cw[views] @ kfs.T_wc[i],
                      d_min, d_max, cfg)
    return res, cfg


def test_box_mean_matches_direct_window_mean():
    x = torch.rand(2, 9, 11, dtype=torch.float64)
    r = 2
    ref = torch.zeros_like(x)
    for y in range(9):
        for u in range(11):
            ref[:, y, u] = x[:, max(0, y - r):y + r + 1, max(0, u - r):u + r + 1].mean((-1, -2))
    assert torch.allclose(box_mean(x, r), ref, atol=1e-12)


@pytest.mark.parametrize("V", [1, 2, 3, 4, 5, 6])
def test_mean_of_best_half_matches_sorting(V):
    """The running-minimum / topk selection equals sorting the finite costs of each pixel."""
    g = torch.Generator().manual_seed(V)
    c = torch.rand(V, 5, 7, generator=g)
    ok = torch.rand(V, 5, 7, generator=g) > 0.35
    c = torch.where(ok, c, torch.full_like(c, float("inf")))
    got = _mean_of_best_half(c, ok.sum(0))
    for y in range(5):
        for x in range(7):
            vals = sorted(float(v) for v in c[:, y, x] if np.isfinite(float(v)))
            want = np.mean(vals[:max(1, (len(vals) + 1) // 2)]) if vals else 0.0
            assert float(got[y, x]) == pytest.approx(want, abs=1e-6)


def test_zncc_cost_matches_direct_window_correlation():
    """``1 - ZNCC`` per window, computed directly on the clipped windows (interior and border)."""
    g = torch.Generator().manual_seed(0)
    r, H, W = 2, 9, 11
    ref = torch.rand(H, W, generator=g, dtype=torch.float64)
    J = torch.rand(2, 1, H, W, generator=g, dtype=torch.float64)
    J[1] = 0.5 * ref + 0.2  # an affine copy of the reference: ZNCC 1, cost 0
    mean_I = box_mean(ref, r)
    var_I = (box_mean(ref * ref, r) - mean_I**2).clamp_min(0.0)
    ok = torch.ones(2, 1, H, W, dtype=torch.bool)
    ok[0, 0, 4, 5] = False
    cost = _zncc_cost(J, ref, mean_I, var_I, ok, r)
    assert torch.isinf(cost[0, 0, 4, 5])
    assert torch.allclose(cost[1], torch.zeros_like(cost[1]), atol=1e-4)  # up to NCC_EPS
    for y, x in [(0, 0), (4, 3), (8, 10), (2, 9)]:
        ys, xs = slice(max(0, y - r), y + r + 1), slice(max(0, x - r), x + r + 1)
        a, b = ref[ys, xs].flatten(), J[0, 0, ys, xs].flatten()
        a, b = a - a.mean(), b - b.mean()
        zncc = float((a * b).mean() / torch.sqrt((a * a).mean() * (b * b).mean() + NCC_EPS))
        assert float(cost[0, 0, y, x]) == pytest.approx(1.0 - zncc, abs=1e-6)


def test_half_resolution_keeps_the_pixel_centre_convention():
    """A 2 x 2 pooled image of a linear ramp is the ramp sampled at the pooled pixel centres, and the
    halved intrinsics project a 3D point onto the same place of the ramp."""
    H, W = 8, 12
    ramp = torch.arange(W, dtype=torch.float64)[None].repeat(H, 1) * 0.1 + torch.arange(H, dtype=torch.float64)[:, None]
    intr = np.array([100.0, 90.0, 5.3, 3.7])
    small, intr2 = half_resolution(ramp, intr)
    X = np.array([0.02, -0.01, 1.0])
    u, v = intr[0] * X[0] + intr[2], intr[1] * X[1] + intr[3]
    u2, v2 = intr2[0] * X[0] + intr2[2], intr2[1] * X[1] + intr2[3]
    # the ramp's value at the full-resolution projection = the pooled image's (linear) value at the
    # half-resolution projection
    val_full = 0.1 * u + v
    ys, xs = np.arange(H // 2), np.arange(W // 2)
    gx = (small[0, 1] - small[0, 0]).item()  # value step per pooled pixel along x
    gy = (small[1, 0] - small[0, 0]).item()
    val_small = small[0, 0].item() + gx * u2 + gy * v2
    assert abs(val_full - val_small) < 1e-9 and len(ys) == small.shape[0] and len(xs) == small.shape[1]


def test_fill_extrapolates_a_slanted_plane():
    """First-order normalised convolution: a textureless slanted plane, confident only in a border
    frame and a few patches, is filled on its plane (inverse depth affine in the pixel)."""
    H, W = 60, 80
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    inv = 0.5 + 0.004 * u - 0.003 * v  # a slanted plane: depth 1.4 - 3.6
    depth = (1.0 / inv).float()
    conf = torch.zeros(H, W)
    conf[:4], conf[-4:], conf[:, :4], conf[:, -4:] = 1.0, 1.0, 1.0, 1.0  # its confident border
    conf[28:32, 38:42] = 1.0
    prior = torch.full((H, W), 2.0)  # a wrong prior: must not be used
    d, c = fill_depth(torch.where(conf > 0, depth, torch.zeros_like(depth)), conf, prior)
    inner = conf == 0
    rel = ((d - depth).abs() / depth)[inner]
    assert (c[inner] > 0).all() and float(rel.max()) < 1e-3
    # the zeroth order (weighted mean) cannot follow the slant: its error is far larger
    d0, _ = fill_depth(torch.where(conf > 0, depth, torch.zeros_like(depth)), conf, prior, min_spread=1e9)
    assert float(((d0 - depth).abs() / depth)[inner].mean()) > 10 * float(rel.mean()) + 0.01


def test_view_selection_prefers_parallax_neighbours(synth_scene):
    kfs, depths = synth_scene.kfs, synth_scene.depths
    score, overlap = view_score_matrix(depths, depths > 0, kfs.T_wc, kfs.intrinsics)
    views = select_views(score, overlap, 4)
    assert len(views[REF]) == 4 and REF not in views[REF]
    # the chosen views overlap the reference and score at least as high as any other view
    assert (overlap[REF, views[REF]] >= 0.2).all()
    others = np.setdiff1d(np.arange(len(kfs)), np.append(views[REF], REF))
    assert score[REF, views[REF]].min() >= score[REF, others].max()


def test_greedy_coverage_adds_the_view_that_sees_what_the_others_miss():
    from stvo_map.mvs.views import greedy_coverage

    S = np.zeros((5, 10))
    S[0, :7] = S[1, :7] = 1.0  # two views that see points 0-6 well
    S[2, :7] = 0.9  # a third for the same points: the next by total score (6.3)
    S[3, 7:] = 1.0  # the only view that sees points 7-9 (total 3)
    S[4] = 5.0  # the best of all, but not eligible (too little overlap, or the reference)
    eligible = np.array([True, True, True, True, False])
    assert list(greedy_coverage(S, eligible, 3)) == [0, 1, 3]
    assert list(greedy_coverage(S, eligible, 4)) == [0, 1, 3, 2]
    assert list(greedy_coverage(S, eligible, 9)) == [0, 1, 3, 2]  # never an ineligible view
    assert list(greedy_coverage(S, np.zeros(5, bool), 3)) == []


def test_scale_weight_is_goeseles_piecewise_term():
    from stvo_map.mvs.views import scale_weight

    r = np.array([0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 4.0, 8.0])
    np.testing.assert_allclose(scale_weight(r), [0.0, 0.25, 0.5, 1.0, 1.0, 1.0, 0.5, 0.25])


def test_view_selection_prefers_a_source_at_the_references_resolution():
    """Forward motion: a keyframe far behind the reference gives the same triangulation angle as
    a lateral neighbour, but sees every point at half the resolution; the lateral one must win."""
    H, W, z = 48, 64, 4.0
    K = np.array([[50.0, 50.0, 31.5, 23.5]] * 3)
    depths = np.full((3, H, W), z)
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, :3, 3] = [0.35, 0.0, 0.0]  # lateral: 5.0 degrees at the centre point
    T[2, :3, 3] = [0.70, 0.0, -z]  # behind by z, twice the offset: 5.0 degrees there too, footprint ratio 0.5
    score, overlap = view_score_matrix(depths, depths > 0, T, K)
    assert overlap[0, 2] == 1.0 and overlap[0, 1] > 0.8
    assert score[0, 1] > 1.6 * score[0, 2]
    assert list(select_views(score, overlap, 1)[0]) == [1]


@pytest.mark.parametrize("coarse_to_fine", [True, False])
def test_plane_sweep_recovers_depth_on_textured_surfaces(synth_scene, coarse_to_fine):
    kfs, depths = synth_scene.kfs, synth_scene.depths
    res, cfg = _sweep(kfs, depths, REF, WIDE, coarse_to_fine=coarse_to_fine)
    d = res.depth.numpy()
    conf = res.confidence.numpy()
    gt = depths[REF]
    rel = np.abs(d - gt) / np.where(gt > 0, gt, 1.0)
    good = (conf > 0.2) & (gt > 0)
    assert good.mean() > 0.5  # most of the textured room is matched confidently
    assert np.median(rel[good]) < 0.02
    assert np.mean(rel[good] < 0.05) > 0.75  # measured 0.80


def test_textureless_region_has_low_confidence(synth_scene):
    kfs, depths = synth_scene.kfs, synth_scene.depths
    images = kfs.images.copy()
    rng = np.random.default_rng(0)
    y0, y1, x0, x1 = 30, 90, 40, 120
    # a flat grey patch (noise of half a grey level, below MIN_TEXTURE_STD) in the reference image
    flat = 128 + rng.normal(0, 0.5, (y1 - y0, x1 - x0, 1))
    images[REF, y0:y1, x0:x1] = np.clip(np.rint(flat), 0, 255).astype(np.uint8)
    res, cfg = _sweep(kfs, depths, REF, WIDE, images)
    conf = res.confidence.numpy()
    r = cfg.ncc_radius
    inner = conf[y0 + r:y1 - r, x0 + r:x1 - r]
    assert inner.max() == 0.0
    outside = np.ones_like(conf, bool)
    outside[y0 - r:y1 + r, x0 - r:x1 + r] = False
    assert (conf[outside] > 0).mean() > 0.3


def test_consistency_check_rejects_a_corrupted_region(synth_scene):
    kfs, depths = synth_scene.kfs, synth_scene.depths
    T_cw = invert_poses(kfs.T_wc)
    views = WIDE
    d = torch.as_tensor(depths[REF].copy())
    y0, y1, x0, x1 = 40, 80, 50, 110
    d[y0:y1, x0:x1] *= 1.15  # a wrong surface 15 % too far
    src = torch.as_tensor(depths[views])
    n = consistent_views(d, d > 0, src, src > 0, kfs.intrinsics[REF], kfs.intrinsics[views],
                         T_cw[views] @ kfs.T_wc[REF], 1.0, 0.01).numpy()
    bad = n[y0:y1, x0:x1]
    keep = np.ones_like(n, bool)
    keep[y0 - 2:y1 + 2, x0 - 2:x1 + 2] = False
    keep &= depths[REF] > 0
    assert (bad == 0).mean() > 0.99  # rejected by every view
    assert (n[keep] >= 2).mean() > 0.8  # the true depth elsewhere is confirmed by the other views


def _two_planes(H=40, W=60):
    """Inverse depth of a slanted plane (left) and a far wall (right) with 2 flying pixels between
    them, as upsampling / interpolation across the edge produces."""
    u = np.arange(W, dtype=np.float64)[None].repeat(H, 0)
    near = 1.0 - 0.02 * u  # inverse depth affine in u: a plane, slanted (depth 1 -> 2.4 over 29 px)
    far = np.full_like(u, 0.2)
    inv = np.where(u < 30, near, far)
    inv[:, 30] = 0.5 * (near[:, 30] + far[:, 30])  # flying pixels
    inv[:, 31] = 0.25 * near[:, 31] + 0.75 * far[:, 31]
    return torch.as_tensor(inv)


def test_flying_pixels_are_removed_planes_kept():
    inv = _two_planes()
    valid = torch.ones_like(inv, dtype=torch.bool)
    fly = flying_pixels(inv, valid, MVSConfig().flying_rel_tol).numpy()
    assert fly[:, 30].all() and fly[:, 31].all()  # the ramp across the edge
    assert not fly[:, :28].any() and not fly[:, 34:].any()  # both planes, slanted or not, kept


def test_edge_aware_smooth_denoises_without_crossing_edges():
    inv = _two_planes()
    inv[:, 30:32] = 0.2  # a clean step
    rng = np.random.default_rng(1)
    noisy = inv * torch.as_tensor(1 + 0.01 * rng.standard_normal(inv.shape))
    w = torch.ones_like(inv)
    out = edge_aware_smooth(noisy, w, MVSConfig().edge_rel_tol)
    err_in = (noisy - inv).abs()[:, 2:27].mean()
    err_out = (out - inv).abs()[:, 2:27].mean()
    assert err_out < 0.6 * err_in  # noise reduced inside the surface
    # the step stays a step: the pixels next to it are not pulled towards the other side
    assert torch.allclose(out[:, 29], inv[:, 29], rtol=0.05) and torch.allclose(out[:, 30], inv[:, 30], rtol=0.05)


def test_pipeline_refines_a_coarse_prior(synth_scene, kf_from_depth):
    """The whole stage on 5 keyframes whose 'BA' depth is the true depth blurred to 1/8 resolution
    and 20 % off: the refined depth is far closer to the truth than the prior."""
    import cv2

    kfs_all, depths_all = synth_scene.kfs, synth_scene.depths
    idx = np.array([0, 5, 10, 15, 19])
    depths = depths_all[idx]
    H, W = depths.shape[1:]
    coarse = np.stack([cv2.resize(cv2.resize(d, (W // 8, H // 8), interpolation=cv2.INTER_AREA), (W, H),
                                  interpolation=cv2.INTER_LINEAR) for d in depths]) * 1.2
    k = kfs_all.select(idx)
    kfs = kf_from_depth(k.images, coarse, k.T_wc, k.intrinsics[0], k.timestamps, k.frame_index)
    kd = refine_keyframe_depths(kfs, MVSConfig(device="cpu", progress=False))
    assert list(kd.method) == ["mvs"] * len(idx) and not kd.warnings
    assert kd.depth.shape == depths.shape and (kd.confidence >= 0).all() and (kd.confidence <= 1).all()
    for i in range(len(idx)):
        c = kd.confidence[i] > 0
        rel = np.abs(kd.depth[i] - depths[i]) / depths[i]
        assert c.mean() > 0.5  # measured 0.92-0.98
        # the poses' scale (the prior's 20 % is gone) and a median error of a few per cent
        # (measured: median 1.7-2.8 %, 78-94 % of the confident pixels within 10 %)
        assert abs(np.median(kd.depth[i][c] / depths[i][c]) - 1.0) < 0.03
        assert np.median(rel[c]) < 0.035 and np.mean(rel[c] < 0.1) > 0.7
        # dense (filled) depth: still far closer to the truth than the prior (20 % off)
        assert np.median(rel) < 0.05


def test_one_keyframe_and_no_overlap_fall_back_to_ba(synth_scene):
    kfs = synth_scene.kfs
    one = kfs.select([3])
    kd = refine_keyframe_depths(one, MVSConfig(device="cpu", progress=False))
    assert list(kd.method) == ["ba"] and "at least 2 keyframes" in kd.warnings[0]
    assert np.allclose(kd.depth[0][one.disps_up[0] > 0], 1.0 / one.disps_up[0][one.disps_up[0] > 0])
    # two keyframes looking in opposite directions: nothing overlaps
    two = kfs.select([3, 4])
    T = two.T_wc.copy()
    T[1, :3, :3] = T[0, :3, :3] @ np.diag([-1.0, 1.0, -1.0])  # turned around by 180 degrees about y
    T[1, :3, 3] = T[0, :3, 3]
    from dataclasses import replace

    two = replace(two, T_wc=T)
    kd = refine_keyframe_depths(two, MVSConfig(device="cpu", progress=False))
    assert list(kd.method) == ["ba", "ba"]
    assert len(kd.warnings) == 3 and all("BA depth" in w for w in kd.warnings)


def test_resolve_depth_auto_is_mvs_only_for_the_vos_keyframes(tmp_path):
    import json

    from stvo.errors import InputError
    from stvo_map.pipeline import resolve_depth

    run = tmp_path / "run"
    run.mkdir()
    assert resolve_depth(run, "auto")[0] == "ba"  # no run.json: keyframes from another tool
    (run / "run.json").write_text(json.dumps({"command": "stvo-map colmap-check"}))
    assert resolve_depth(run, "auto")[0] == "ba"
    (run / "run.json").write_text(json.dumps({"command": "stvo-map run"}))
    assert resolve_depth(run, "auto")[0] == "mvs"
    assert resolve_depth(run, "ba") == ("ba", "requested") and resolve_depth(run, "mvs") == ("mvs", "requested")
    with pytest.raises(InputError, match="unknown depth"):
        resolve_depth(run, "stereo")


def test_fuse_cli_depth_mvs(tmp_path, synth_scene, kf_from_depth, capsys):
    """`stvo-map fuse` on the VO's keyframes (auto = mvs): refined depths + confidences saved with
    the map, keyframes.npz unchanged, the fused mesh on the scene; a one-keyframe run falls back
    with a warning."""
    import hashlib
    import json

    import cv2
    import open3d as o3d

    from stvo_map.cli import main
    from stvo.geom.mesh_types import Mesh
    from stvo_map.quality.map_metrics import evaluate_map

    k = synth_scene.kfs.select(np.array([0, 5, 10, 15, 19]))
    H, W = k.image_size
    depths = synth_scene.depths[[0, 5, 10, 15, 19]]
    coarse = np.stack([cv2.resize(cv2.resize(d, (W // 8, H // 8), interpolation=cv2.INTER_AREA), (W, H))
                       for d in depths]) * 1.2  # a blurred prior, 20 % off the scale of the poses
    kfs = kf_from_depth(k.images, coarse, k.T_wc, k.intrinsics[0], k.timestamps, k.frame_index)
    run = tmp_path / "run"
    kfs.save(run / "keyframes.npz")
    (run / "run.json").write_text(json.dumps({"command": "stvo-map run"}))  # the VO's keyframes: auto = mvs
    digest = hashlib.sha256((run / "keyframes.npz").read_bytes()).hexdigest()
    assert main(["fuse", str(run), "--formats", "ply", "--no-progress", "--device", "cpu"]) == 0
    printed = capsys.readouterr().out
    assert "keyframe depth: mvs (auto:" in printed and "MVS depth: 5 of 5 keyframes" in printed
    assert hashlib.sha256((run / "keyframes.npz").read_bytes()).hexdigest() == digest
    out = run / "map"
    summary = json.loads((out / "map.json").read_text())
    assert summary["depth"]["method"] == "mvs" and summary["depth"]["requested"] == "auto"
    assert "depths.npz" in summary["outputs"]
    with np.load(out / "depths.npz") as z:
        assert z["depth"].shape == (5, H, W) and z["confidence"].shape == (5, H, W)
        assert list(z["method"]) == ["mvs"] * 5 and (z["source_index"] == k.source_index).all()
        rel = np.abs(z["depth"] - depths) / np.maximum(depths, 1e-6)
        assert np.median(rel[z["confidence"] > 0]) < 0.03 < np.median(np.abs(coarse - depths) / depths)
        sig = z["inv_sigma"]  # the stereo's inverse-depth uncertainty: positive where there is depth
        assert sig.shape == (5, H, W) and (sig[z["depth"] > 0] > 0).all()
    om = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    gt = Mesh(synth_scene.seq.mesh_vertices, synth_scene.seq.mesh_faces)
    m = evaluate_map(Mesh(np.asarray(om.vertices), np.asarray(om.triangles)), reference_mesh=gt, threshold=0.05,
                     n_samples=20_000)
    # --depth ba afterwards: the stale depths.npz is removed; the prior's map is 20 % off
    assert main(["fuse", str(run), "--depth", "ba", "--formats", "ply", "--no-progress"]) == 0
    assert not (out / "depths.npz").exists()
    om = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    m_ba = evaluate_map(Mesh(np.asarray(om.vertices), np.asarray(om.triangles)), reference_mesh=gt, threshold=0.05,
                        n_samples=20_000)
    print("mesh precision at 5 cm: mvs", m.precision, "ba", m_ba.precision)
    assert m.precision > 0.5 and m.precision > m_ba.precision + 0.2
    # one keyframe: BA depth, a warning, no crash
    one = tmp_path / "one"
    kfs.select([2]).save(one / "keyframes.npz")
    assert main(["fuse", str(one), "--depth", "mvs", "--formats", "ply", "--no-progress", "--no-filter"]) == 0
    assert "warning: multi-view stereo needs at least 2 keyframes" in capsys.readouterr().err
    assert main(["fuse", str(one), "--mvs-views", "0"]) == 2
