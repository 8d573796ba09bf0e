"""Map renderer: pixel geometry and colours against the analytic pinhole projection."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from matplotlib.path import Path as PolyPath

from stvo.errors import InputError
from stvo_map.export.mesh import write_mesh, write_point_cloud
from stvo.geom.mesh_types import Mesh, Points
from viewers.geometry_io import load_geometry
from viewers.map_render import KeyframeCameras, MapRenderConfig, keyframe_camera, render_map
from viewers.overlay import OverlayStyle, draw_segments
from viewers.raycast_renderer import RasterConfig, render_mesh, render_points
from viewers.render_camera import RenderCamera, look_at, overview_camera

W, H = 96, 72
K = np.array([70.0, 66.0, 47.3, 35.8])  # non-square pixels, off-centre principal point
EXACT = RasterConfig(shading=0.0, background=(0, 0, 0))


def _rot(axis, deg):
    return cv2.Rodrigues(np.asarray(axis, float) * np.deg2rad(deg) / np.linalg.norm(axis))[0]


def _camera() -> RenderCamera:
    T = np.eye(4)
    T[:3, :3] = _rot([0.3, 1.0, 0.2], 12.0)
    T[:3, 3] = [0.1, -0.2, -0.3]
    return RenderCamera(T, K, W, H)


def _quad(cam: RenderCamera):
    """A tilted quad ~2 m in front of ``cam``, triangles facing the camera, 4 vertex colours."""
    local = np.array([[-0.55, -0.41, 2.0], [0.63, -0.37, 2.3], [0.58, 0.44, 2.4], [-0.6, 0.39, 2.1]])
    V = local @ cam.T_wc[:3, :3].T + cam.T_wc[:3, 3]
    # make it planar: project the 4th vertex onto the plane of the first three
    n = np.cross(V[1] - V[0], V[2] - V[0])
    n /= np.linalg.norm(n)
    V[3] -= ((V[3] - V[0]) @ n) * n
    F = np.array([[0, 2, 1], [0, 3, 2]])
    if np.cross(V[2] - V[0], V[1] - V[0]) @ (V[0] - cam.T_wc[:3, 3]) > 0:
        F = F[:, ::-1]
    C = np.array([[250, 10, 10], [10, 240, 20], [20, 30, 230], [200, 200, 40]], np.uint8)
    return Mesh(V, F, C)


def _pixels_inside(uv: np.ndarray, w: int, h: int) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w]
    return PolyPath(uv).contains_points(np.stack([u.ravel(), v.ravel()], 1)).reshape(h, w)


def test_quad_silhouette_depth_and_colours_match_pinhole():
    cam = _camera()
    mesh = _quad(cam)
    fb = render_mesh(mesh, cam, EXACT)
    u, v, z = cam.project(mesh.vertices)
    expect = _pixels_inside(np.stack([u, v], 1), W, H)
    # silhouette: identical except possibly pixels whose centre lies within 1 px of an edge
    diff = fb.mask ^ expect
    near_edge = cv2.dilate(cv2.Canny(expect.astype(np.uint8) * 255, 1, 1), np.ones((3, 3), np.uint8)) > 0
    assert expect.sum() > 600
    assert not np.any(diff & ~near_edge)
    assert diff.sum() <= 0.02 * expect.sum()
    # depth: z of the ray / plane intersection, analytically
    Tcw = cam.T_cw
    Vc = mesh.vertices @ Tcw[:3, :3].T + Tcw[:3, 3]
    n = np.cross(Vc[1] - Vc[0], Vc[2] - Vc[0])
    vv, uu = np.nonzero(fb.mask)
    rays = np.stack([(uu - K[2]) / K[0], (vv - K[3]) / K[1], np.ones_like(uu, float)], 1)
    z_expect = (n @ Vc[0]) / (rays @ n)
    np.testing.assert_allclose(fb.depth[vv, uu], z_expect, rtol=1e-5)
    # colours: barycentric interpolation of the hit point in its triangle
    X = rays * z_expect[:, None]
    errs = []
    for f in mesh.faces:
        A, B, Cc = Vc[f]
        M = np.stack([B - A, Cc - A], 1)
        b12 = np.linalg.lstsq(M, (X - A).T, rcond=None)[0].T
        bary = np.concatenate([1 - b12.sum(1, keepdims=True), b12], 1)
        inside = np.all(bary > 0.02, axis=1)
        col = bary[inside] @ mesh.vertex_colors[f].astype(float)
        errs.append(np.abs(fb.rgb[vv[inside], uu[inside]] - col))
    errs = np.concatenate(errs)
    assert len(errs) > 400 and errs.max() <= 1.0  # rounding only
    assert np.all(fb.rgb[~fb.mask] == 0) and np.all(np.isinf(fb.depth[~fb.mask]))


def test_shading_darkens_oblique_surfaces_only_by_the_cosine():
    cam = _camera()
    mesh = _quad(cam)
    flat = render_mesh(mesh, cam, EXACT)
    shaded = render_mesh(mesh, cam, RasterConfig(shading=1.0, background=(0, 0, 0)))
    m = flat.mask
    ratio = shaded.rgb[m].astype(float).sum(1) / np.maximum(flat.rgb[m].astype(float).sum(1), 1)
    assert np.all(ratio <= 1.0 + 1e-2) and 0.5 < np.median(ratio) < 1.0


def _box(lo, hi, inward: bool) -> Mesh:
    import trimesh

    box = trimesh.creation.box(bounds=[lo, hi])
    faces = box.faces[:, ::-1] if inward else box.faces
    return Mesh(box.vertices, faces, np.full((len(box.vertices), 3), 128, np.uint8))


def test_backface_culling_opens_a_room_from_outside():
    lo, hi = np.array([-1.0, -1.0, 3.0]), np.array([1.0, 1.0, 5.0])
    cam = RenderCamera(np.eye(4), K, W, H)
    centre = (int(round(K[3])), int(round(K[2])))
    outward = render_mesh(_box(lo, hi, inward=False), cam, EXACT)
    assert outward.depth[centre] == pytest.approx(3.0, rel=1e-5)  # the near face
    room = _box(lo, hi, inward=True)  # normals into the box, as a TSDF room mesh
    culled = render_mesh(room, cam, EXACT)
    assert culled.depth[centre] == pytest.approx(5.0, rel=1e-5)  # seen through the near wall
    unculled = render_mesh(room, cam, RasterConfig(shading=0.0, cull_backfaces=False))
    assert unculled.depth[centre] == pytest.approx(3.0, rel=1e-5)


def test_keyframe_view_reproduces_the_synthetic_ground_truth_render():
    from stvo.data.synthetic import SynthConfig, render_sequence

    seq = render_sequence(SynthConfig(frames=2, height=72, width=96, seed=3, noise_sigma=0.0,
                                      exposure_variation=0.0, texture_size=64))
    mesh = Mesh(seq.mesh_vertices, seq.mesh_faces)
    cam = keyframe_camera(seq.T_wc[1], seq.intrinsics, (72, 96))
    # the scene generator's triangles are not oriented towards the free space: no culling
    fb = render_mesh(mesh, cam, RasterConfig(shading=0.0, cull_backfaces=False))
    gt = seq.depths[1]
    valid = gt > 0
    assert valid.mean() > 0.99 and fb.mask[valid].mean() > 0.99
    np.testing.assert_allclose(fb.depth[valid & fb.mask], gt[valid & fb.mask], rtol=1e-4)


def test_points_land_on_their_projection_with_z_buffer():
    cam = _camera()
    rng = np.random.default_rng(0)
    local = np.stack([rng.uniform(-0.6, 0.6, 50), rng.uniform(-0.4, 0.4, 50), rng.uniform(1.5, 3.0, 50)], 1)
    X = local @ cam.T_wc[:3, :3].T + cam.T_wc[:3, 3]
    cols = rng.integers(0, 255, (50, 3)).astype(np.uint8)
    fb = render_points(Points(X, cols), cam, RasterConfig(point_px=1, background=(0, 0, 0)))
    u, v, z = cam.project(X)
    ui, vi = np.rint(u).astype(int), np.rint(v).astype(int)
    # nearest point of each pixel wins
    for k in range(50):
        same = (ui == ui[k]) & (vi == vi[k])
        nearest = np.argmin(np.where(same, z, np.inf))
        assert fb.depth[vi[k], ui[k]] == pytest.approx(z[nearest], rel=1e-6)
        assert np.all(fb.rgb[vi[k], ui[k]] == cols[nearest])
    assert fb.mask.sum() == len(set(zip(ui, vi)))
    big = render_points(Points(X, cols), cam, RasterConfig(point_px=3))
    assert fb.mask.sum() < big.mask.sum() <= 9 * fb.mask.sum()


def test_point_cloud_backfaces_are_culled_with_viewpoints():
    # two parallel sheets seen from a camera between them: each sheet's normals face the camera,
    # so a second camera beyond one sheet sees that sheet's back -> culled, sees the far sheet
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 30), np.linspace(-1, 1, 30)), -1).reshape(-1, 2)
    near = np.concatenate([g, np.full((len(g), 1), 2.0)], 1)
    far = np.concatenate([g, np.full((len(g), 1), 4.0)], 1)
    pts = Points(np.concatenate([near, far]))
    cam = RenderCamera(np.eye(4), K, W, H)  # at z = 0, outside, looking at the near sheet's back
    centre = (int(round(K[3])), int(round(K[2])))
    viewpoints = np.array([[0.0, 0.0, 3.0]])  # the points were seen from between the sheets
    culled = render_points(pts, cam, RasterConfig(point_px=4), viewpoints=viewpoints)
    assert culled.depth[centre] == pytest.approx(4.0, rel=1e-6)
    plain = render_points(pts, cam, RasterConfig(point_px=4))
    assert plain.depth[centre] == pytest.approx(2.0, rel=1e-6)


def test_trajectory_segment_is_drawn_on_its_projection_and_hidden_behind_geometry():
    cam = RenderCamera(np.eye(4), K, W, H)
    wall = _box(np.array([-5.0, -5.0, 3.0]), np.array([5.0, 0.0, 3.1]), inward=False)  # covers the upper half
    fb = render_mesh(wall, cam, EXACT)
    a, b = np.array([-0.8, -0.5, 4.0]), np.array([0.9, 0.6, 4.0])  # from behind the wall to below it
    colour = np.array([[255, 0, 255]], np.uint8)
    draw_segments(fb, cam, np.stack([a, b])[None], colour, OverlayStyle(line_px=1))
    drawn = np.all(fb.rgb == colour[0], axis=-1)
    vv, uu = np.nonzero(drawn)
    # every drawn pixel lies on the projected line (within rounding) and below the wall's edge
    pa, pb = cam.project(a), cam.project(b)
    pa, pb = np.array(pa[:2]), np.array(pb[:2])
    d = pb - pa
    dist = np.abs(d[0] * (vv - pa[1]) - d[1] * (uu - pa[0])) / np.linalg.norm(d)
    assert len(vv) > 10 and dist.max() <= 0.75
    assert np.all(np.isinf(fb.depth[vv, uu]))  # none over the wall
    v_edge = K[3]  # the wall's lower edge y = 0 projects to v = cy
    assert vv.min() >= v_edge - 1 and abs(vv.max() - pb[1]) <= 1
    # with the depth test off, the hidden part is drawn too
    fb2 = render_mesh(wall, cam, EXACT)
    draw_segments(fb2, cam, np.stack([a, b])[None], colour, OverlayStyle(line_px=1, depth_test=False))
    assert np.all(fb2.rgb == colour[0], axis=-1).sum() > 1.5 * len(vv)


def test_overview_camera_frames_the_box_from_above():
    lo, hi = np.array([-2.0, -1.5, 0.0]), np.array([3.0, 0.2, 6.0])
    up = np.array([0.0, -1.0, 0.0])
    cam = overview_camera(lo, hi, 320, 240, up=up, forward=np.array([0.0, 0.0, 1.0]), elevation_deg=55.0)
    corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T
    u, v, z = cam.project(corners)
    assert np.all(z > 0)
    assert np.all((u >= 0) & (u <= 319) & (v >= 0) & (v <= 239))
    # tight: some corner touches the margin
    assert max(np.abs(u - 159.5).max() / 160, np.abs(v - 119.5).max() / 120) > 0.9
    view = cam.T_wc[:3, 2]
    assert np.degrees(np.arcsin(-view @ up)) == pytest.approx(55.0, abs=1e-6)
    # image "up" (-y) points to world up as far as possible
    assert -cam.T_wc[:3, 1] @ up > 0
    top = overview_camera(lo, hi, 320, 240, up=up, elevation_deg=90.0)
    np.testing.assert_allclose(top.T_wc[:3, 2], -up, atol=1e-9)


def test_look_at_is_a_rotation_looking_at_target():
    T = look_at(np.array([1.0, -2.0, 0.0]), np.array([0.0, 0.0, 5.0]), np.array([0.0, -1.0, 0.0]))
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    cam = RenderCamera(T, K, W, H)
    u, v, _ = cam.project(np.array([0.0, 0.0, 5.0]))
    assert (u, v) == pytest.approx((K[2], K[3]))


@pytest.mark.parametrize("fmt", ["ply", "glb", "obj"])
def test_map_files_round_trip_and_render(tmp_path, fmt):
    cam = _camera()
    mesh = _quad(cam)
    path = write_mesh(tmp_path / f"m.{fmt}", mesh)
    back = load_geometry(path)
    assert isinstance(back, Mesh)
    # order and values of vertices / colours survive (glb stores float32)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(back.vertex_colors, mesh.vertex_colors)
    out = tmp_path / "m.png"
    fb = render_map(path, out, camera=cam, config=MapRenderConfig(raster=EXACT))
    png = cv2.imread(str(out))[..., ::-1]
    np.testing.assert_array_equal(png, fb.rgb)
    ref = render_mesh(mesh, cam, EXACT)
    assert np.abs(fb.rgb.astype(int) - ref.rgb.astype(int)).max() <= 1


def test_point_cloud_file_and_default_view(tmp_path):
    rng = np.random.default_rng(1)
    X = rng.uniform([-1, 0, 2], [1, 0.01, 4], (2000, 3))  # a floor patch
    path = write_point_cloud(tmp_path / "p.ply", Points(X, rng.integers(0, 255, (2000, 3))))
    geom = load_geometry(path)
    assert isinstance(geom, Points) and len(geom) == 2000
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, 3] = np.stack([np.linspace(-0.5, 0.5, 5), np.full(5, -1.0), np.full(5, 1.0)], 1)
    fb = render_map(path, tmp_path / "p.png", trajectory=T,
                    keyframes=KeyframeCameras(T, K, (H, W)), config=MapRenderConfig(width=200, height=150))
    assert fb.rgb.shape == (150, 200, 3)
    # the floor and the cameras are framed: geometry in view, coloured trajectory pixels drawn
    assert 0.05 < fb.mask.mean() < 0.95
    blue_red = (fb.rgb[..., 2].astype(int) > 200) & (fb.rgb[..., 1] < 120) | (fb.rgb[..., 0] > 200) & (fb.rgb[..., 1] < 80)
    assert blue_red.sum() > 20


def test_bad_map_input_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="not found"):
        render_map(tmp_path / "none.ply", tmp_path / "x.png")
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    with pytest.raises(InputError):
        render_map(empty, tmp_path / "x.png")
    no_vertices = tmp_path / "nov.ply"
    no_vertices.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                           "property float z\nend_header\n")
    with pytest.raises(InputError):
        render_map(no_vertices, tmp_path / "x.png")
    txt = tmp_path / "map.txt"
    txt.write_text("1 2 3\n")
    with pytest.raises(InputError, match="unsupported"):
        load_geometry(txt)
    with pytest.raises(InputError, match="backend"):
        render_map(Mesh(np.eye(3), [[0, 1, 2]]), config=MapRenderConfig(backend="vulkan"))
    assert not (tmp_path / "x.png").exists()  # nothing written by a failed render


def test_open3d_backend_matches_the_analytic_silhouette():
    from viewers.o3d_renderer import offscreen_available, render_open3d

    if not offscreen_available():
        pytest.skip("Open3D OffscreenRenderer unavailable here (no Vulkan/EGL)")
    cam = _camera()
    mesh = _quad(cam)
    try:  # Filament on llvmpipe deadlocks in ~1 of 6 processes: the child is killed and retried
        fb = render_open3d(mesh, cam, EXACT, timeout_s=20.0, retries=1)
    except InputError as e:
        if "timed out" in str(e):
            pytest.skip(f"Open3D offscreen render kept hanging: {e}")
        raise
    ref = render_mesh(mesh, cam, EXACT)
    u, v, _ = cam.project(mesh.vertices)
    expect = _pixels_inside(np.stack([u, v], 1), W, H)
    near_edge = cv2.dilate(cv2.Canny(expect.astype(np.uint8) * 255, 1, 1), np.ones((3, 3), np.uint8)) > 0
    assert not np.any((fb.mask ^ expect) & ~near_edge)
    inner = cv2.erode(expect.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    # unlit, no post-processing: colours = interpolated vertex colours (8-bit rasterisation)
    assert np.abs(fb.rgb[inner].astype(int) - ref.rgb[inner].astype(int)).max() <= 6
    np.testing.assert_allclose(fb.depth[inner], ref.depth[inner], rtol=2e-3)



def test_up_and_forward_from_tilted_cameras():
    from viewers.render_camera import estimate_up, mean_view_direction

    # cameras rolled / pitched a little about a common upright pose whose image-up is world +z
    base = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # columns: x, y (down = -z), z (forward = +y)
    T = np.tile(np.eye(4), (6, 1, 1))
    for i, deg in enumerate([-8, -4, 0, 4, 8, 0]):
        T[i, :3, :3] = base @ _rot([1.0, 0.0, 0.3 * (-1) ** i], deg)
    up = estimate_up(T)
    assert np.degrees(np.arccos(up @ [0, 0, 1])) < 2.0
    fwd = mean_view_direction(T, up)
    assert abs(fwd @ up) < 1e-9 and fwd @ [0, 1, 0] > 0.99
