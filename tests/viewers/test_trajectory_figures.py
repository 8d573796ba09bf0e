"""Trajectory figures of a real run on KITTI 07: the dataset's ground truth is drawn (the run names no
--gt file), the error figure and --compare of two runs, found by the data plotted in the SVG."""
from __future__ import annotations

import json
import re
import shutil
import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pytest

from stvo.data.trajectory_io import read_kitti, read_tum, write_tum
from stvo_map.cli import main
from viewers.run_trajectories import load_run_trajectories
from viewers.trajectory_plot import TRAJECTORY_COLORS

FRAMES = 16  # a short real run: 16 KITTI frames at 320x96 (dis matcher)
SVG_NS = "{http://www.w3.org/2000/svg}"


@pytest.fixture(scope="module")
def kitti_run(shared_data, tmp_path_factory):
    seq = shared_data / "kitti" / "sequences" / "07"
    out = tmp_path_factory.mktemp("k07") / "dis"
    assert main(["run", str(seq), "--out", str(out), "--preset", "kitti", "--resize", "320x96",
                 "--max-frames", str(FRAMES), "--matcher", "dis", "--quiet"]) == 0
    info = json.loads((out / "run.json").read_text())
    assert info["inputs"]["gt"] is None and (out / "ate.json").is_file()  # the dataset's own ground truth
    return out, read_kitti(shared_data / "kitti" / "poses" / "07.txt")[:FRAMES]


def _curves(svg_path) -> dict[str, np.ndarray]:
    """SVG group id -> (P, 2) vertices of the path drawn in it (matplotlib writes ``M x y L x y ...``)."""
    out = {}
    for g in ET.parse(svg_path).getroot().iter(f"{SVG_NS}g"):
        gid = g.get("id", "")
        if gid.startswith("traj-"):
            path = g.find(f"{SVG_NS}path")
            nums = [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?(?:e-?\d+)?", path.get("d"))]
            out[gid] = np.array(nums).reshape(-1, 2)
    return out


def test_kitti_run_figure_has_the_datasets_ground_truth(kitti_run):
    run_dir, T_gt = kitti_run
    rt = load_run_trajectories(run_dir)
    np.testing.assert_allclose(rt.ground_truth, T_gt[:, :3, 3], atol=1e-9)  # KITTI's poses file
    assert rt.aligned and rt.ate_rmse == pytest.approx(json.loads((run_dir / "ate.json").read_text())["rmse"], rel=1e-6)
    assert main(["render", str(run_dir), "--what", "trajectory", "--figure-formats", "png,pdf,svg", "--no-report"]) == 0
    out = run_dir / "render"
    for name in ("trajectory", "trajectory_error"):
        for ext in ("png", "pdf", "svg"):
            assert (out / f"{name}.{ext}").stat().st_size > 1000
    curves = _curves(out / "trajectory.svg")
    # the ground-truth curve is in the figure: one vertex per ground-truth pose, in the top view and
    # in the x / y / z panels; the x panel's drawn heights are an affine map of KITTI's x
    for panel in ("top", "x", "y", "z"):
        assert len(curves[f"traj-ground-truth-{panel}"]) == FRAMES
    x_drawn = curves["traj-ground-truth-x"][:, 1]
    A = np.stack([T_gt[:, 0, 3], np.ones(FRAMES)], 1)
    resid = x_drawn - A @ np.linalg.lstsq(A, x_drawn, rcond=None)[0]
    assert np.abs(resid).max() < 0.05 * (np.ptp(x_drawn) + 1e-9)
    assert len(curves["traj-estimate-sim3-aligned-top"]) == FRAMES
    # the PNG shows both colours
    img = cv2.imread(str(out / "trajectory.png"))[..., ::-1].astype(int)
    for c in TRAJECTORY_COLORS[:2]:
        rgb = np.array([int(c[i:i + 2], 16) for i in (1, 3, 5)])
        assert (np.abs(img - rgb).sum(-1) < 40).sum() > 100


def test_compare_draws_both_runs_against_the_ground_truth(kitti_run, tmp_path):
    run_dir, T_gt = kitti_run
    # a second run: the same estimate in another Sim(3) frame (monocular: any frame, any scale)
    other = tmp_path / "other"
    shutil.copytree(run_dir, other, ignore=shutil.ignore_patterns("render", "report.html"))
    t, T = read_tum(run_dir / "trajectory_tum.txt")
    S = np.eye(4)
    S[:3, :3] = cv2.Rodrigues(np.array([0.3, -0.2, 0.5]))[0]
    S[:3, 3] = [5.0, -2.0, 1.0]
    T2 = S @ T
    T2[:, :3, 3] *= 3.0
    write_tum(other / "trajectory_tum.txt", t, T2)
    # and a COLMAP check of it that registered every second frame, exactly, in COLMAP's own frame
    T_col = np.linalg.inv(S) @ T_gt[::2]
    write_tum(other / "colmap_trajectory_tum.txt", t[::2], T_col)
    a, b = load_run_trajectories(run_dir), load_run_trajectories(other)
    np.testing.assert_allclose(b.estimate, a.estimate, atol=1e-6)  # the alignment undoes any Sim(3)
    np.testing.assert_allclose(b.colmap, T_gt[::2, :3, 3], atol=1e-6)  # COLMAP's path in the ground truth's frame
    assert main(["render", "--compare", str(run_dir), str(other), "--out", str(tmp_path / "fig"),
                 "--figure-formats", "svg"]) == 0
    curves = _curves(tmp_path / "fig" / "compare_trajectories.svg")
    tops = sorted(k for k in curves if k.endswith("-top"))
    assert "traj-ground-truth-top" in tops
    runs = [k for k in tops if k.startswith("traj-dis-dis") or k.startswith("traj-other-dis")]
    assert len(runs) == 2 and all(len(curves[k]) == FRAMES for k in runs)
    assert len(curves["traj-colmap-other-dis-top"]) == FRAMES // 2
    assert (tmp_path / "fig" / "compare_trajectories.png").is_file()


def test_compare_bad_input_is_one_line(tmp_path, capsys):
    assert main(["render", "--compare", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "run folder not found" in err[0]
    assert main(["render"]) == 2
