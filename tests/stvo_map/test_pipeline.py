"""The pipeline's stages (stvo_map.pipeline): a stage rerun alone on an existing run folder writes the
same files as the chain did, and `all` takes its options from the groups of `run` and `fuse`."""
from __future__ import annotations

import argparse
import json

import numpy as np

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


def _options(sub: str) -> dict[str, argparse.Action]:
    p = build_parser(only=sub.replace("-", "_"))
    sp = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction)).choices[sub]
    return {s: a for a in sp._actions for s in a.option_strings}


# fuse's own spelling of what `all` names otherwise: its map folder (`all`: DIR/map), the stereo's
# device (`all`: the VO's --device), the exports (`all`: --exports), progress (`all`: --quiet),
# Rerun (`all`: one recording for run and fuse); and the map's monocular prior, whose flags `run`
# uses for the SAM's depth
FUSE_ONLY = {"--out", "--device", "--colmap", "--nerfstudio", "--no-progress", "--rerun", "--depth-prior",
             "--depth-weights", "--depth-encoder", "--depth-input-size", "-h", "--help"}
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
            "--reference"} <= maps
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
