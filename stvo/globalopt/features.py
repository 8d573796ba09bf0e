"""Local features of the keyframes: SIFT keypoints (OpenCV) with RootSIFT descriptors, mutual
ratio-test matching, and each keypoint's 3D point from the VO's keyframe depth.

RootSIFT (Arandjelovic & Zisserman, CVPR 2012): each SIFT descriptor L1-normalised and
square-rooted, so that the Euclidean distance compares them as the Hellinger kernel does; it
improves both matching and the VLAD retrieval built on the same descriptors.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Features:
    """One keyframe's features.

    Attributes:
        uv: (M, 2) float64 keypoint positions (OpenCV pixel centres, working resolution).
        desc: (M, 128) float32 RootSIFT descriptors (unit L2 norm).
        depth: (M,) float64 VO depth at each keypoint (0 where the keyframe has none).
    """

    uv: np.ndarray
    desc: np.ndarray
    depth: np.ndarray

    def __len__(self) -> int:
        return len(self.uv)


def extract(image: np.ndarray, disp: np.ndarray, confidence: np.ndarray, max_features: int,
            min_confidence: float = 0.0) -> Features:
    """SIFT on one keyframe.

    Args:
        image: (H, W, 3) uint8 BGR.
        disp: (H, W) inverse depth (VO units; <= 0: none).
        confidence: (H, W) in [0, 1]; pixels at or below ``min_confidence`` give depth 0.
        max_features: keypoints kept (the strongest).
    """
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    sift = cv2.SIFT_create(nfeatures=int(max_features))
    kps, desc = sift.detectAndCompute(grey, None)
    if desc is None or len(kps) == 0:
        return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32), np.zeros(0))
    uv = np.array([k.pt for k in kps], np.float64)
    desc = desc.astype(np.float32)
    desc /= np.maximum(desc.sum(1, keepdims=True), 1e-12)  # RootSIFT: L1, sqrt -> unit L2
    desc = np.sqrt(desc)
    H, W = disp.shape
    xi = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, W - 1)
    yi = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, H - 1)
    d = disp[yi, xi].astype(np.float64)
    ok = (d > 0) & (confidence[yi, xi] > min_confidence) & np.isfinite(d)
    depth = np.where(ok, 1.0 / np.where(ok, d, 1.0), 0.0)
    return Features(uv, np.ascontiguousarray(desc), depth)


def match(a: Features, b: Features, ratio: float) -> np.ndarray:
    """Mutual nearest neighbours passing Lowe's ratio test both ways: ``(P, 2)`` int indices ``(ia, ib)``.

    One distance matrix serves both directions (unit descriptors: ``|x - y|^2 = 2 - 2 x.y``)."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    d2 = np.maximum(2.0 - 2.0 * (a.desc @ b.desc.T), 0.0)  # (Ma, Mb) squared distances

    def best_two(d):  # per row: nearest index and the ratio test on distances (not squared)
        two = np.argpartition(d, 1, axis=1)[:, :2]
        d_two = np.take_along_axis(d, two, 1)
        first = np.argmin(d_two, 1)
        nn = np.take_along_axis(two, first[:, None], 1)[:, 0]
        d1, d2nd = np.sort(d_two, 1).T
        return nn, np.sqrt(d1) < ratio * np.sqrt(d2nd)

    ab, ok_ab = best_two(d2)
    ba, ok_ba = best_two(d2.T)
    ia = np.nonzero(ok_ab)[0]
    ib = ab[ia]
    keep = ok_ba[ib] & (ba[ib] == ia)
    return np.stack([ia[keep], ib[keep]], 1).astype(np.int64)

