"""One small demo (synth -> all: run, fuse, render, report), checked as a user would look at it:
report.html in a real headless Chromium at laptop and phone width, the Rerun recording read back,
the fly-through MP4 opened with OpenCV, and every output linked from the report."""
from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from stvo.data.trajectory_io import read_tum
from stvo.vo.keyframe_set import KeyframeSet
from stvo_map.cli import main

# 16 frames at 256x192, 4 fps: enough motion per frame for DROID's keyframe selection, ~25 s of CPU
DEMO_ARGS = ["--frames", "16", "--fps", "4", "--size", "256x192", "--quiet"]
SECTIONS = ("summary", "map", "accuracy", "depth", "stages", "warnings", "inputs", "files")
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
                  "--enable-logging=stderr", "--v=0", "--virtual-time-budget=10000"]
# CSS pixel widths of a laptop screen and a phone (iPhone 12-15); tall windows, so that the
# screenshot holds the figures too (headless Chromium shoots the window only)
LAPTOP, PHONE = (1280, 2400), (390, 2400)


def _has_rerun() -> bool:
    try:
        import rerun  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    argv = ["demo", "--out", str(out)] + DEMO_ARGS
    if _has_rerun():
        argv += ["--rerun", str(out / "demo.rrd")]
    assert main(argv) == 0
    return out


class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.hrefs, self.srcs, self.ids = [], [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "href" in a:
            self.hrefs.append(a["href"])
        if "src" in a:
            self.srcs.append(a["src"])
        if tag == "section" and "id" in a:
            self.ids.append(a["id"])


def _parse(path: Path) -> _Links:
    p = _Links()
    p.feed(path.read_text())
    return p


def test_demo_report_links_every_output_and_embeds_its_images(demo, capsys):
    run = demo / "run"
    report = run / "report.html"
    assert report.is_file()
    links = _parse(report)
    assert links.ids == list(SECTIONS)  # no COLMAP section: the demo did not run colmap-check
    # every output of run, fuse and render is linked, and every link resolves
    outputs = [p for d in (run, run / "map", run / "render") for p in d.iterdir()
               if p.name not in ("map", "render", "report.html")]
    anchors = [h for h in links.hrefs if h.startswith("#")]
    assert all(h[1:] in links.ids for h in anchors)  # in-page links point at sections
    files = [h for h in links.hrefs if not h.startswith("#")]
    linked = {os.path.normpath(run / h) for h in files}
    missing = [str(p) for p in outputs if os.path.normpath(p) not in linked]
    assert not missing, f"outputs not linked from report.html: {missing}"
    assert all((run / h).exists() for h in files)
    assert not [u for u in links.hrefs + links.srcs if re.match(r"^([a-z][a-z0-9+.-]*:)?//", u)]  # nothing external
    # images are embedded PNGs that decode: map, 2 trajectory figures, 4 depth images
    assert len(links.srcs) == 7 and all(s.startswith("data:image/png;base64,") for s in links.srcs)
    for s in links.srcs:
        img = cv2.imdecode(np.frombuffer(base64.b64decode(s.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.std() > 5
    text = report.read_text()
    info = json.loads((run / "run.json").read_text())
    assert f"{info['ate']['rmse']:.4g}" in text  # the run's ATE
    for w in info["warnings"]:
        assert w.replace("<", "&lt;").replace(">", "&gt;") in text  # every warning of the run
    assert f"{info['seconds']['total']:.4g}" in text  # time of the run stage


def _chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        msg = "Debian chromium is not installed (scripts/setup_env.sh installs it as root)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return exe


def _open_in_chromium(exe: str, page: Path, size: tuple[int, int], shot: Path, profile: Path):
    """Load ``page`` in headless Chromium: (DOM after load, stderr). The probe copy of the page adds
    a script that records, once loaded, each image's decoded size and the page's scroll width."""
    probe = page.with_name("probe_" + page.name)
    probe.write_text(page.read_text().replace("</body>", """<script>
window.addEventListener('load', () => {
  const imgs = [...document.images].map(i => i.complete && i.naturalWidth > 0 ? i.naturalWidth : 0);
  document.body.dataset.images = imgs.join(',');
  document.body.dataset.scroll = document.documentElement.scrollWidth + ',' + window.innerWidth;
});</script></body>"""))
    try:
        r = subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}",
                            f"--screenshot={shot}", "--dump-dom", probe.as_uri()],
                           capture_output=True, text=True, timeout=120)
    finally:
        probe.unlink()
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout, r.stderr


@pytest.mark.parametrize("size", [LAPTOP, PHONE], ids=["laptop", "phone"])
def test_report_in_headless_chromium(demo, size, tmp_path):
    exe = _chromium()
    page = demo / "run" / "report.html"
    shot = tmp_path / f"report_{size[0]}.png"
    dom, log = _open_in_chromium(exe, page, size, shot, tmp_path / "profile")
    # no console message at all (the page has no script of its own; a failed load would log one)
    console = [l for l in log.splitlines() if ":CONSOLE" in l]
    assert not console, console
    body = dom[dom.index("<body"):dom.index(">", dom.index("<body"))]
    images = [int(v) for v in body.split('data-images="')[1].split('"')[0].split(",")]
    assert len(images) == 7 and all(w > 0 for w in images)  # every image decoded
    scroll_w, inner_w = (int(v) for v in body.split('data-scroll="')[1].split('"')[0].split(","))
    assert scroll_w <= inner_w  # nothing sticks out sideways, on a phone too
    for sid in SECTIONS:
        assert f'id="{sid}"' in dom
    img = cv2.imread(str(shot))
    assert img.shape[:2] == (size[1], size[0])
    # not blank: dark text, and the map render and figures, on the light page background
    px = img.astype(int)
    text = (px.sum(-1) < 200).mean()
    ink = (np.abs(px - px[2, 2]).sum(-1) > 150).mean()
    colour = ((px.max(-1) - px.min(-1)) > 30).mean()
    assert text > 0.003 and ink > 0.02 and colour > 0.003, (text, ink, colour)


def test_flythrough_mp4_opens_with_the_expected_frames(demo):
    run = demo / "run"
    cap = cv2.VideoCapture(str(run / "render" / "flythrough.mp4"))
    assert cap.isOpened()
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    n = len(read_tum(run / "trajectory_tum.txt")[0])
    assert len(frames) == n  # one frame per pose (fewer than the 300-frame cap)
    kfs = KeyframeSet.load(run / "keyframes.npz")
    assert frames[0].shape == kfs.images[0].shape
    for f in frames:
        assert f.std() > 10 and (f < 240).any(-1).mean() > 0.3  # the map fills the view, not blank
    # the first frame is the map seen from the first pose: it looks like the first keyframe
    first = frames[0].astype(int)
    seen = (first < 245).any(-1)
    err = np.abs(first - kfs.images[0].astype(int)).mean(-1)[seen]
    assert np.median(err) < 30


def test_rerun_recording_reads_back(demo):
    if not _has_rerun():
        pytest.skip("rerun-sdk is not installed (pip install 'stvo-map[viewer]')")
    from rerun.chunk import RrdReader

    run = demo / "run"
    rows: dict[str, int] = {}
    translations = []  # (frame, xyz) of world/camera
    mesh_vertices = 0
    for ch in RrdReader(demo / "demo.rrd").stream():
        rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
        rb = ch.to_record_batch()
        names = rb.schema.names
        if ch.entity_path == "/world/camera" and "Transform3D:translation" in names:
            fr = rb.column(names.index("frame")).to_pylist()
            tr = rb.column(names.index("Transform3D:translation")).to_pylist()
            translations += [(f, np.asarray(t[0])) for f, t in zip(fr, tr)]
        if ch.entity_path == "/world/map/mesh":
            mesh_vertices = len(rb.column(names.index("Mesh3D:vertex_positions")).to_pylist()[0])
    info = json.loads((run / "run.json").read_text())
    fmap = json.loads((run / "map" / "map.json").read_text())
    assert rows["/world/camera/image"] == info["frames"]  # every frame
    assert rows["/world/camera"] == info["frames"]
    assert rows["/world/keyframe"] == rows["/world/keyframe/depth"] == rows["/world/keyframe/image"] == info["keyframes"]
    assert rows["/world/trajectory"] == rows["/world/keyframes"] == rows["/world/map/points"] == 1
    assert mesh_vertices == fmap["stats"]["vertices"]
    # the logged camera path is the written trajectory
    _, T = read_tum(run / "trajectory_tum.txt")
    got = np.array([t for _, t in sorted(translations, key=lambda x: x[0])])
    np.testing.assert_allclose(got, T[:, :3, 3], atol=1e-5)


def test_all_bad_input_and_missing_rerun_sdk_are_one_line(tmp_path, capsys, monkeypatch):
    assert main(["all", str(tmp_path / "missing.mp4"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "input not found" in err[0]
    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    assert main(["all", str(tmp_path / "missing.mp4"), "--out", str(tmp_path / "o"), "--rerun", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'stvo-map[viewer]'" in err[0]


def test_fuse_rerun_of_its_own_logs_cameras_and_map(demo, tmp_path):
    if not _has_rerun():
        pytest.skip("rerun-sdk is not installed (pip install 'stvo-map[viewer]')")
    from rerun.chunk import RrdReader

    run = demo / "run"
    rrd = tmp_path / "fuse.rrd"
    assert main(["fuse", str(run), "--out", str(tmp_path / "map"), "--formats", "ply", "--no-progress",
                 "--rerun", str(rrd)]) == 0
    rows: dict[str, int] = {}
    for ch in RrdReader(rrd).stream():
        rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
    kfs = KeyframeSet.load(run / "keyframes.npz")
    # no input frames in fuse: the keyframes are the cameras
    assert "/world/camera/image" not in rows
    assert rows["/world/camera"] == rows["/world/keyframe"] == rows["/world/keyframe/depth"] == len(kfs)
    assert rows["/world/map/mesh"] == rows["/world/map/points"] == 1


def test_render_video_options_and_errors(demo, tmp_path, capsys):
    run = demo / "run"
    out = tmp_path / "v"
    assert main(["render", str(run), "--what", "depth", "--depth-keyframes", "1", "--video", "--video-frames", "3", "--video-size", "64x48",
                 "--video-fps", "5", "--out", str(out), "--no-report", "--quiet"]) == 0
    cap = cv2.VideoCapture(str(out / "flythrough.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 3 and cap.get(cv2.CAP_PROP_FPS) == pytest.approx(5.0)
    ok, f = cap.read()
    assert ok and f.shape == (48, 64, 3)
    assert main(["render", str(run), "--video", "--video-frames", "0", "--out", str(out)]) == 2
    assert "--video-frames" in capsys.readouterr().err
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(run / "trajectory_tum.txt", bare)
    assert main(["render", str(bare), "--video"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stvo-map fuse" in err[0]
