"""Fusion against ground truth: synthetic mesh, TartanAir GT depth, noisy depth, degenerate input."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from stvo.errors import InputError
from stvo_map.fusion.tsdf import (
    FusionConfig,
    consistency_filter,
    fuse_keyframes,
    keyframe_depths,
    scale_from_trajectory,
    scale_keyframes,
)
from stvo.geom.mesh_types import Mesh
from stvo_map.quality.map_metrics import (
    evaluate_map,
    map_distances,
    observed_mesh_samples,
    reference_points_from_depth,
    scene_extent,
)

FSCORE_FRACTION = 0.01  # F-score threshold: 1 % of the scene extent (issue 7)
N_SAMPLES = 50_000  # mesh samples for the metrics (enough for +-0.5 % on the fractions)


def _quiet(**kw) -> FusionConfig:
    return FusionConfig(progress=False, **kw)


def test_synthetic_fscore_against_generator_mesh(synth_scene):
    seq, kfs = synth_scene.seq, synth_scene.kfs
    result = fuse_keyframes(kfs, _quiet())
    gt = Mesh(seq.mesh_vertices, seq.mesh_faces)
    extent = scene_extent(gt.vertices)
    # completeness on the part of the generator's mesh the keyframes saw (area-uniform samples)
    seen = observed_mesh_samples(gt, kfs.T_wc, seq.intrinsics, synth_scene.depths, n=100_000)
    m = evaluate_map(result.mesh, reference_mesh=gt, reference_points=seen, threshold=FSCORE_FRACTION * extent, n_samples=N_SAMPLES)
    print(f"\nsynthetic room, {len(kfs)} GT keyframes: voxel {result.voxel_size:.4f} m, {m}")
    assert m.fscore >= 0.95
    # the half-pixel-corrected projection makes the mesh accurate to a small fraction of a voxel
    # (a half-pixel shift would displace the surface by ~depth / (2 fx) = 1.6 cm = 0.33 voxel here)
    assert m.accuracy < 0.15 * result.voxel_size
    # the voxel size follows the depth statistics (monocular scale is arbitrary)
    d, v = keyframe_depths(kfs)
    assert result.voxel_size == pytest.approx(np.median(d[v]) / 64.0, rel=1e-6)


def test_metric_scale_and_scale_invariance(synth_scene):
    kfs = synth_scene.kfs
    full = fuse_keyframes(kfs, _quiet())
    half = scale_keyframes(kfs, 0.5)  # a "monocular" copy at half the metric scale
    s = scale_from_trajectory(half.T_wc, kfs.T_wc)
    assert s == pytest.approx(2.0, rel=1e-9)
    rescaled = fuse_keyframes(scale_keyframes(half, s), _quiet())  # the one scale path (the pipeline's MapOptions(scale=) does this)
    assert rescaled.voxel_size == pytest.approx(full.voxel_size, rel=1e-9)
    m = evaluate_map(rescaled.mesh, reference_mesh=full.mesh, threshold=0.01 * full.voxel_size, n_samples=20_000)
    assert m.precision > 0.99 and m.recall > 0.99


def test_monocular_map_aligned_by_trajectory(synth_scene):
    """A map in an arbitrary VO frame and scale, brought back by the Sim(3) of the trajectories."""
    from scipy.spatial.transform import Rotation

    from stvo_map.quality.map_metrics import align_to_ground_truth

    seq, kfs = synth_scene.seq, synth_scene.kfs
    s, R, t = 0.3, Rotation.from_rotvec([0.4, -1.0, 0.2]).as_matrix(), np.array([5.0, -1.0, 2.0])
    vo = scale_keyframes(kfs, s)
    T = vo.T_wc.copy()
    T[:, :3, :3] = R @ T[:, :3, :3]
    T[:, :3, 3] = T[:, :3, 3] @ R.T + t
    vo = replace(vo, T_wc=T)
    result = fuse_keyframes(vo, _quiet())
    aligned, (s_e, _, _) = align_to_ground_truth(result.mesh, vo.timestamps, vo.T_wc, seq.timestamps, seq.T_wc)
    assert s_e == pytest.approx(1 / s, rel=1e-6)
    gt = Mesh(seq.mesh_vertices, seq.mesh_faces)
    m = evaluate_map(aligned, reference_mesh=gt, threshold=FSCORE_FRACTION * scene_extent(gt.vertices), n_samples=N_SAMPLES)
    assert m.precision > 0.99
    # one keyframe fuses too (nothing to filter against)
    one = kfs.select(slice(0, 1))
    assert len(fuse_keyframes(one, _quiet()).mesh.faces) > 1000


def test_tartanair_gt_fused_mesh_fscore(tartan_scene):
    kfs = tartan_scene.kfs
    result = fuse_keyframes(kfs, _quiet())
    ref = reference_points_from_depth(
        tartan_scene.all_depths, tartan_scene.all_T_wc, tartan_scene.intrinsics, stride=2, depth_max=result.depth_max
    )
    dist = map_distances(result.mesh, reference_points=ref, n_samples=N_SAMPLES)
    assert dist.extent == pytest.approx(scene_extent(ref))
    m, m5 = dist.metrics(FSCORE_FRACTION * dist.extent), dist.metrics(0.05)
    print(f"\nTartanAir P000, {len(kfs)} GT keyframes vs GT-depth cloud of 20 frames: voxel {result.voxel_size:.4f} m")
    print(f"  at 1% extent ({m.threshold:.3f} m): {m}")
    print(f"  at 5 cm: P {m5.precision:.4f} R {m5.recall:.4f} F {m5.fscore:.4f}")
    assert m.fscore >= 0.93
    assert m.precision >= 0.99


def test_consistency_filter_raises_precision_on_noisy_depth(tartan_scene, kf_from_depth):
    """5 % multiplicative depth noise + 2 % outliers: filtering beats fusing everything."""
    kfs = tartan_scene.kfs
    # half resolution by pixel subsampling: pixel (u, v) <- (2u, 2v), so K -> (fx/2, fy/2, cx/2, cy/2)
    gt_depth = 1.0 / kfs.disps_up[:, ::2, ::2]
    K_half = tartan_scene.intrinsics / 2.0
    rng = np.random.default_rng(0)
    noisy = gt_depth * (1.0 + 0.05 * rng.standard_normal(gt_depth.shape))
    outliers = rng.random(gt_depth.shape) < 0.02
    noisy[outliers] = rng.uniform(gt_depth.min(), np.percentile(gt_depth, 98), int(outliers.sum()))
    noisy_kfs = kf_from_depth(kfs.images[:, ::2, ::2], noisy, kfs.T_wc, K_half, kfs.timestamps, kfs.frame_index)
    depth_max = float(np.percentile(gt_depth, 98))
    ref = reference_points_from_depth(gt_depth, kfs.T_wc, K_half, depth_max=depth_max)
    thr = 0.02  # metres: 2 % of the ~1 m median depth

    voxel = 0.02  # metres (about 3 pixel footprints at half resolution)
    filt = fuse_keyframes(noisy_kfs, _quiet(depth_max=depth_max, voxel_size=voxel))
    raw = fuse_keyframes(noisy_kfs, _quiet(depth_max=depth_max, voxel_size=voxel, filter=False))
    p_filt = evaluate_map(filt.points, reference_points=ref, threshold=thr, n_samples=N_SAMPLES)
    p_raw = evaluate_map(raw.points, reference_points=ref, threshold=thr, n_samples=N_SAMPLES)
    m_filt = evaluate_map(filt.mesh, reference_points=ref, threshold=thr, n_samples=N_SAMPLES)
    m_raw = evaluate_map(raw.mesh, reference_points=ref, threshold=thr, n_samples=N_SAMPLES)
    print(f"\nnoisy TartanAir, precision at {thr} m: points {p_raw.precision:.3f} -> {p_filt.precision:.3f}, "
          f"mesh {m_raw.precision:.3f} -> {m_filt.precision:.3f} (unfiltered -> filtered)")
    assert p_filt.precision > p_raw.precision + 0.05
    assert m_filt.precision > m_raw.precision + 0.05
    # the filter removes the outliers it was given: far fewer of the fused pixels are outliers
    assert (filt.masks & outliers).sum() / filt.masks.sum() < 0.25 * (outliers.sum() / outliers.size)


def test_consistency_filter_rejects_a_wrong_keyframe(synth_scene):
    kfs = synth_scene.kfs
    depths, valid = keyframe_depths(kfs)
    bad = 7
    depths = depths.copy()
    depths[bad] *= 1.15  # one keyframe with a 15 % wrong depth scale
    mask = consistency_filter(depths, valid, kfs.T_wc, kfs.intrinsics)
    kept = mask.reshape(len(kfs), -1).mean(1)
    assert kept[bad] < 0.02
    others = np.delete(kept, bad)
    assert others.min() > 0.7 and np.median(others) > 0.9


def test_degenerate_keyframes_raise_clear_errors(synth_scene):
    kfs = synth_scene.kfs
    with pytest.raises(InputError, match="no valid depth"):
        fuse_keyframes(replace(kfs, disps_up=np.zeros_like(kfs.disps_up)), _quiet())
    with pytest.raises(InputError, match="no valid depth"):
        fuse_keyframes(replace(kfs, confidence=np.zeros_like(kfs.confidence)), _quiet())
    T = kfs.T_wc.copy()
    T[3, 0, 3] = np.nan
    with pytest.raises(InputError, match="NaN"):
        fuse_keyframes(replace(kfs, T_wc=T), _quiet())
    # keyframes 100 m apart: no view overlaps another, so no depth is confirmed
    T = kfs.T_wc.copy()
    T[:, 0, 3] += 100.0 * np.arange(len(kfs))
    with pytest.raises(InputError, match="consistency filter"):
        fuse_keyframes(replace(kfs, T_wc=T), _quiet())
    with pytest.raises(InputError, match="empty"):
        replace(kfs, timestamps=kfs.timestamps[:0])  # KeyframeSet validates itself


def test_canonical_order_ignores_vertex_and_face_order():
    """The same surface listed in any vertex / face order (and any face rotation) comes out
    identical, with each face's winding (its normal) kept."""
    from stvo_map.fusion.tsdf import canonical_order

    rng = np.random.default_rng(3)
    v = rng.normal(size=(40, 3))
    c = rng.integers(0, 255, size=(40, 3)).astype(np.uint8)
    f = np.array([rng.choice(40, 3, replace=False) for _ in range(60)])
    ref = canonical_order(Mesh(v, f, c))
    perm = rng.permutation(40)
    inv = np.argsort(perm)
    f2 = inv[f][rng.permutation(60)]
    f2 = np.roll(f2, 1, axis=1)  # cyclic rotation of every face: same winding
    out = canonical_order(Mesh(v[perm], f2, c[perm]))
    assert np.array_equal(out.vertices, ref.vertices)
    assert np.array_equal(out.faces, ref.faces)
    assert np.array_equal(out.vertex_colors, ref.vertex_colors)

    def normals(m):
        a, b, d = (m.vertices[m.faces[:, k]] for k in range(3))
        n = np.cross(b - a, d - a)
        return n[np.lexsort(np.round(n, 9).T)]

    assert np.allclose(normals(ref), normals(Mesh(v, f)))  # no face was flipped
    assert len(ref.faces) == 60 and len(ref.vertices) == 40


def test_fused_mesh_is_identical_between_runs(synth_scene):
    """Open3D's parallel marching cubes orders its output differently between runs; the fused
    mesh must not (byte-identical mesh files, reproducible sampled metrics)."""
    kfs = synth_scene.kfs
    a = fuse_keyframes(kfs, _quiet()).mesh
    b = fuse_keyframes(kfs, _quiet()).mesh
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    order = np.lexsort(a.vertices.T[::-1])
    assert np.array_equal(order, np.arange(len(order)))  # vertices sorted by position


def test_unique_rows_matches_numpy_unique():
    from stvo_map.fusion.tsdf import _unique_rows

    rng = np.random.default_rng(5)
    a = rng.integers(0, 4, size=(500, 3)).astype(np.float64)  # many exact duplicates
    u, inv = _unique_rows(a)
    u_np, inv_np = np.unique(a, axis=0, return_inverse=True)
    assert np.array_equal(u, u_np) and np.array_equal(inv, inv_np.ravel())
    assert np.array_equal(u[inv], a)
