"""`stvo-map fuse RUN_DIR` end to end on a keyframe set built from ground truth."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import open3d as o3d
import pycolmap
import pytest
import trimesh

from stvo.errors import EXIT_USAGE
from stvo_map.cli import main
from stvo.geom.mesh_types import Mesh
from stvo_map.quality.map_metrics import evaluate_map


def test_fuse_end_to_end(tmp_path, synth_scene, capsys):
    kfs = synth_scene.kfs
    run = tmp_path / "run"
    kfs.save(run / "keyframes.npz")
    rc = main(["fuse", str(run), "--formats", "ply,glb,obj", "--colmap", "--nerfstudio", "--no-progress"])
    assert rc == 0
    out = run / "map"
    for name in ["mesh.ply", "mesh.glb", "mesh.obj", "points.ply", "cameras.glb", "map.json", "nerfstudio/transforms.json"]:
        assert (out / name).is_file(), name
    printed = capsys.readouterr().out
    assert "wrote" in printed and "keyframe depth: ba (auto:" in printed  # no run.json: depth fused as stored
    assert json.loads((run / "map" / "map.json").read_text())["depth"]["method"] == "ba"
    # the mesh file is the scene: compare with the generator's mesh
    om = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    mesh = Mesh(np.asarray(om.vertices), np.asarray(om.triangles))
    gt = Mesh(synth_scene.seq.mesh_vertices, synth_scene.seq.mesh_faces)
    m = evaluate_map(mesh, reference_mesh=gt, threshold=0.05, n_samples=20_000)
    assert m.precision > 0.95
    glb = trimesh.load(out / "mesh.glb", force="mesh", process=False)
    assert len(glb.faces) == len(mesh.faces)
    summary = json.loads((out / "map.json").read_text())
    assert summary["keyframes"] == len(kfs) and summary["stats"]["faces"] == len(mesh.faces)
    assert summary["colmap"]["mean_reprojection_error_px"] < 1.0
    rec = pycolmap.Reconstruction(str(out / "colmap" / "sparse" / "0"))
    assert rec.num_images() == len(kfs) and rec.num_points3D() > 0
    ns = json.loads((out / "nerfstudio" / "transforms.json").read_text())
    assert len(ns["frames"]) == len(kfs)
    # a second fuse into the SAME folder: --voxel is honoured, every output is replaced, fuse
    # outputs the new options do not produce are deleted, files fuse never writes are kept
    (out / "notes.txt").write_text("mine")
    first_faces = len(mesh.faces)
    assert main(["fuse", str(run), "--voxel", "0.1", "--formats", "ply", "--no-progress"]) == 0
    assert "removed stale" in capsys.readouterr().out
    summary2 = json.loads((out / "map.json").read_text())
    assert summary2["voxel_size"] == 0.1 and "colmap" not in summary2
    for stale in ["mesh.glb", "mesh.obj", "colmap", "nerfstudio"]:
        assert not (out / stale).exists(), stale
    om2 = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    assert len(om2.triangles) == summary2["stats"]["faces"] != first_faces  # the new, coarser mesh
    assert (out / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in out.iterdir()) == ["cameras.glb", "map.json", "mesh.ply", "notes.txt", "points.ply"]
    assert summary2["outputs"] == ["mesh.ply", "points.ply", "cameras.glb", "map.json"]
    # only what an earlier fuse wrote (its map.json) is deleted: a folder of the user's own is kept
    o3 = tmp_path / "o3"
    (o3 / "colmap").mkdir(parents=True)
    (o3 / "colmap" / "mine.txt").write_text("mine")
    assert main(["fuse", str(run), "--voxel", "0.1", "--formats", "ply", "--no-progress", "--out", str(o3)]) == 0
    assert (o3 / "colmap" / "mine.txt").read_text() == "mine" and (o3 / "mesh.ply").is_file()


def test_metric_scale_from_ground_truth_and_colmap(tmp_path, synth_scene):
    from stvo.data.trajectory_io import write_tum
    from stvo_map.export.colmap import write_colmap
    from stvo_map.fusion.tsdf import scale_keyframes
    from stvo_map.quality.metric_scale import scale_from_reference

    kfs = synth_scene.kfs
    seq = synth_scene.seq
    gt = tmp_path / "gt.txt"
    write_tum(gt, seq.timestamps, seq.T_wc)  # every frame, metric
    half = scale_keyframes(kfs, 0.5)
    assert scale_from_reference(half, gt) == pytest.approx(2.0, rel=1e-6)
    write_colmap(tmp_path / "colmap", scale_keyframes(kfs, 3.0))
    assert scale_from_reference(half, tmp_path / "colmap") == pytest.approx(6.0, rel=1e-6)
    # through the CLI: --scale-from makes the map metric
    run = tmp_path / "run"
    half.save(run / "keyframes.npz")
    assert main(["fuse", str(run), "--scale-from", str(gt), "--formats", "ply", "--no-progress"]) == 0
    assert json.loads((run / "map" / "map.json").read_text())["scale"] == pytest.approx(2.0, rel=1e-6)


def test_fuse_bad_input_gives_one_line_error(tmp_path, synth_scene, capsys):
    assert main(["fuse", str(tmp_path / "nope")]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "run folder not found" in err and len(err.strip().splitlines()) == 1

    (tmp_path / "empty").mkdir()
    assert main(["fuse", str(tmp_path / "empty")]) == EXIT_USAGE
    assert "keyframe file not found" in capsys.readouterr().err

    assert main(["fuse", str(tmp_path / "empty"), "--filter-sigmas", "-1"]) == EXIT_USAGE
    assert "--filter-sigmas must be >= 0" in capsys.readouterr().err

    # a degenerate keyframe set (no valid depth): a clear error and no output files
    run = tmp_path / "degenerate"
    kfs = synth_scene.kfs
    replace(kfs, disps_up=np.zeros_like(kfs.disps_up)).save(run / "keyframes.npz")
    assert main(["fuse", str(run), "--no-progress"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "no valid depth" in err and len(err.strip().splitlines()) == 1
    assert not (run / "map").exists()
