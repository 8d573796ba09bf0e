"""Mesh / point cloud / camera-scene files written and re-read with trimesh and Open3D."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh

from stvo.errors import InputError
from stvo_map.export.mesh import frustum_mesh, write_camera_scene, write_mesh, write_point_cloud
from stvo.geom.mesh_types import Mesh, Points
from stvo.geom.pinhole import invert_poses, project, transform_points


@pytest.fixture
def mesh() -> Mesh:
    box = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(0)
    return Mesh(box.vertices * 0.7 + [1.0, -2.0, 3.0], box.faces, rng.integers(0, 256, (len(box.vertices), 3)))


def _sorted_rows(a):
    a = np.round(np.asarray(a, np.float64), 5)
    return a[np.lexsort(a.T[::-1])]


@pytest.mark.parametrize("fmt", ["ply", "glb", "obj"])
def test_mesh_round_trip_trimesh_and_open3d(tmp_path, mesh, fmt):
    path = write_mesh(tmp_path / f"mesh.{fmt}", mesh)
    assert path.is_file()
    assert [p.name for p in tmp_path.iterdir()] == [f"mesh.{fmt}"]  # no temporary files left
    tm = trimesh.load(path, force="mesh", process=False)
    # glTF is y-up: the OpenCV world (y down, z forward) is turned 180 degrees about x
    want_v = mesh.vertices * ([1, -1, -1] if fmt == "glb" else 1)
    np.testing.assert_allclose(tm.vertices, want_v, atol=1e-5)
    np.testing.assert_array_equal(tm.faces, mesh.faces)
    np.testing.assert_array_equal(np.asarray(tm.visual.vertex_colors)[:, :3], mesh.vertex_colors)

    om = o3d.io.read_triangle_mesh(str(path))
    assert len(om.triangles) == len(mesh.faces)
    assert om.has_vertex_colors()
    # Open3D may reorder / duplicate vertices (OBJ, GLB): compare as sets of (position, colour)
    got = np.hstack([np.asarray(om.vertices), np.round(np.asarray(om.vertex_colors) * 255)])
    want = np.hstack([want_v, mesh.vertex_colors.astype(np.float64)])
    np.testing.assert_allclose(_sorted_rows(np.unique(np.round(got, 5), axis=0)), _sorted_rows(want), atol=1e-4)


def test_point_cloud_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    pts = Points(rng.normal(size=(500, 3)), rng.integers(0, 256, (500, 3)))
    path = write_point_cloud(tmp_path / "points.ply", pts)
    pc = trimesh.load(path, process=False)
    np.testing.assert_allclose(pc.vertices, pts.points, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(pc.colors)[:, :3], pts.colors)
    opc = o3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(np.asarray(opc.points), pts.points, atol=1e-6)
    np.testing.assert_allclose(np.asarray(opc.colors) * 255, pts.colors, atol=0.5)


def test_empty_or_bad_output_is_an_error_and_writes_nothing(tmp_path, mesh):
    with pytest.raises(InputError, match="empty"):
        write_mesh(tmp_path / "m.ply", Mesh(np.zeros((0, 3)), np.zeros((0, 3))))
    with pytest.raises(InputError, match="empty"):
        write_point_cloud(tmp_path / "p.ply", Points(np.zeros((0, 3))))
    with pytest.raises(InputError, match="unsupported"):
        write_mesh(tmp_path / "m.stl", mesh)
    with pytest.raises(InputError, match="no cameras"):
        write_camera_scene(tmp_path / "c.glb", np.zeros((0, 4, 4)), np.ones(4), (10, 10))
    assert list(tmp_path.iterdir()) == []


def test_camera_scene_frustums_match_the_cameras(tmp_path, mesh):
    from scipy.spatial.transform import Rotation

    K = np.array([100.0, 90.0, 63.5, 47.5])
    H, W = 96, 128
    T = np.tile(np.eye(4), (4, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.outer(np.arange(4), [0.0, 0.3, 0.1])).as_matrix()
    T[:, :3, 3] = np.outer(np.arange(4), [1.0, 0.0, 0.5])
    path = write_camera_scene(tmp_path / "cameras.glb", T, K, (H, W), frustum_depth=0.5, mesh=mesh)
    scene = trimesh.load(path)
    names = set(scene.geometry)
    assert {"camera_0000", "camera_0003", "trajectory", "mesh"} <= names
    # each frustum: apex at the camera centre, base corners project to the image corners at depth 0.5
    for i in range(4):
        v, f = frustum_mesh(T[i], K, (H, W), 0.5)
        np.testing.assert_allclose(v[0], T[i, :3, 3], atol=1e-12)
        u, vv, z = project(transform_points(invert_poses(T[i]), v[1:]), K)
        np.testing.assert_allclose(np.stack([u, vv], 1), [[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]], atol=1e-9)
        np.testing.assert_allclose(z, 0.5)
        g = scene.geometry[f"camera_{i:04d}"]
        gltf = trimesh.transform_points(g.vertices, scene.graph.get(f"camera_{i:04d}")[0])
        np.testing.assert_allclose(gltf, v * [1, -1, -1], atol=1e-5)  # y-up glTF frame
    traj = scene.geometry["trajectory"]
    # GLB stores the polyline as segments (inner vertices twice): compare the distinct vertices
    np.testing.assert_allclose(np.unique(np.round(traj.vertices, 5), axis=0), _sorted_rows(T[:, :3, 3] * [1, -1, -1]), atol=1e-5)


def test_gltf_files_are_y_up_and_read_back_into_the_world(tmp_path):
    """A floor below the cameras (OpenCV world: larger y is lower) is below in glTF too (smaller y)."""
    from stvo.geom.mesh_types import GLTF_FROM_WORLD
    from viewers.geometry_io import load_geometry

    floor = Mesh(np.array([[-1.0, 1.5, 1.0], [1.0, 1.5, 1.0], [1.0, 1.5, 3.0], [-1.0, 1.5, 3.0]]),
                 np.array([[0, 1, 2], [0, 2, 3]]), np.full((4, 3), 128))
    path = write_mesh(tmp_path / "floor.glb", floor)
    tm = trimesh.load(path, force="mesh", process=False)
    camera_y_gltf = (GLTF_FROM_WORLD @ [0.0, 0.0, 0.0, 1.0])[1]
    assert np.all(tm.vertices[:, 1] < camera_y_gltf)  # below the camera: y up
    assert np.all(tm.vertices[:, 2] < 0)  # in front of the camera: glTF cameras look down -z
    assert np.linalg.det(GLTF_FROM_WORLD[:3, :3]) == pytest.approx(1.0)  # a rotation, not a mirror
    np.testing.assert_allclose(load_geometry(path).vertices, floor.vertices, atol=1e-6)
