"""``stvo-map run`` with the global optimization (default) and without (``--no-global-opt``), end to
end on an image folder of two unrelated synthetic rooms (subprocesses, real files)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from stvo.data.synthetic import SynthConfig, render_sequence
from stvo.io.run_dir import RunDir
from tests.globalopt.conftest import HALF_RES, run_cli

SIZE = (120, 160)  # (H, W)
PER_SCENE = 30


@pytest.fixture(scope="module")
def two_rooms(tmp_path_factory):
    """30 frames of one room, then 30 of another (a cut no match can bridge), as numbered PNGs."""
    out = tmp_path_factory.mktemp("two_rooms")
    n = 0
    for seed in (3, 4):
        seq = render_sequence(SynthConfig(scene="room", trajectory="handheld", frames=PER_SCENE, height=SIZE[0],
                                          width=SIZE[1], seed=seed))
        for im in seq.images:
            cv2.imwrite(str(out / f"frame_{n:04d}.png"), im)
            n += 1
    fx, fy, cx, cy = seq.intrinsics
    return out, f"{fx},{fy},{cx},{cy}"


def _run(folder, intr, out, *extra):
    res = run_cli("run", folder, "--out", out, "--intrinsics", intr, "--matcher", "dis", "--device", "cpu", "--quiet",
               *HALF_RES, *extra)
    assert res.returncode == 0, res.stderr
    return RunDir(out)


def test_two_rooms_two_segments_and_off_switch(two_rooms, tmp_path):
    folder, intr = two_rooms
    on = _run(folder, intr, tmp_path / "on")
    info = on.read_info()
    go = info["global_opt"]
    assert info["tracking_breaks"] and any(b["state"] == "lost" for b in info["tracking_breaks"])
    assert go["segments_vo"] >= 2 and go["segments"] >= 2 and go["relocalizations"] == 0
    assert any("segments" in w for w in info["warnings"])
    assert info["seconds"]["global_opt"] == go["seconds"]["total"] > 0
    t, T = on.read_trajectory()
    assert len(t) == 2 * PER_SCENE and np.isfinite(T).all()
    assert on.trajectory_vo.is_file()
    # off: no stage; the run's files are the VO's, byte for byte, and the VO's poses are the ones
    # the stage started from
    off = _run(folder, intr, tmp_path / "off", "--no-global-opt")
    assert off.read_info()["global_opt"] is None
    assert off.trajectory.read_bytes() == off.trajectory_vo.read_bytes()
    assert off.keyframes.read_bytes() == off.keyframes_vo.read_bytes()
    _, T_off = off.read_trajectory()
    from stvo.data.trajectory_io import read_tum

    _, T_vo = read_tum(on.trajectory_vo)
    assert np.allclose(T_vo, T_off, atol=1e-6)
    assert json.loads((tmp_path / "on" / "run.json").read_text())["global_opt"]["keyframes"] == len(on.load_keyframes())
    # the stage alone on the run without it: the files of the run with it, byte for byte, and its record
    res = run_cli("global-opt", off.path, "--quiet")
    assert res.returncode == 0, res.stderr
    for name in ("trajectory", "keyframes", "trajectory_vo", "keyframes_vo"):
        assert getattr(off, name).read_bytes() == getattr(on, name).read_bytes(), name
    a, b = off.read_info(), on.read_info()
    for key in ("loops", "relocalizations", "segments", "segments_vo", "cuts", "edges"):
        assert a["global_opt"][key] == b["global_opt"][key], key
    assert a["warnings"] == b["warnings"] and a["outputs"] == b["outputs"]
