"""Per-frame tracking quality (stvo.vo.quality): a cut between two scenes and a long gap in one
are found at the frames where they are; a clean sequence has no break."""
from __future__ import annotations

import numpy as np
import pytest

from stvo.data.synthetic import SynthConfig, render_sequence
from stvo.vo.quality import QualityConfig, TrackingQuality

H, W = 120, 160


@pytest.fixture(scope="module")
def two_scenes():
    a = render_sequence(SynthConfig(scene="room", trajectory="handheld", frames=40, height=H, width=W, seed=1))
    b = render_sequence(SynthConfig(scene="corridor", trajectory="forward", frames=12, height=H, width=W, seed=5))
    return a.images, b.images


def _quality(images) -> TrackingQuality:
    q = TrackingQuality()
    for im in images:
        q.push(im)
    return q


def test_clean_sequence_has_no_break(two_scenes):
    q = _quality(two_scenes[0][:20])
    assert q.breaks() == [] and q.summary()["counts"] == {"ok": 20, "weak": 0, "lost": 0}
    assert min(q.overlap[1:]) > 0.6  # consecutive video frames share most corners


def test_a_cut_between_two_scenes_is_one_lost_frame_where_the_cut_is(two_scenes):
    a, b = two_scenes
    images = list(a[:15]) + list(b)  # frame 15 is the first of the other scene
    q = _quality(images)
    brk = q.breaks(source_index=np.arange(100, 100 + len(images)))
    assert [(s["start"], s["end"], s["state"]) for s in brk] == [(15, 15, "lost")]
    assert brk[0]["source_start"] == 115 and brk[0]["min_overlap"] < 0.15
    assert q.summary()["counts"]["lost"] == 1


def test_a_gap_in_one_scene_is_found_and_tracking_resumes_after_it(two_scenes):
    a = two_scenes[0]
    images = list(a[:10]) + list(a[36:40])  # 26 frames dropped: most of the view changed
    q = _quality(images)
    brk = q.breaks()
    assert len(brk) == 1 and brk[0]["start"] == 10 and brk[0]["end"] == 10
    assert q.states[11:] == ["ok"] * 3


def test_mark_lowers_a_state_and_joins_spans():
    q = TrackingQuality()
    rng = np.random.default_rng(0)
    base = (rng.random((H, W)) * 255).astype(np.uint8)
    for _ in range(6):
        q.push(base)  # a static textured frame: every corner found again
    assert q.breaks() == []
    q.mark(2, "weak", "only 9 PnP inliers")
    q.mark(3, "lost", "x")
    q.mark(3, "weak", "never raised back")
    assert q.states[2:4] == ["weak", "lost"]
    assert q.breaks() == [{"start": 2, "end": 3, "frames": 2, "state": "lost", "why": "only 9 PnP inliers",
                           "min_overlap": 1.0}]


def test_large_motion_over_little_texture_is_not_lost(shared_data):
    """TartanAir P000 frames 9-14: a wall a few decimetres away passes the camera (the ground truth
    moves 0.1 m and 0.5 degrees per frame, as elsewhere); LK loses every corner at frames 11 and
    12, the dense flow chains them (the frames overlap), so no frame is lost; the corner tracks'
    failure stays visible as the flow's lower overlap."""
    import cv2

    folder = shared_data / "tartanair" / "P000_320x240" / "image_left"
    images = [cv2.imread(str(folder / f"{k:06d}_left.png")) for k in range(9, 15)]
    q = _quality(images)
    assert "lost" not in q.states
    assert q.inliers[2] >= 15 and 0.15 <= q.overlap[2] < 0.75  # frame 11: by the flow, below the video frames'
    assert "dense flow" in q.reasons[2] or q.states[2] == "ok"
    only_klt = TrackingQuality(QualityConfig(flow_preset=""))
    for im in images:
        only_klt.push(im)
    assert only_klt.states[2:4] == ["lost", "lost"]  # the corner tracks alone call them lost
