"""Map metrics on analytic geometry (exact distances, known fractions)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stvo.errors import InputError
from stvo.geom.mesh_types import Mesh, Points
from stvo_map.quality.map_metrics import (
    align_to_reference,
    evaluate_map,
    observed_mesh_samples,
    point_to_mesh_distance,
    reference_points_from_depth,
    sample_mesh,
    scene_extent,
)

# unit square in the z = 0 plane, two triangles
SQUARE = Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]), np.array([[0, 1, 2], [0, 2, 3]]))


def test_point_to_mesh_distance_is_exact():
    pts = np.array([[0.3, 0.4, 0.1], [0.5, 0.5, -0.25], [2.0, 0.5, 0.0], [2.0, 2.0, 0.0], [0.5, 0.5, 0.0]])
    expected = [0.1, 0.25, 1.0, np.sqrt(2.0), 0.0]  # above, below, beside an edge, beside a corner, on it
    np.testing.assert_allclose(point_to_mesh_distance(pts, SQUARE), expected, atol=1e-6)


def test_sample_mesh_is_area_uniform_and_on_the_surface():
    # triangles of area 0.5 (z = 0) and 1.5 (z = 1): 25 % / 75 % of the samples
    mesh = Mesh(
        np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 0, 1], [0, 1, 1]]),
        np.array([[0, 1, 2], [3, 4, 5]]),
    )
    pts = sample_mesh(mesh, 40_000, seed=1)
    assert np.mean(pts[:, 2] == 0.0) == pytest.approx(0.25, abs=0.01)
    assert np.abs(point_to_mesh_distance(pts, mesh)).max() < 1e-6
    low = pts[pts[:, 2] == 0.0]
    assert np.mean(low[:, 0] < 0.5) == pytest.approx(0.75, abs=0.02)  # uniform inside the triangle


def test_evaluate_map_offsets_and_thresholds():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.random(20_000), rng.random(20_000), np.full(20_000, 0.03)])
    # a reconstruction 3 cm above the whole square
    m = evaluate_map(pts, reference_mesh=SQUARE, threshold=0.05, n_samples=20_000)
    assert m.accuracy == pytest.approx(0.03, abs=1e-6)
    assert m.precision == 1.0 and m.recall == 1.0 and m.fscore == 1.0
    assert 0.03 <= m.completeness < 0.04  # square samples to the nearest (discrete) point above
    m = evaluate_map(pts, reference_mesh=SQUARE, threshold=0.02, n_samples=20_000)
    assert m.precision == 0.0 and m.fscore == 0.0
    # half the square reconstructed exactly: precision 1, recall ~0.5, F = 2/3
    half = pts[pts[:, 0] < 0.5] * np.array([1, 1, 0])
    m = evaluate_map(half, reference_mesh=SQUARE, threshold=0.01, n_samples=20_000)
    assert m.precision == 1.0
    assert m.recall == pytest.approx(0.5, abs=0.02)
    assert m.fscore == pytest.approx(2 * m.precision * m.recall / (m.precision + m.recall))
    assert m.chamfer == pytest.approx(0.5 * (m.accuracy + m.completeness))
    # a reconstructed mesh: its completeness uses exact distances to it
    m = evaluate_map(SQUARE, reference_mesh=SQUARE, threshold=1e-4, n_samples=5000)
    assert m.accuracy < 1e-6 and m.completeness < 1e-6 and m.fscore == 1.0
    # default threshold: 1 % of the reference bounding-box diagonal
    assert evaluate_map(pts, reference_mesh=SQUARE).threshold == pytest.approx(0.01 * np.sqrt(2))
    with pytest.raises(InputError):
        evaluate_map(pts)
    with pytest.raises(InputError):
        evaluate_map(np.zeros((0, 3)), reference_mesh=SQUARE)


def test_reference_points_from_depth_and_alignment():
    fx, fy, cx, cy = 50.0, 50.0, 15.5, 11.5
    depth = np.full((1, 24, 32), 2.0)
    depth[0, 0, 0] = 0.0  # no depth
    T = np.eye(4)[None].copy()
    T[0, :3, 3] = [1.0, 2.0, 3.0]
    pts = reference_points_from_depth(depth, T, np.array([fx, fy, cx, cy]))
    assert len(pts) == 24 * 32 - 1
    np.testing.assert_allclose(pts[:, 2], 5.0)
    # pixel (u, v) = (31, 23) -> x = (31 - cx) * 2 / fx + 1
    assert pts[:, 0].max() == pytest.approx((31 - cx) * 2 / fx + 1.0)
    assert scene_extent(pts) == pytest.approx(np.hypot(31 * 2 / fx, 23 * 2 / fy))

    # a map in a VO frame = the reference map moved by a similarity; aligning the trajectories undoes it
    rng = np.random.default_rng(0)
    s, R, t = 0.4, Rotation.from_rotvec([0.2, -0.5, 0.3]).as_matrix(), np.array([1.0, -2.0, 0.5])
    ref_T = np.tile(np.eye(4), (6, 1, 1))
    ref_T[:, :3, :3] = Rotation.random(6, random_state=1).as_matrix()
    ref_T[:, :3, 3] = rng.normal(size=(6, 3))
    est_T = ref_T.copy()
    est_T[:, :3, :3] = R @ ref_T[:, :3, :3]
    est_T[:, :3, 3] = s * ref_T[:, :3, 3] @ R.T + t
    est_pts = s * pts @ R.T + t
    back, (s_e, _, _) = align_to_reference(Points(est_pts), est_T, ref_T)
    assert s_e == pytest.approx(1 / s)
    np.testing.assert_allclose(back.points, pts, atol=1e-9)
    mesh_back, _ = align_to_reference(Mesh(est_pts[:3], [[0, 1, 2]]), est_T, ref_T)
    np.testing.assert_allclose(mesh_back.vertices, pts[:3], atol=1e-9)


def test_observed_mesh_samples_excludes_hidden_and_unseen_surfaces():
    # front square at z = 2 (x, y in [-0.5, 0.5]) hides the centre of the back square at z = 4
    # (x, y in [-2, 2]): seen from the origin, the back square is hidden where |x|, |y| < 1
    def square(h, z):
        return Mesh(np.array([[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]]), np.array([[0, 1, 2], [0, 2, 3]]))

    front, back = square(0.5, 2.0), square(2.0, 4.0)
    both = Mesh(np.vstack([front.vertices, back.vertices]), np.vstack([front.faces, back.faces + 4]))
    H, W, f = 60, 80, 40.0
    K = np.array([f, f, (W - 1) / 2, (H - 1) / 2])
    # GT depth rendered analytically from the normalised pixel coordinates
    v, u = np.mgrid[0:H, 0:W]
    xn, yn = np.abs((u - K[2]) / f), np.abs((v - K[3]) / f)
    depth = np.where((xn <= 0.25) & (yn <= 0.25), 2.0, np.where((xn <= 0.5) & (yn <= 0.5), 4.0, 0.0))
    n = 34_000
    seen = observed_mesh_samples(both, np.eye(4)[None], K, depth[None], n=n, rel_tol=0.01)
    on_back = seen[seen[:, 2] > 3]
    on_front = seen[seen[:, 2] < 3]
    # back samples behind the front square are excluded, the visible ring is kept
    assert np.all((np.abs(on_back[:, 0]) > 0.95) | (np.abs(on_back[:, 1]) > 0.95))
    assert len(on_back) == pytest.approx(n * 12 / 17, rel=0.03)  # back ring: 16 - 4 hidden of the 17 m^2
    assert len(on_front) == pytest.approx(n * 1 / 17, rel=0.1)  # front: 1 of 17 m^2
    # a camera looking away sees nothing
    T_away = np.diag([1.0, -1.0, -1.0, 1.0])[None]
    assert len(observed_mesh_samples(both, T_away, K, depth[None], n=1000)) == 0
