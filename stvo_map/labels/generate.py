"""Depth labels of a posed sequence by the project's multi-view stereo, kept where multi-view consistent.

:func:`label_depths`: the frames (every ``stride``-th one) become a :class:`stvo.vo.keyframe_set.KeyframeSet`
with the given poses and a sparse prior depth from triangulated corner tracks (:mod:`.prior`: the
MVS's depth range, ground plane and view selection); :func:`stvo_map.mvs.refine_keyframe_depths`
sweeps each frame against its selected neighbours, and the geometric consistency filter
(:func:`stvo_map.mvs.consistency.consistent_views`), the edge-aware filter and the flying-pixel
removal leave confidence 0 where the views disagree. With the fill off (:data:`LABEL_FILL`), a
pixel without confidence has depth 0: no label. Nothing of the prior becomes a label.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from stvo.errors import InputError
from stvo.train.scenes import block_inverse_depth
from stvo.vo.keyframe_set import KeyframeSet
from stvo_map.labels.prior import dense_prior, sparse_prior
from stvo_map.mvs.config import MVSConfig
from stvo_map.mvs.pipeline import refine_keyframe_depths

# Labels are what the geometry confirms, nothing interpolated: the MVS fill (planes through
# confident pixels, then the prior) is off.
LABEL_FILL = False
# Source views that must confirm a label pixel (geometric consistency, stvo_map.mvs.consistency):
# COLMAP's filter_min_num_consistent = 2. A label is a training target, so a pixel one view
# happens to agree with is not enough (the MVS stage's 1 is for fusion, which checks again).
LABEL_GEO_MIN_VIEWS = 2
# Fewest frames a label sequence needs: one reference and the source views of the consistency test.
MIN_LABEL_FRAMES = LABEL_GEO_MIN_VIEWS + 1


def label_mvs_config(progress: bool = True) -> MVSConfig:
    """The MVS settings of labels: the stage's defaults, fill off, two confirming views."""
    return MVSConfig(fill=LABEL_FILL, geo_min_views=LABEL_GEO_MIN_VIEWS, progress=progress)


@dataclass
class LabelResult:
    """Label depth of the labelled frames.

    Attributes:
        index: ``(M,)`` positions of the labelled frames in the input arrays.
        depth: ``(M, H, W)`` float32, 0 = no label.
        kept: ``(M,)`` fraction of pixels with a label.
        views: per labelled frame, the source views used (positions in the input arrays).
        prior: the sparse prior's summary (:func:`stvo_map.labels.prior.sparse_prior`).
        seconds: ``{"prior": s, "mvs": s}`` wall time.
        mvs: the MVS settings (as a dict).
    """

    index: np.ndarray
    depth: np.ndarray
    kept: np.ndarray
    views: list
    prior: dict
    seconds: dict
    mvs: dict = field(default_factory=dict)


def label_depths(images: np.ndarray, T_wc: np.ndarray, intrinsics: np.ndarray, stride: int = 1,
                 mvs: MVSConfig | None = None) -> LabelResult:
    """Consistent MVS depth of every ``stride``-th frame (module docstring).

    Args:
        images: ``(N, H, W, 3)`` uint8 BGR at the label resolution.
        T_wc: ``(N, 4, 4)`` camera-to-world poses (their units are the labels' units).
        intrinsics: ``(4,)`` fx fy cx cy at ``(H, W)``.
        stride: label frames ``0, stride, 2 stride, ...``; their source views are chosen among them.
        mvs: MVS settings (default :func:`label_mvs_config`).
    Returns:
        :class:`LabelResult`.
    """
    cfg = mvs or label_mvs_config()
    N, H, W = images.shape[:3]
    if stride < 1:
        raise InputError(f"labels: stride must be >= 1, got {stride}")
    if T_wc.shape != (N, 4, 4) or not np.isfinite(T_wc).all():
        raise InputError(f"labels: {N} images need {N} finite 4x4 poses, got an array of shape {T_wc.shape}")
    t0 = time.perf_counter()
    prior, prior_info = sparse_prior(images, T_wc, intrinsics)
    t_prior = time.perf_counter() - t0
    index = np.arange(0, N, stride, dtype=np.int64)
    if len(index) < MIN_LABEL_FRAMES:
        raise InputError(f"labels: {len(index)} frames to label (stride {stride}), need at least {MIN_LABEL_FRAMES}")
    p = dense_prior(prior[index])
    ok = p > 0
    kfs = KeyframeSet(timestamps=index.astype(np.float64), frame_index=index, T_wc=T_wc[index],
                      intrinsics=np.repeat(np.asarray(intrinsics, np.float64).reshape(1, 4), len(index), 0),
                      disps=block_inverse_depth(p).numpy(), disps_up=np.where(ok, 1.0 / np.where(ok, p, 1.0), 0.0),
                      confidence=ok.astype(np.float32), images=images[index], source_index=index)
    t1 = time.perf_counter()
    kd = refine_keyframe_depths(kfs, cfg)
    depth = np.where((kd.confidence > 0) & (np.asarray(kd.method) == "mvs")[:, None, None], kd.depth, 0.0)
    depth = depth.astype(np.float32)
    return LabelResult(index=index, depth=depth, kept=(depth > 0).mean(axis=(1, 2)),
                       views=[index[np.asarray(v, np.int64)] for v in kd.views], prior=prior_info,
                       seconds={"prior": round(t_prior, 2), "mvs": round(time.perf_counter() - t1, 2)},
                       mvs={k: v for k, v in asdict(cfg).items() if k not in ("device", "progress")})
