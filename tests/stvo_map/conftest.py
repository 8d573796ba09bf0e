"""Keyframe sets built from ground truth (synthetic scene, TartanAir P000) for the mapping tests."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from stvo.vo.keyframe_set import KeyframeSet

# synthetic scene: 40 frames at 120x160, every 2nd frame a keyframe (20 keyframes)
SYNTH_FRAMES, SYNTH_H, SYNTH_W, SYNTH_STRIDE = 40, 120, 160, 2
# TartanAir P000: frames 0, 4, ..., 36 (10 keyframes; later frames turn fast and overlap little)
TARTAN_KEYFRAMES = np.arange(0, 40, 4)
# TartanAir's pinhole camera (fx = fy = 320, cx = 320, cy = 240 at 640x480), halved for 320x240
TARTAN_INTRINSICS = np.array([160.0, 160.0, 160.0, 120.0])


def keyframes_from_depth(images, depths, T_wc, intrinsics, timestamps, frame_index) -> KeyframeSet:
    """A KeyframeSet whose inverse depths are the ground-truth depths (0 = no depth)."""
    depths = np.asarray(depths, np.float32)
    disps = np.where(depths > 0, 1.0 / np.maximum(depths, 1e-6), 0.0).astype(np.float32)
    K = len(depths)
    return KeyframeSet(
        timestamps=timestamps,
        frame_index=frame_index,
        T_wc=T_wc,
        intrinsics=np.broadcast_to(np.asarray(intrinsics, np.float64), (K, 4)).copy(),
        disps=disps[:, ::8, ::8],
        disps_up=disps,
        confidence=np.ones_like(disps),
        images=images,
    )


@pytest.fixture(scope="session")
def kf_from_depth():
    """:func:`keyframes_from_depth` for tests that build their own keyframe sets."""
    return keyframes_from_depth


@dataclass
class SynthScene:
    seq: object  # SyntheticSequence
    kfs: KeyframeSet
    depths: np.ndarray  # (K, H, W) GT depth of the keyframes


@pytest.fixture(scope="session")
def synth_scene() -> SynthScene:
    from stvo.data.synthetic import SynthConfig, render_sequence

    cfg = SynthConfig(frames=SYNTH_FRAMES, height=SYNTH_H, width=SYNTH_W, seed=0, noise_sigma=0.0, exposure_variation=0.0)
    seq = render_sequence(cfg)
    idx = np.arange(0, SYNTH_FRAMES, SYNTH_STRIDE)
    kfs = keyframes_from_depth(seq.images[idx], seq.depths[idx], seq.T_wc[idx], seq.intrinsics, seq.timestamps[idx], idx)
    return SynthScene(seq, kfs, seq.depths[idx])


@dataclass
class TartanScene:
    kfs: KeyframeSet
    all_depths: np.ndarray  # (N, H, W) GT depth of frames 0..39 (every 2nd), for the reference cloud
    all_T_wc: np.ndarray
    intrinsics: np.ndarray  # (4,) fx fy cx cy


@pytest.fixture(scope="session")
def tartan_scene(shared_data) -> TartanScene:
    from stvo.data.tartanair import read_tartanair_poses

    root = shared_data / "tartanair" / "P000_320x240"
    T_wc = read_tartanair_poses(root / "pose_left.txt")  # NED -> OpenCV camera axes

    def depth(i):
        return np.load(root / "depth_left" / f"{i:06d}_left_depth.npy")

    idx = TARTAN_KEYFRAMES
    images = np.stack([cv2.imread(str(root / "image_left" / f"{i:06d}_left.png")) for i in idx])
    depths = np.stack([depth(i) for i in idx])
    kfs = keyframes_from_depth(images, depths, T_wc[idx], TARTAN_INTRINSICS, idx / 10.0, idx)
    ref_idx = np.arange(0, 40, 2)
    return TartanScene(kfs, np.stack([depth(i) for i in ref_idx]), T_wc[ref_idx], TARTAN_INTRINSICS)
