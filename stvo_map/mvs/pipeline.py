"""Keyframe depth by multi-view stereo, between the VO and fusion.

For every keyframe (:func:`refine_keyframe_depths`):

1. source views: ``num_views`` keyframes by baseline, scale and overlap, chosen greedily so that
   every point is seen well by two of them (:mod:`.views`);
2. plane sweep with ZNCC, best-half view selection, guided-filter aggregation, sub-plane
   refinement and a photometric confidence (:mod:`.sweep`), over the BA depth's range, coarse to
   fine (planes at half resolution, a narrow band at full resolution); fronto-parallel planes,
   and planes along the ground (perpendicular to the gravity of an upright capture, else parallel
   to the BA depth's dominant slanted plane: :mod:`.planes`), each pixel keeping the direction
   that matches best;

then, once every keyframe has its sweep depth:

3. geometric consistency across the source views (:mod:`.consistency`): pixels confirmed by fewer
   than ``geo_min_views`` views get confidence 0;
4. edge-aware filter (:mod:`.filters`): a range-gated smoothing of inverse depth within surfaces
   and removal (confidence 0) of flying pixels at depth discontinuities;
5. the pixels left without evidence are filled (:mod:`.prior`): the plane (affine inverse depth)
   through the confident pixels of the smallest window around them that determines one (low
   confidence, falling with the window size), else the BA depth as prior (confidence 0); flying
   pixels of the filled map get confidence 0 too.

Keyframes without a usable source view (a one-keyframe run, no overlap) keep the BA depth, with a
warning in :attr:`KeyframeDepths.warnings`. The keyframe set itself is not modified;
:func:`apply_depths` gives a copy whose ``disps_up`` / ``confidence`` are the refined ones.

Example:
    >>> kd = refine_keyframe_depths(KeyframeSet.load("run/keyframes.npz"), MVSConfig())
    >>> kd.depth.shape, kd.confidence.mean()
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from tqdm import tqdm

from stvo.errors import InputError
from stvo.utils.atomic import atomic_path
from stvo.utils.device import pick_device
from stvo.utils.interrupt import units
from stvo.vo.keyframe_set import KeyframeSet
from stvo.geom.pinhole import invert_poses
from stvo_map.mvs.config import DEPTH_PERCENTILE_LO, FAMILY_PLANE_FRACTION, MVSConfig
from stvo_map.mvs.consistency import consistent_views
from stvo_map.mvs.filters import edge_aware_smooth, flying_pixels
from stvo_map.mvs.planes import gravity_from_cameras, ground_family, plane_family
from stvo_map.mvs.prior import fill_depth
from stvo_map.mvs.sweep import depth_range, plane_sweep, to_grey
from stvo_map.mvs.uncertainty import inverse_depth_sigma
from stvo_map.mvs.views import select_views, select_views_coverage, view_score_matrix

DEPTH_METHODS = ("mvs", "ba")
# Fewest valid BA depths a keyframe needs for a sweep range (a handful of 1/8-resolution cells).
MIN_PRIOR_PIXELS = 64


@dataclass
class KeyframeDepths:
    """Refined keyframe depth (what ``fuse --depth`` fuses; saved as ``depths.npz``).

    Attributes:
        depth: (K, H, W) float32 z-depth, 0 = none (the VO's units).
        confidence: (K, H, W) float32 in [0, 1], 0 = no image evidence (prior-filled or rejected).
        inv_sigma: (K, H, W) float32 standard deviation of the inverse depth that the source views
            give each pixel (:mod:`.uncertainty`; inf: no parallax), 0 = not known (BA depth).
        method: (K,) str per keyframe, ``"mvs"`` or ``"ba"`` (fallback).
        views: per keyframe, the source keyframes used (indices into the set).
        source_index: (K,) raw input frame numbers of the keyframes.
        seconds: wall time of the whole stage; seconds_per_keyframe: of the sweeps.
        warnings: messages about keyframes that fell back to BA depth.
        slanted_keyframes: keyframes swept along a second plane family as well (the ground, or the
            BA depth's dominant slanted plane: :mod:`.planes`).
    """

    depth: np.ndarray
    confidence: np.ndarray
    method: np.ndarray
    inv_sigma: np.ndarray | None = None
    views: list = field(default_factory=list)
    source_index: np.ndarray | None = None
    seconds: float = 0.0
    seconds_per_keyframe: float = 0.0
    warnings: list = field(default_factory=list)
    slanted_keyframes: int = 0

    def save(self, path: str | os.PathLike) -> None:
        """Write ``depths.npz`` atomically: depth, confidence, inv_sigma (when known), method,
        source_index, views ((K, V) int64 padded with -1)."""
        V = max((len(v) for v in self.views), default=0)
        views = -np.ones((len(self.depth), V), np.int64)
        for i, v in enumerate(self.views):
            views[i, :len(v)] = v
        extra = {} if self.inv_sigma is None else {"inv_sigma": self.inv_sigma.astype(np.float32)}
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez_compressed(tmp, depth=self.depth.astype(np.float32), confidence=self.confidence.astype(np.float32),
                                method=np.asarray(self.method).astype("U3"), views=views,
                                source_index=np.asarray(self.source_index, np.int64), **extra)


def ba_depths(kfs: KeyframeSet) -> tuple[np.ndarray, np.ndarray]:
    """The VO's depth ``1 / disps_up`` (0 where invalid) and its confidence, (K, H, W) float32."""
    disps = kfs.disps_up.astype(np.float64)
    ok = np.isfinite(disps) & (disps > 0) & (kfs.confidence > 0)
    depth = np.where(ok, 1.0 / np.where(ok, disps, 1.0), 0.0).astype(np.float32)
    return depth, np.where(ok, kfs.confidence, 0.0).astype(np.float32)


def ba_keyframe_depths(kfs: KeyframeSet) -> KeyframeDepths:
    """The BA depth as a :class:`KeyframeDepths` (``fuse --depth ba``)."""
    depth, conf = ba_depths(kfs)
    return KeyframeDepths(depth, conf, np.array(["ba"] * len(kfs), dtype="U3"),
                          views=[np.zeros(0, np.int64)] * len(kfs), source_index=kfs.source_index.copy())


def apply_depths(kfs: KeyframeSet, kd: KeyframeDepths) -> KeyframeSet:
    """A copy of ``kfs`` whose ``disps_up`` and ``confidence`` are ``1 / kd.depth`` and
    ``kd.confidence`` (0 where there is no depth); poses, images, ``disps`` unchanged."""
    ok = kd.depth > 0
    disps = np.where(ok, 1.0 / np.where(ok, kd.depth, 1.0), 0.0).astype(np.float32)
    return replace(kfs, disps_up=disps, confidence=np.where(ok, kd.confidence, 0.0).astype(np.float32))


def _with_planes(depth: np.ndarray, valid: np.ndarray, families: list, intrinsics: np.ndarray) -> np.ndarray:
    """The depth the view selection scores: the BA depth, but on the rays that meet a keyframe's
    ground (its family's centre plane) nearer than the BA depth or where it has none, the ground's
    depth (the ground occludes what lies beyond it; the BA depth misses or overshoots the near road
    of driving sequences). (K, H, W), 0 = none."""
    out = np.where(valid, depth, 0.0)
    H, W = depth.shape[1:]
    for i, fam in enumerate(families):
        if fam is None:
            continue
        g = fam.depth(intrinsics[i], H, W)
        use = (g > 0) & (~valid[i] | (g < depth[i]))
        out[i] = np.where(use, g, out[i])
    return out


def refine_keyframe_depths(kfs: KeyframeSet, config: MVSConfig | None = None) -> KeyframeDepths:
    """Multi-view stereo depth and confidence for every keyframe (see the module docstring).

    Args:
        kfs: keyframes (poses, images, intrinsics, BA inverse depth as range and prior).
        config: :class:`MVSConfig`.

    Returns:
        :class:`KeyframeDepths`; keyframes without a usable source view keep the BA depth.

    Raises:
        InputError: bad settings.
    """
    cfg = config or MVSConfig()
    if cfg.num_views < 1 or cfg.num_planes < 3 or cfg.plane_chunk < 1 or cfg.ncc_radius < 1:
        raise InputError(f"MVS settings: num_views >= 1, num_planes >= 3, plane_chunk >= 1 and ncc_radius >= 1 needed, "
                         f"got {cfg.num_views}, {cfg.num_planes}, {cfg.plane_chunk}, {cfg.ncc_radius}")
    t_start = time.perf_counter()
    dev = pick_device(cfg.device)
    K = len(kfs)
    H, W = kfs.image_size
    ba_depth, ba_conf = ba_depths(kfs)
    ba_valid = ba_depth > 0
    out = ba_keyframe_depths(kfs)
    warnings: list[str] = []
    if K < 2:
        out.warnings = ["multi-view stereo needs at least 2 keyframes, the run has 1: using the BA depth"]
        out.seconds = time.perf_counter() - t_start
        return out

    # depth range and second sweep direction of every keyframe (None: too little BA depth)
    ranges: list = [None] * K
    families: list = [None] * K
    down_w = gravity_from_cameras(kfs.T_wc) if cfg.slanted_sweep else None  # world "down", upright capture
    for i in range(K):
        if ba_valid[i].sum() < MIN_PRIOR_PIXELS:
            continue
        d_min, d_max = ranges[i] = depth_range(ba_depth[i], ba_valid[i], DEPTH_PERCENTILE_LO, cfg.near_margin,
                                               cfg.depth_margin)
        if cfg.slanted_sweep:  # planes along the ground, else along the BA depth's dominant slanted plane
            inv_step = (1.0 / d_min - 1.0 / d_max) / (cfg.num_planes - 1)
            n_fam = max(3, int(round(cfg.num_planes * FAMILY_PLANE_FRACTION)))
            if down_w is not None:
                families[i] = ground_family(kfs.T_wc[i, :3, :3].T @ down_w, ba_depth[i], ba_valid[i],
                                            kfs.intrinsics[i], inv_step, n_fam)
            else:
                families[i] = plane_family(ba_depth[i], ba_valid[i], kfs.intrinsics[i], inv_step, n_fam)

    if cfg.view_coverage:
        score_depth = _with_planes(ba_depth, ba_valid, families, kfs.intrinsics) if cfg.view_ground else ba_depth
        views = select_views_coverage(score_depth, score_depth > 0, kfs.T_wc, kfs.intrinsics, cfg.num_views)
    else:
        score, overlap = view_score_matrix(ba_depth, ba_valid, kfs.T_wc, kfs.intrinsics)
        views = select_views(score, overlap, cfg.num_views)
    T_cw = invert_poses(kfs.T_wc)
    grey = to_grey(kfs.images, dev)  # (K, H, W)

    sweep_depth = torch.zeros((K, H, W), device=dev)
    sweep_conf = torch.zeros((K, H, W), device=dev)
    done = np.zeros(K, bool)
    n_slanted = 0
    t_sweep = time.perf_counter()
    # a stop (Ctrl-C, stvo.utils.interrupt) ends the sweep at the next keyframe: the keyframes not
    # swept keep their BA depth, as those without a source view do
    for i in units(tqdm(range(K), desc="MVS depth", unit="kf", disable=not cfg.progress, leave=False), "keyframe"):
        if len(views[i]) == 0:
            warnings.append(f"keyframe {i} (frame {int(kfs.source_index[i])}): no other keyframe overlaps it, "
                            "keeping its BA depth")
            continue
        if ranges[i] is None:
            warnings.append(f"keyframe {i} (frame {int(kfs.source_index[i])}): no BA depth to take a depth range "
                            "from, keeping its BA depth")
            continue
        d_min, d_max = ranges[i]
        family = families[i]
        T_src_ref = T_cw[views[i]] @ kfs.T_wc[i]
        res = plane_sweep(grey[i], grey[views[i]], kfs.intrinsics[i], kfs.intrinsics[views[i]], T_src_ref,
                          d_min, d_max, cfg, family)
        n_slanted += family is not None
        sweep_depth[i] = res.depth
        sweep_conf[i] = res.confidence
        done[i] = True
    n_done = int(done.sum())
    sec_per_kf = (time.perf_counter() - t_sweep) / max(n_done, 1)

    depth_np = out.depth.copy()
    conf_np = out.confidence.copy()
    sigma_np = np.zeros_like(depth_np)
    method = out.method.copy()
    valid = sweep_conf > 0
    for i in np.flatnonzero(done):
        v = views[i]
        v_done = v[done[v]]
        d = sweep_depth[i]
        conf = sweep_conf[i]
        if len(v_done):
            n_ok = consistent_views(d, valid[i], sweep_depth[v_done], valid[v_done], kfs.intrinsics[i],
                                    kfs.intrinsics[v_done], T_cw[v_done] @ kfs.T_wc[i], cfg.geo_max_reproj_px,
                                    cfg.geo_max_rel_depth)
            need = max(1, min(cfg.geo_min_views, len(v_done)))
            conf = torch.where(n_ok >= need, conf, torch.zeros_like(conf))
        else:  # its sources all fell back: nothing to cross-check against
            conf = torch.zeros_like(conf)
        inv = 1.0 / d.clamp_min(1e-12)
        inv = edge_aware_smooth(inv, conf, cfg.edge_rel_tol)
        conf = torch.where(flying_pixels(inv, conf > 0, cfg.flying_rel_tol), torch.zeros_like(conf), conf)
        d = torch.where(conf > 0, 1.0 / inv.clamp_min(1e-12), torch.zeros_like(inv))
        if cfg.fill:
            d, conf = fill_depth(d, conf, torch.as_tensor(ba_depth[i], device=dev))
            has = d > 0
            fly = flying_pixels(1.0 / d.clamp_min(1e-12), has, cfg.flying_rel_tol)
            conf = torch.where(fly, torch.zeros_like(conf), conf)
        depth_np[i] = d.cpu().numpy()
        conf_np[i] = conf.cpu().numpy()
        sigma_np[i] = inverse_depth_sigma(d, kfs.intrinsics[i], kfs.intrinsics[v], T_cw[v] @ kfs.T_wc[i]).cpu().numpy()
        method[i] = "mvs"
    if n_done == 0:
        warnings.append("no keyframe could be matched with another (no overlap): using the BA depth everywhere")
    return KeyframeDepths(depth_np, conf_np, method, sigma_np, views, kfs.source_index.copy(),
                          seconds=time.perf_counter() - t_start, seconds_per_keyframe=sec_per_kf, warnings=warnings,
                          slanted_keyframes=n_slanted)


def keyframe_depths_for(kfs: KeyframeSet, method: str, config: MVSConfig | None = None) -> KeyframeDepths:
    """``method`` ``"mvs"`` (:func:`refine_keyframe_depths`) or ``"ba"`` (the VO's depth)."""
    if method == "mvs":
        return refine_keyframe_depths(kfs, config)
    if method == "ba":
        return ba_keyframe_depths(kfs)
    raise InputError(f"unknown depth method {method!r}; choose from {', '.join(DEPTH_METHODS)}")
