"""The keyframe set: what the VO hands to mapping (``keyframes.npz``).

Keys of ``keyframes.npz`` (K keyframes, working resolution H x W, 1/8 resolution h x w):

===============  ====================  ===========================================================
key              shape / dtype         meaning
===============  ====================  ===========================================================
``timestamps``   (K,) float64          timestamp of each keyframe (seconds or frame time)
``frame_index``  (K,) int64            index of the keyframe in the tracked stream (after stride)
``source_index`` (K,) int64            raw frame number in the input (before start / stride):
                                       use it to look up dataset ground truth or file names
``T_wc``         (K, 4, 4) float64     camera-to-world pose (OpenCV camera axes)
``intrinsics``   (K, 4) float64        ``fx fy cx cy`` at the working resolution H x W
``disps``        (K, h, w) float32     BA inverse depth at 1/8 resolution
``disps_up``     (K, H, W) float32     inverse depth upsampled to the working resolution
``confidence``   (K, H, W) float32     per-pixel confidence in [0, 1] (0 = unreliable)
``images``       (K, H, W, 3) uint8    BGR keyframe images at the working resolution
===============  ====================  ===========================================================

Depth units are the VO's (monocular: arbitrary global scale); ``depth = 1 / disps_up`` where
``disps_up > 0``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, fields

OPTIONAL_KEYS = ("source_index",)  # keys older keyframe files may lack (filled from frame_index)

import numpy as np

from stvo.errors import InputError
from stvo.utils.atomic import atomic_path


@dataclass
class KeyframeSet:
    """Keyframes with poses, inverse depths, images and intrinsics (see the module docstring)."""

    timestamps: np.ndarray  # (K,) float64
    frame_index: np.ndarray  # (K,) int64
    T_wc: np.ndarray  # (K, 4, 4) float64 camera-to-world
    intrinsics: np.ndarray  # (K, 4) float64 fx fy cx cy at working resolution
    disps: np.ndarray  # (K, h, w) float32 inverse depth at 1/8 resolution
    disps_up: np.ndarray  # (K, H, W) float32 inverse depth at working resolution
    confidence: np.ndarray  # (K, H, W) float32 in [0, 1]
    images: np.ndarray  # (K, H, W, 3) uint8 BGR
    source_index: np.ndarray | None = None  # (K,) int64 raw input frame number; default frame_index

    def __post_init__(self) -> None:
        if self.source_index is None:
            self.source_index = np.array(self.frame_index, dtype=np.int64, copy=True)
        self.source_index = np.asarray(self.source_index, dtype=np.int64)
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64)
        self.frame_index = np.asarray(self.frame_index, dtype=np.int64)
        self.T_wc = np.asarray(self.T_wc, dtype=np.float64)
        self.intrinsics = np.asarray(self.intrinsics, dtype=np.float64)
        self.disps = np.asarray(self.disps, dtype=np.float32)
        self.disps_up = np.asarray(self.disps_up, dtype=np.float32)
        self.confidence = np.asarray(self.confidence, dtype=np.float32)
        self.images = np.asarray(self.images, dtype=np.uint8)
        self.validate()

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """``(H, W)`` of the working resolution."""
        return int(self.disps_up.shape[1]), int(self.disps_up.shape[2])

    def select(self, index) -> "KeyframeSet":
        """A new set with the keyframes ``index`` (slice, int array or boolean mask), every per-keyframe
        field subset alike."""
        return KeyframeSet(**{f.name: np.asarray(getattr(self, f.name))[index] for f in fields(self)})

    def validate(self) -> None:
        """Check shapes against each other; raises :class:`InputError` naming the bad key."""
        K = self.timestamps.shape[0]
        if K == 0:
            raise InputError("the keyframe set is empty")
        H, W = self.disps_up.shape[1:3] if self.disps_up.ndim == 3 else (None, None)
        expect = {
            "frame_index": (K,),
            "source_index": (K,),
            "T_wc": (K, 4, 4),
            "intrinsics": (K, 4),
            "disps_up": (K, H, W),
            "confidence": (K, H, W),
            "images": (K, H, W, 3),
        }
        for name, shape in expect.items():
            got = getattr(self, name).shape
            if got != shape:
                raise InputError(f"keyframe set: '{name}' has shape {got}, expected {shape}")
        if self.disps.ndim != 3 or self.disps.shape[0] != K:
            raise InputError(f"keyframe set: 'disps' has shape {self.disps.shape}, expected ({K}, h, w)")

    def save(self, path: str | os.PathLike) -> None:
        """Write ``keyframes.npz`` atomically (compressed)."""
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez_compressed(tmp, **{f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def load(cls, path: str | os.PathLike) -> "KeyframeSet":
        """Read ``keyframes.npz``; raises :class:`InputError` for a missing or incomplete file."""
        if not os.path.isfile(path):
            raise InputError(f"keyframe file not found: {path}")
        try:
            with np.load(path) as z:
                missing = [f.name for f in fields(cls) if f.name not in z.files and f.name not in OPTIONAL_KEYS]
                if missing:
                    raise InputError(f"{path}: not a keyframe set, missing keys {missing}")
                return cls(**{f.name: z[f.name] for f in fields(cls) if f.name in z.files})
        except (OSError, ValueError) as e:
            raise InputError(f"{path}: cannot read keyframe set ({e})") from None
