"""RunDir: the run folder's names and readers, and the rule that only stvo.io.run_dir spells them."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest

from stvo.data.trajectory_io import write_tum
from stvo.errors import InputError
from stvo.io import run_dir as layout
from stvo.io.run_dir import MapDir, RunDir, read_json

REPO = Path(__file__).resolve().parents[2]
# string literals that are a run-folder name but name something else: (file, literal, why)
OTHER_LAYOUTS = {
    ("stvo_map/export/nerfstudio.py", "points.ply"),  # inside the nerfstudio dataset (nerfstudio's own layout)
}


def _poses(n: int) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = np.arange(3 * n, dtype=np.float64).reshape(n, 3) * 0.1
    return T


def test_read_trajectory_round_trip_and_missing(tmp_path):
    rd = RunDir(tmp_path)
    with pytest.raises(InputError, match="trajectory_tum.txt"):
        rd.read_trajectory()
    t = np.array([0.0, 0.1, 0.2])
    write_tum(rd.trajectory, t, _poses(3))
    t2, T2 = rd.read_trajectory()
    np.testing.assert_allclose(t2, t)
    np.testing.assert_allclose(T2, _poses(3), atol=1e-9)
    assert rd.read_colmap_trajectory() is None
    assert rd.trajectory == tmp_path / "trajectory_tum.txt"


def test_json_readers(tmp_path):
    rd = RunDir(tmp_path)
    assert rd.read_info() is None and rd.read_ate() is None and rd.read_colmap_check() is None
    rd.info.write_text('{"frames": 3}')
    assert rd.read_info() == {"frames": 3}
    rd.ate.write_text("{not json")
    with pytest.raises(InputError, match="ate.json"):
        rd.read_ate()
    assert read_json(tmp_path / "absent.json") is None


def test_map_dir_mesh_lookup_order_and_scale(tmp_path):
    rd = RunDir(tmp_path)
    md = rd.map_dir()
    assert md.path == tmp_path / "map" and rd.map_dir(tmp_path / "elsewhere") == MapDir(tmp_path / "elsewhere")
    md.path.mkdir()
    assert md.find_mesh() is None and md.find_points() is None and md.scale() == 1.0
    md.mesh("glb").write_bytes(b"x")
    md.mesh("obj").write_bytes(b"x")
    assert md.find_mesh() == md.path / "mesh.obj"  # obj before glb
    md.mesh("ply").write_bytes(b"x")
    assert md.find_mesh() == md.path / "mesh.ply"
    md.summary.write_text('{"scale": 2.5}')
    assert md.scale() == 2.5


def test_render_dir_names(tmp_path):
    rend = RunDir(tmp_path).render_dir()
    rend.path.mkdir()
    for i in (12, 3):
        rend.depth(i).write_bytes(b"x")
    assert [p.name for p in rend.depth_images()] == ["depth_000003.png", "depth_000012.png"]
    assert rend.image("map").name == "map.png" and rend.video.name == "flythrough.mp4"


def _literals(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text())
    docs = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and n.body
            and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    return [(n.lineno, n.value) for n in ast.walk(tree)
            if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docs]


def test_run_folder_names_are_spelled_in_one_module():
    names = {v for k, v in vars(layout).items() if k.isupper() and isinstance(v, str) and "." in v}
    assert {"trajectory_tum.txt", "keyframes.npz", "run.json", "ate.json", "map.json", "render.json"} <= names
    owner = REPO / "stvo" / "io" / "run_dir.py"
    bad = []
    for top in ("stvo", "stvo_map", "viewers", "scripts"):
        for path in sorted((REPO / top).rglob("*.py")):
            if path == owner:
                continue
            rel = path.relative_to(REPO).as_posix()
            for line, text in _literals(path):
                words = set(re.findall(r"[\w.-]+", text))
                bad += [f"{rel}:{line}: {text!r}" for name in sorted(names & words) if (rel, name) not in OTHER_LAYOUTS]
    assert not bad, "run-folder file names outside stvo/io/run_dir.py:\n" + "\n".join(sorted(set(bad)))
