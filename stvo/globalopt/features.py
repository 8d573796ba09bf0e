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
            min_confidence: float = 0.0, contrast_threshold: float | None = None,
            disp_scale: tuple[float, float] = (1.0, 1.0)) -> Features:
    """SIFT on one keyframe.

    Args:
        image: (H, W, 3) uint8 BGR or (H, W) grey.
        disp: (h, w) inverse depth (VO units; <= 0: none), at the image's size or another one.
        confidence: (h, w) in [0, 1]; pixels at or below ``min_confidence`` give depth 0.
        max_features: keypoints kept (the strongest).
        contrast_threshold: OpenCV's ``contrastThreshold`` (None: OpenCV's default 0.04).
        disp_scale: ``(sx, sy)`` from the image's pixels to ``disp``'s (an image at another size than
            the depth: ``u_disp = sx (u + 0.5) - 0.5``, cv2.resize's mapping).
    """
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    sift = (cv2.SIFT_create(nfeatures=int(max_features)) if contrast_threshold is None else
            cv2.SIFT_create(nfeatures=int(max_features), contrastThreshold=float(contrast_threshold)))
    kps, desc = sift.detectAndCompute(grey, None)
    if desc is None or len(kps) == 0:
        return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32), np.zeros(0))
    uv = np.array([k.pt for k in kps], np.float64)
    desc = desc.astype(np.float32)
    desc /= np.maximum(desc.sum(1, keepdims=True), 1e-12)  # RootSIFT: L1, sqrt -> unit L2
    desc = np.sqrt(desc)
    H, W = disp.shape
    sx, sy = disp_scale
    xi = np.clip(np.rint(sx * (uv[:, 0] + 0.5) - 0.5).astype(np.int64), 0, W - 1)
    yi = np.clip(np.rint(sy * (uv[:, 1] + 0.5) - 0.5).astype(np.int64), 0, H - 1)
    d = disp[yi, xi].astype(np.float64)
    ok = (d > 0) & (confidence[yi, xi] > min_confidence) & np.isfinite(d)
    depth = np.where(ok, 1.0 / np.where(ok, d, 1.0), 0.0)
    return Features(uv, np.ascontiguousarray(desc), depth)


def _best_two(sim: np.ndarray, ratio: float):
    """Per row of the similarity matrix ``sim`` (Ma, Mb): the most similar column and Lowe's ratio
    test on the distances (unit descriptors: ``|x - y|^2 = 2 - 2 x.y``). ``sim`` is changed and
    restored in place (the best entry masked to find the second)."""
    nn = np.argmax(sim, axis=1)
    rows = np.arange(sim.shape[0])
    s1 = sim[rows, nn].copy()
    sim[rows, nn] = -np.inf
    s2 = np.max(sim, axis=1)
    sim[rows, nn] = s1
    d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
    d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
    return nn, d1 < ratio * d2


def parallel_map(fn, items: list) -> list:
    """``[fn(x) for x in items]`` on OpenCV's thread count (``cv2.getNumThreads()``, which a batch task
    sets to its CPUs) of threads: decoding, resizing and SIFT release the GIL."""
    n = min(max(1, cv2.getNumThreads()), len(items))
    if n <= 1:
        return [fn(x) for x in items]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(n) as pool:
        return list(pool.map(fn, items))


def match(a: Features, b: Features, ratio: float) -> np.ndarray:
    """Mutual nearest neighbours passing Lowe's ratio test both ways: ``(P, 2)`` int indices ``(ia, ib)``.

    One similarity matrix serves both directions (the columns' pass on its transposed copy, so that
    both passes run along contiguous rows); the two best of each row are found by two maxima (the
    first masked), linear passes over the matrix."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    sim = a.desc @ b.desc.T  # (Ma, Mb) float32 cosine similarities
    ab, ok_ab = _best_two(sim, ratio)
    ba, ok_ba = _best_two(np.ascontiguousarray(sim.T), ratio)
    ia = np.nonzero(ok_ab)[0]
    ib = ab[ia]
    keep = ok_ba[ib] & (ba[ib] == ia)
    return np.stack([ia[keep], ib[keep]], 1).astype(np.int64)
