"""The order of an unordered image folder (stvo.globalopt.ordering): rendered synthetic frames given
shuffled come back as a chain of ground-truth neighbours; the path search against a known line; the
reordered frame source; the result put back in the frames' own order and into the stream's again."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from stvo.data.synthetic import SynthConfig, render_sequence
from stvo.globalopt.ordering import (FrameOrder, in_own_order, order_component, order_frames, stream_pairs,
                                     stream_rows, to_own, to_stream)
from stvo.globalopt.stage import extra_keyframe_pairs
from stvo.vo.keyframe_set import KeyframeSet
from stvo.vo.result import VOResult

N_FRAMES = 30
SIZE = (120, 160)  # (H, W)


@pytest.fixture(scope="module")
def handheld():
    return render_sequence(SynthConfig(scene="room", trajectory="handheld", frames=N_FRAMES, height=SIZE[0],
                                       width=SIZE[1], seed=3))


def test_path_through_points_on_a_line():
    """Costs that grow with the distance along a line (with a little noise): the path found from a
    shuffled start is the line's order, one way or the other."""
    rng = np.random.default_rng(0)
    n = 25
    x = np.sort(rng.uniform(0, 1, n))  # positions in image diagonals: neighbours move a few percent
    D = np.abs(x[:, None] - x[None]) * (1 + 0.05 * rng.random((n, n)))
    D = np.minimum(D, D.T)
    D[D > 0.3] = np.inf  # far pairs are not verified
    perm = rng.permutation(n)
    got = perm[order_component(D[np.ix_(perm, perm)])]
    assert np.array_equal(got, np.arange(n)) or np.array_equal(got, np.arange(n)[::-1])


def test_shuffled_frames_come_back_as_neighbours(handheld):
    """The rendered hand-held sequence given in a random order: one component, every step a verified
    pair, and each step joins frames at most 2 apart in the capture (the recovered order is the
    capture's up to a reversal)."""
    rng = np.random.default_rng(1)
    perm = rng.permutation(N_FRAMES)
    fo = order_frames([handheld.images[i] for i in perm])
    rec = fo.record()
    assert rec["components"] == [N_FRAMES] and rec["breaks"] == [] and rec["unmatched"] == []
    assert sorted(fo.order.tolist()) == list(range(N_FRAMES))
    capture = perm[fo.order]
    assert np.abs(np.diff(capture)).max() <= 2, capture
    # the chain's steps are short in space too: each at most twice the capture's largest step
    c = handheld.T_wc[:, :3, 3]
    steps = np.linalg.norm(np.diff(c[capture], axis=0), axis=1)
    assert steps.max() <= 2.0 * np.linalg.norm(np.diff(c, axis=0), axis=1).max()
    # every pair of consecutive capture frames is among the verified pairs
    gi, gj = perm[fo.pairs[:, 0]], perm[fo.pairs[:, 1]]
    verified = set(zip(np.minimum(gi, gj).tolist(), np.maximum(gi, gj).tolist()))
    assert {(k, k + 1) for k in range(N_FRAMES - 1)} <= verified


def test_unrelated_image_is_its_own_component(handheld):
    """An image of another scene (flat noise, no match with the room) is not put inside the chain: it
    comes last, alone, and is reported unmatched."""
    noise = np.random.default_rng(2).integers(0, 255, (*SIZE, 3), dtype=np.uint8)
    noise = cv2.GaussianBlur(noise, (0, 0), 3)
    imgs = [handheld.images[i] for i in range(12)]
    fo = order_frames(imgs[:5] + [noise] + imgs[5:])
    rec = fo.record()
    assert rec["components"] == [12, 1] and rec["unmatched"] == [5] and fo.order[-1] == 5
    assert rec["breaks"] == [12]


def _result(n: int, kf_rows: np.ndarray, T: np.ndarray, t: np.ndarray) -> VOResult:
    K = len(kf_rows)
    H, W = 16, 16
    kfs = KeyframeSet(timestamps=t[kf_rows], frame_index=kf_rows, T_wc=T[kf_rows], intrinsics=np.ones((K, 4)),
                      disps=np.ones((K, 2, 2), np.float32) * np.arange(K)[:, None, None],
                      disps_up=np.ones((K, H, W), np.float32), confidence=np.ones((K, H, W), np.float32),
                      images=np.zeros((K, H, W, 3), np.uint8), source_index=kf_rows + 100)
    is_kf = np.zeros(n, bool)
    is_kf[kf_rows] = True
    return VOResult(timestamps=t, T_wc=T, is_keyframe=is_kf, keyframes=kfs)


def test_own_order_and_back():
    """A stream of 6 frames tracked in the order [3, 0, 5, 1, 4, 2] (their own positions): put back
    in own order, each pose sits at its own time; back in stream order, everything is as it was."""
    order = np.array([3, 0, 5, 1, 4, 2])
    own_t = order / 30.0  # each stream position's own timestamp
    n = len(order)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n)  # pose of stream position i: x = i
    stream_t = np.sort(own_t)
    res = _result(n, np.array([0, 2, 4]), T, stream_t)
    own, _ = in_own_order(res, own_t)
    assert np.allclose(own.timestamps, np.arange(n) / 30.0)
    assert np.array_equal(own.T_wc[:, 0, 3], np.argsort(order))  # own frame r was stream position argsort[r]
    assert np.array_equal(own.keyframes.frame_index, [3, 4, 5])  # stream 0, 2, 4 are own 3, 5, 4 -> sorted
    assert np.array_equal(own.keyframes.source_index, [100, 104, 102])
    assert np.allclose(own.keyframes.T_wc[:, 0, 3], [0, 4, 2])
    assert np.allclose(own.keyframes.timestamps, [3 / 30, 4 / 30, 5 / 30])
    assert np.array_equal(own.is_keyframe, np.isin(np.arange(n), [3, 4, 5]))
    rows = stream_rows(order, n)
    kf_s, T_s = to_stream(own.keyframes, own.T_wc, rows)
    assert np.allclose(T_s, res.T_wc)
    assert np.array_equal(kf_s.frame_index, res.keyframes.frame_index)
    assert np.allclose(kf_s.disps, res.keyframes.disps) and np.allclose(kf_s.T_wc, res.keyframes.T_wc)
    kf_o, T_o = to_own(kf_s, T_s, rows)
    assert np.allclose(T_o, own.T_wc) and np.array_equal(kf_o.frame_index, own.keyframes.frame_index)
    assert np.allclose(kf_o.timestamps, own.keyframes.timestamps)
    # verified pairs (own positions) as stream positions; a partial stream keeps those it has
    assert stream_pairs([[0, 3], [2, 5]], order, n).tolist() == [[1, 0], [5, 2]]
    assert stream_pairs([[0, 3], [2, 5]], order, 3).tolist() == [[1, 0]]


def test_extra_pairs_map_to_keyframes():
    """Frame pairs become pairs of their nearest keyframes; pairs too few keyframes apart are left out."""
    fidx = np.array([0, 3, 6, 9, 12, 15, 18, 21, 24, 27])
    pairs = np.array([[1, 26], [4, 5], [10, 28], [0, 2]])
    assert extra_keyframe_pairs(fidx, pairs, 8) == {(0, 9)}
    assert extra_keyframe_pairs(fidx, pairs, 3) == {(0, 9), (3, 9)}
    assert extra_keyframe_pairs(fidx, None, 3) == set()


def test_reordered_source(tmp_path, handheld):
    """An image folder read in another order: frames in that order, their timestamps increasing (the
    selection's own, sorted), while the source's timestamps, source indices and files keep their own."""
    from stvo.data.image_folder import ImageFolderSource

    for k in range(6):
        cv2.imwrite(str(tmp_path / f"img{k}.png"), handheld.images[k])
    src = ImageFolderSource(tmp_path, intrinsics=[100, 100, 80, 60], fps=10.0)
    order = np.array([2, 0, 5, 1, 4, 3])
    src.reorder(order)
    frames = list(src)
    assert [f.source_index for f in frames] == order.tolist()
    assert np.allclose([f.timestamp for f in frames], np.arange(6) / 10.0)
    assert np.array_equal(frames[0].image, src[0].image) and np.array_equal(frames[0].image, handheld.images[2])
    assert np.allclose(src.timestamps, order / 10.0) and np.array_equal(src.source_indices, order)
    assert np.allclose(src.stream_timestamps, np.arange(6) / 10.0)
    with pytest.raises(ValueError):
        src.reorder([0, 0, 1, 2, 3, 4])


def test_empty_record_is_consistent():
    fo = FrameOrder(np.arange(3), np.array([[0, 1]]), np.array([40]), np.array([0.01]), [[0, 1], [2]], 3)
    assert fo.breaks() == [2] and fo.record(["a", "b", "c"])["names"] == ["a", "b", "c"]
    assert fo.record()["unmatched"] == [2]


def test_shuffled_phone_capture_comes_back_in_order(shared_data):
    """The iPhone capture (64 frames of a hand-held orbit, some of little texture) at the working size
    the run uses, given in a random order: one component, and the chain is the capture's (up to a
    reversal and, the orbit closing on itself, where it is cut)."""
    from stvo.data import open_input
    from stvo.data.preprocess import AUTO_RESIZE
    from stvo_map.commands.args import parse_resize

    src = open_input(shared_data / "captures" / "iphone_box" / "images", intrinsics=[1.0, 1.0, 0.0, 0.0],
                     resize=parse_resize(AUTO_RESIZE))
    images = [f.image for f in src]  # capture order (numeric names)
    n = len(images)
    perm = np.random.default_rng(7).permutation(n)
    fo = order_frames([images[i] for i in perm])
    assert fo.record()["components"] == [n] and fo.breaks() == []
    capture = perm[fo.order]
    steps = np.abs(np.diff(capture))
    assert np.all((steps == 1) | (steps == n - 1)), capture  # neighbours, or across the orbit's closure
    assert (steps == n - 1).sum() <= 1
