"""Where ``stvo-map run`` takes the camera from, and that it says so: a guess is a warning on the
terminal and in run.json (the report lists run.json's warnings), an EXIF focal length is used and
named; run.json ``inputs.intrinsics_source`` is one of calib file, --intrinsics, dataset, calib
auto, exif, guess."""
from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from stvo.data import open_input
from stvo.data.exif import EXIF_IFD_TAG, FOCAL_35MM_TAG
from stvo.data.synthetic import SynthConfig, render_sequence
from stvo_map.pipeline import intrinsics_source

W, H = 160, 120
FRAMES = 40


@pytest.fixture(scope="module")
def frames():
    return render_sequence(SynthConfig(scene="room", trajectory="handheld", frames=FRAMES, width=W, height=H, seed=3))


def _folder(path, seq, f35=None):
    path.mkdir()
    ex = Image.Exif()
    if f35 is not None:
        ex.get_ifd(EXIF_IFD_TAG)[FOCAL_35MM_TAG] = f35
    for i, img in enumerate(seq.images):
        Image.fromarray(img[..., ::-1]).save(path / f"IMG_{i}.jpg", quality=95, exif=ex.tobytes())
    return path


def _run(folder, out, capsys, *extra):
    from stvo_map.cli import main

    rc = main(["run", str(folder), "--out", str(out), "--frontend", "sparse", "--device", "cpu", "--quiet", *extra])
    return rc, capsys.readouterr().err, json.loads((out / "run.json").read_text())


def test_guess_is_a_warning_on_the_terminal_and_in_run_json(frames, tmp_path, capsys):
    folder = _folder(tmp_path / "plain", frames)
    rc, err, info = _run(folder, tmp_path / "out", capsys, "--calib", "guess")
    assert rc == 0, err
    f = 1.2 * W
    assert info["inputs"]["intrinsics_source"] == "guess"
    assert info["inputs"]["intrinsics"][0] == pytest.approx(f)
    warn = [w for w in info["warnings"] if w.startswith("intrinsics:")]
    assert len(warn) == 1 and f"guessed fx = fy = 1.2 x {W} = {f:.0f} px" in warn[0] and "--calib auto" in warn[0]
    assert f"stvo-map run: warning: {warn[0]}" in err.splitlines()  # even with --quiet


def test_exif_focal_is_used_and_named(frames, tmp_path, capsys):
    folder = _folder(tmp_path / "exif", frames, f35=26)
    rc, err, info = _run(folder, tmp_path / "out", capsys)
    assert rc == 0, err
    f = 26 / 36 * W
    assert info["inputs"]["intrinsics_source"] == "exif"
    np.testing.assert_allclose(info["inputs"]["intrinsics"], [f, f, (W - 1) / 2, (H - 1) / 2])
    assert info["inputs"]["intrinsics_note"] == f"intrinsics: EXIF 35 mm focal 26 mm -> fx {f:.0f} px"
    assert not any(w.startswith("intrinsics:") for w in info["warnings"])


def test_other_sources(frames, tmp_path):
    folder = _folder(tmp_path / "f", frames)
    src = open_input(folder, intrinsics=[100, 100, 79.5, 59.5])
    assert intrinsics_source(src, None, [100, 100, 79.5, 59.5], None)[0] == "--intrinsics"
    (tmp_path / "c.txt").write_text("100 100 79.5 59.5\n")
    src = open_input(folder, calib=tmp_path / "c.txt")
    assert src.intrinsics_source == "calib file"
    assert intrinsics_source(src, str(tmp_path / "c.txt"), None, None)[:1] == ("calib file",)
    (folder / "calib.txt").write_text("100 100 79.5 59.5\n")  # found in the folder
    src = open_input(folder)
    source, line, warnings = intrinsics_source(src, None, None, None)
    assert source == "calib file" and warnings == [] and "fx 100 px" in line
    ca = {"camera_model": "SIMPLE_RADIAL", "confidence": "high", "native_intrinsics": [101.0, 101.0, 79.5, 59.5],
          "calib": [101.0, 101.0, 79.5, 59.5, -0.1, 0, 0, 0],
          "undistort": {"applied": True, "corner_displacement_px": 7.9}, "warnings": ["w"]}
    source, line, warnings = intrinsics_source(src, None, ca["calib"], ca)
    assert source == "calib auto" and "radial" in line and "undistorted" in line and warnings == ["w"]


def test_unknown_camera_is_self_calibrated_by_default(frames, tmp_path, capsys):
    """No calibration file, no --intrinsics, no EXIF focal length: run self-calibrates (as --calib
    auto) instead of keeping the 1.2 x width guess, and writes calib_estimated.txt."""
    from stvo.io.run_dir import RunDir

    folder = _folder(tmp_path / "unknown", frames)
    out = tmp_path / "out"
    rc, err, info = _run(folder, out, capsys)
    assert rc == 0, err
    assert info["inputs"]["intrinsics_source"] == "calib auto", info["warnings"]
    f_true = frames.intrinsics[0]
    f_est = info["calib_auto"]["native_intrinsics"][0]
    # 40 frames at 160x120 self-calibrate to within ~15 %; the guess (1.2 x 160 = 192 px) is 100 % off
    assert f_est == pytest.approx(f_true, rel=0.15)
    assert abs(f_est - f_true) < 0.25 * abs(1.2 * W - f_true)
    assert RunDir(out).calib_estimated.is_file()
    assert not [w for w in info["warnings"] if "guessed" in w]
