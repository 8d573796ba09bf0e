"""The pipeline's stages (stvo_map.pipeline): a stage rerun alone on an existing run folder writes the
same files as the chain did, and `all` takes its options from the groups of `run` and `fuse`."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from stvo.io.run_dir import RunDir
from stvo_map.cli import build_parser

MAP_KEYFRAMES = 8  # keyframes of the synthetic scene in the run folder (the stereo's cost grows with them)


def _run_folder(tmp_path, synth_scene):
    """A run folder as `stvo-map run` leaves it: keyframes.npz and run.json (its command makes
    `--depth auto` the multi-view stereo)."""
    kfs = synth_scene.kfs.select(np.arange(MAP_KEYFRAMES))
    run = RunDir(tmp_path / "run")
    run.path.mkdir()
    kfs.save(run.keyframes)
    run.info.write_text(json.dumps({"command": "stvo-map run"}))
    return run


def test_map_stages_rerun_alone_write_the_same_files(tmp_path, synth_scene):
    from stvo_map.pipeline import MapOptions, exports, fuse_map, fusion, keyframe_depth

    run = _run_folder(tmp_path, synth_scene)
    opts = MapOptions(colmap=True, progress=False)
    summary = fuse_map(run, opts)  # keyframe depth -> fusion -> exports, in memory
    md = run.map_dir()
    assert summary["depth"]["method"] == "mvs" and summary["depth"]["keyframes_mvs"] > 0
    files = [md.mesh("ply"), md.mesh("obj"), md.points, md.cameras, md.colmap / "sparse" / "0" / "points3D.bin"]
    chain = {p: p.read_bytes() for p in files}
    depths = md.read_depths()
    stats = json.loads(md.summary.read_text())["stats"]

    # the fusion alone reads the stereo's depth back from map/depths.npz: the same mesh and cloud bytes
    for p in files[:4]:
        p.unlink()
    fusion(run, opts)
    for p in files[:4]:
        assert p.read_bytes() == chain[p], p.name
    # the exports alone (they fuse again from the folder, no stereo): the same COLMAP model, map.json numbers
    exports(run, opts)
    assert files[4].read_bytes() == chain[files[4]]
    assert json.loads(md.summary.read_text())["stats"] == stats
    # the keyframe depth alone: the same depths.npz contents
    md.depths.unlink()
    keyframe_depth(run, opts)
    again = md.read_depths()
    for key in ("depth", "confidence", "inv_sigma", "method", "views", "source_index"):
        assert np.array_equal(again[key], depths[key]), key


LOOP_KEYFRAMES = 36  # keyframes 10 degrees apart on a circle: the last one overlaps the first (tests/globalopt)


def _vo_run_folder(tmp_path):
    """A run folder as the odometry stage leaves it, of a drifted VO around a circle that closes on
    itself: trajectory_vo_tum.txt, keyframes_vo.npz, run.json (with a --gt file)."""
    from stvo.data import write_tum
    from stvo.io.run_dir import KEYFRAMES_VO_FILE, TRAJECTORY_VO_FILE
    from stvo_map.pipeline import VO_RUN_COMMAND
    from tests.globalopt.conftest import circle_poses, drifted, keyframe_set, render, room_centre

    T = circle_poses(LOOP_KEYFRAMES, 0.5, room_centre(0))
    images, depths, K, _ = render(T, seed=0)
    Td, lam = drifted(T, np.radians(0.5), 0.01)  # 18 degrees and x1.4 around the circle
    kfs = keyframe_set(images, depths, K, Td, lam)
    run = RunDir(tmp_path / "run")
    run.path.mkdir()
    write_tum(run.trajectory_vo, kfs.timestamps, Td)
    kfs.save(run.keyframes_vo)
    write_tum(tmp_path / "gt.txt", kfs.timestamps, T)
    info = {"command": VO_RUN_COMMAND, "status": "ok", "error": None, "partial": False, "frames": LOOP_KEYFRAMES,
            "inputs": {"gt": str(tmp_path / "gt.txt")}, "tracking_quality": None, "warnings": ["a VO warning"],
            "seconds": {"total": 10.0}, "global_opt": None, "outputs": [TRAJECTORY_VO_FILE, KEYFRAMES_VO_FILE]}
    run.info.write_text(json.dumps(info))
    return run


def test_global_optimization_reruns_alone_on_the_run_folder(tmp_path, capsys):
    """The stage reads the VO's result from the run folder and closes the loop; run again alone it
    writes the same bytes and replaces its run.json entries; switched off it hands on the VO's files;
    on again after that, the same bytes as the first time."""
    import os

    from stvo_map.cli import main
    from stvo_map.pipeline import GlobalOptOptions, global_optimization

    run = _vo_run_folder(tmp_path)
    go = global_optimization(run, GlobalOptOptions(quiet=True))
    info = run.read_info()
    assert go.record["loops"] >= 1 and info["global_opt"]["loops"] == go.record["loops"]
    assert info["ate"]["rmse"] < 0.1 * go.record["ate_rmse_vo"]  # the loop closed
    assert run.trajectory.read_bytes() != run.trajectory_vo.read_bytes()
    assert not os.path.samefile(run.keyframes, run.keyframes_vo)
    first = {p: p.read_bytes() for p in (run.trajectory, run.keyframes, run.ate)}
    assert info["seconds"]["total"] == pytest.approx(10.0 + info["seconds"]["global_opt"])
    assert info["warnings"][0] == "a VO warning" and info["outputs"][:2] == ["trajectory_tum.txt", "keyframes.npz"]

    # alone again, through the command: the same bytes; run.json's entries replaced, not added to
    assert main(["global-opt", str(run.path), "--quiet"]) == 0
    assert {p: p.read_bytes() for p in first} == first
    again = run.read_info()
    assert again["warnings"] == info["warnings"] and again["outputs"] == info["outputs"]
    assert again["seconds"]["total"] == pytest.approx(10.0 + again["seconds"]["global_opt"])
    for key in ("loops", "relocalizations", "segments", "verified", "edges", "ate_rmse_vo", "scale_range"):
        assert again["global_opt"][key] == info["global_opt"][key], key

    # off (run --no-global-opt): the VO's files are the run's, the keyframes stored once (a hard link)
    global_optimization(run, GlobalOptOptions(enabled=False, quiet=True))
    off = run.read_info()
    assert off["global_opt"] is None and off["warnings"] == ["a VO warning"]
    assert off["seconds"]["total"] == pytest.approx(10.0)
    assert run.trajectory.read_bytes() == run.trajectory_vo.read_bytes()
    assert os.path.samefile(run.keyframes, run.keyframes_vo)
    assert off["ate"]["rmse"] == info["global_opt"]["ate_rmse_vo"]
    # on again: the files of the first time
    global_optimization(run, GlobalOptOptions(quiet=True))
    assert {p: p.read_bytes() for p in first} == first and not os.path.samefile(run.keyframes, run.keyframes_vo)

    # the stage failing (here on a tracking record it cannot read): the VO's files are the run's and run.json
    # says so; the stage again on the repaired record: the files of the first time, the error gone
    run.info.write_text(json.dumps({**off, "tracking_quality": {"breaks": [{"state": "lost"}]}}))
    failed = global_optimization(run, GlobalOptOptions(quiet=True))
    bad = run.read_info()
    assert failed.failure is not None and bad["status"] == "error" and bad["global_opt"] is None
    assert bad["error"] == bad["global_opt_error"] and "KeyError" in bad["error"]
    assert run.trajectory.read_bytes() == run.trajectory_vo.read_bytes()
    run.info.write_text(json.dumps({**bad, "tracking_quality": None}))
    global_optimization(run, GlobalOptOptions(quiet=True))
    good = run.read_info()
    assert good["status"] == "ok" and good["error"] is None and "global_opt_error" not in good
    assert {p: p.read_bytes() for p in first} == first

    # a partial run or a folder without the VO's keyframes: one line, exit 2
    capsys.readouterr()
    run.info.write_text(json.dumps({**off, "partial": True}))
    assert main(["global-opt", str(run.path), "--quiet"]) == 2
    assert "partial" in capsys.readouterr().err
    run.info.write_text(json.dumps(off))
    run.keyframes_vo.unlink()
    assert main(["global-opt", str(run.path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "keyframes_vo.npz" in err


def _options(sub: str) -> dict[str, argparse.Action]:
    p = build_parser(only=sub.replace("-", "_"))
    sp = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction)).choices[sub]
    return {s: a for a in sp._actions for s in a.option_strings}


# fuse's own spelling of what `all` names otherwise: its map folder (`all`: DIR/map), the stereo's
# device (`all`: the VO's --device), the exports (`all`: --exports), progress (`all`: --quiet),
# Rerun (`all`: one recording for run and fuse)
FUSE_ONLY = {"--out", "--device", "--colmap", "--nerfstudio", "--no-progress", "--rerun", "-h", "--help"}
# run's: the monocular prior's flags are `all`'s as fuse defines them (the map's prior, and the SAM's
# with --matcher stvo), whose help says what the map uses it for
RUN_ONLY = {"--out", "--quiet", "--rerun", "--depth-prior", "--depth-weights", "--depth-encoder",
            "--depth-input-size", "-h", "--help"}


def _same(a: argparse.Action, b: argparse.Action) -> bool:
    return (a.default, a.choices, a.type, a.metavar, a.help, type(a)) == \
        (b.default, b.choices, b.type, b.metavar, b.help, type(b))


def test_all_help_lists_the_vo_and_fuse_options():
    run, fuse, all_ = _options("run"), _options("fuse"), _options("all")
    vo = set(run) - RUN_ONLY
    maps = set(fuse) - FUSE_ONLY
    assert {"--calib", "--matcher", "--preset", "--set", "--no-global-opt"} <= vo
    assert {"--voxel", "--depth", "--mvs-size", "--mvs-views", "--scale-from", "--formats", "--min-views",
            "--reference", "--depth-prior", "--depth-weights", "--depth-encoder", "--depth-input-size"} <= maps
    for flag in vo:
        assert flag in all_ and _same(run[flag], all_[flag]), flag
    for flag in maps:
        assert flag in all_ and _same(fuse[flag], all_[flag]), flag
    p = build_parser(only="all")
    sp = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction)).choices["all"]
    text = sp.format_help()
    assert all(flag in text for flag in vo | maps)


def test_all_gives_the_stages_the_options_run_and_fuse_give():
    from stvo_map.commands.fuse import map_options
    from stvo_map.commands.run import run_options

    vo = ["--intrinsics", "500,500,319.5,239.5", "--matcher", "dis", "--preset", "kitti", "--set", "warmup=9",
          "--stride", "2", "--resize", "320x240", "--max-frames", "40", "--no-global-opt"]
    maps = ["--voxel", "0.05", "--depth", "ba", "--mvs-size", "640x480", "--formats", "ply", "--min-views", "3",
            "--scale", "2.5", "--filter-tol", "0.02"]
    a = build_parser(only="all").parse_args(["all", "in.mp4", "--out", "o", "--quiet", *vo, *maps])
    r = build_parser(only="run").parse_args(["run", "in.mp4", "--out", "o", "--quiet", *vo])
    f = build_parser(only="fuse").parse_args(["fuse", "o", *maps])
    assert run_options(a) == run_options(r)
    kw = dict(out=None, device="auto", colmap=False, nerfstudio=False, progress=False)
    assert map_options(a, **kw) == map_options(f, **kw)
    assert map_options(a, **kw).voxel == 0.05 and map_options(a, **kw).mvs_size == 640 * 480
