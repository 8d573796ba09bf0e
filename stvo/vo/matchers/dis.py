"""The ``dis`` matcher: classical dense correspondences, no learned weights.

Per edge ``(i, j)`` OpenCV's DIS optical flow (Kroeger et al., ECCV 2016) is computed ONCE at the
working resolution, forward ``i -> j`` and backward ``j -> i`` (each unordered pair once). A
per-pixel reliability combines

* forward-backward consistency (Sundaram et al. 2010): ``exp(-|f + b(x + f)|^2 / (a1 (|f|^2 + |b|^2) + a2))``,
* brightness constancy: ``exp(-|I_i(x) - I_j(x + f)| / sigma)``,
* the flow staying inside frame ``j``;

flow and reliability are pooled to the 1/8 grid (reliability-weighted mean of the flow over a
9x9 window centred on working pixel ``8u``), and each flow component is weighted by the image
texture along its axis (aperture problem). These fixed targets and base weights enter the same
frame graph and dense BA as the network's; at every update the weights are re-weighted with a
robust kernel (Huber / Cauchy IRLS) on the current BA residual ``target - reprojection``, so
outliers (moving objects, occlusions, DIS failures) fade as the geometry converges.

The matcher keeps no slot-indexed state (the keyframe window owns that). Its memory is keyed by
input frame indices: the motion filter's tracked flow, the tracked keyframe-to-keyframe flows
(pinned when a frame becomes a keyframe, the most recent ``_PINNED_SIZE``) and a small LRU of
computed flows, so a pair's flow is computed once and the tracked flows initialise the edges.
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from stvo.geom.projective import FEATURE_DOWNSAMPLE, coords_grid
from stvo.vo.config import DISConfig
from stvo.vo.matchers.base import (EdgeState, FrameData, FrontendSchedule, Matcher, MatchStep, pool8,
                                   upsample_bilinear8)
from stvo.vo.matchers.dis_motion import DIS_PRESETS, grid_motion

# Pooled reliability (mean over the 9x9 window) is divided by at least this before being used
# as a normaliser, so cells with no reliable pixel give flow 0 and weight 0 (not 0/0).
_EPS = 1e-6
# Flows kept for reuse within and across edge constructions (least recently used dropped).
_CACHE_SIZE = 16
# Cauchy 95 %-efficiency constant (Holland & Welsch 1977) and the median of a 2D standard normal's
# norm (Rayleigh: sqrt(2 ln 2)); c = CAUCHY_EFFICIENCY * median(|r|) / RAYLEIGH_MEDIAN.
CAUCHY_EFFICIENCY = 2.385
RAYLEIGH_MEDIAN = 1.1774
# Tracked keyframe-to-keyframe flows (from the motion filter) kept for the edges (t-1 -> t);
# enough for the largest DROID warmup (EuRoC: 15) plus slack.
_PINNED_SIZE = 24
# Motion-only updates aligning a new keyframe before its edges are built: as many as the
# trajectory filler's motion-only refinement (DROID PoseTrajectoryFiller: 6).
PREALIGN_ITERS = 6


def robust_weight(r: torch.Tensor, kind: str, scale: float) -> torch.Tensor:
    """IRLS weight ``psi(r) / r`` of a residual norm ``r >= 0``.

    Huber: ``min(1, c / r)``; Cauchy: ``1 / (1 + (r / c)^2)``; ``none``: 1.
    """
    if kind == "huber":
        return torch.clamp(scale / r.clamp(min=1e-12), max=1.0)
    if kind == "cauchy":
        return 1.0 / (1.0 + (r / scale) ** 2)
    return torch.ones_like(r)


def _window_pixels(H: int, W: int, dtype: torch.dtype) -> torch.Tensor:
    """(1, 1, H/8, W/8) number of image pixels in each 9x9 pooling window of :func:`pool8`."""
    return pool8(torch.ones(1, 1, H, W, dtype=dtype))


class DISMatcher(Matcher):
    """OpenCV DIS flow + consistency weights + robust re-weighting (see the module docstring).

    Args:
        config: :class:`stvo.vo.config.DISConfig`.
        device: torch device of the returned tensors.
    """

    name = "dis"
    schedule = FrontendSchedule(init_consecutive_first=True, prealign_iters=PREALIGN_ITERS)

    def __init__(self, config: DISConfig | None = None, device: torch.device | str = "cpu"):
        super().__init__(device)
        self.cfg = config or DISConfig()
        self.default_eta = self.cfg.eta
        self._dis = cv2.DISOpticalFlow_create(DIS_PRESETS[self.cfg.preset])
        self._cache: "OrderedDict[tuple[int, int], np.ndarray]" = OrderedDict()  # flows by frame indices
        self._track: tuple[int, int, np.ndarray] | None = None  # (keyframe, last frame, tracked flow)
        self._pinned: "OrderedDict[tuple[int, int], np.ndarray]" = OrderedDict()  # keyframe -> next keyframe
        self.flow_calls = 0  # number of DIS evaluations (tests check "once per edge")

    # -- frames ------------------------------------------------------------------------------------
    def prepare(self, image: np.ndarray, frame_index: int) -> FrameData:
        """Grey image (H, W) uint8 and the per-cell texture energy ``(h, w, 2)`` of the x / y gradients."""
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else np.asarray(image, np.uint8)
        gray = np.ascontiguousarray(gray)
        g = torch.from_numpy(gray).float()[None, None]
        gx = torch.zeros_like(g)
        gy = torch.zeros_like(g)
        gx[..., 1:-1] = 0.5 * (g[..., 2:] - g[..., :-2])  # central differences (grey levels / px)
        gy[..., 1:-1, :] = 0.5 * (g[..., 2:, :] - g[..., :-2, :])
        ones = torch.ones_like(g)
        cnt = pool8(ones)
        tex = torch.cat([pool8(gx * gx), pool8(gy * gy)], dim=1) / cnt  # (1, 2, h, w) mean squared gradient
        return {"gray": gray, "tex": tex[0].permute(1, 2, 0).contiguous(), "index": int(frame_index)}

    def _flow(self, a: FrameData, b: FrameData, init: np.ndarray | None = None) -> np.ndarray:
        """DIS flow ``a -> b`` (H, W, 2) float32 at the working resolution (cached per frame pair).

        Args:
            init: optional initial flow (H, W, 2) float32: DIS refines it coarse-to-fine instead of
                starting from zero, which makes large displacements tractable.
        """
        if b.get("track_ref") == a["index"]:  # b's flow tracked from a by the motion filter (see pack)
            return b["track_flow"]
        key = (a["index"], b["index"])
        if key in self._pinned:
            return self._pinned[key]
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        if init is not None:
            flow = self._dis.calc(a["gray"], b["gray"], np.ascontiguousarray(init, dtype=np.float32))
        else:
            flow = self._dis.calc(a["gray"], b["gray"], None)
        self.flow_calls += 1
        self._cache[key] = flow
        while len(self._cache) > _CACHE_SIZE:
            self._cache.popitem(last=False)
        return flow

    def motion(self, ref: FrameData, new: FrameData) -> float:
        """Mean |flow| / 8 over the 1/8 grid (DROID's mean |delta| of one update from identity).

        The flow from the keyframe is *tracked*: the flow to the previous frame initialises the
        flow to this one, so the displacement DIS must find is one frame's motion.
        """
        init = self._track[2] if self._track is not None and self._track[0] == ref["index"] else None
        if init is not None:
            flow_np = self._dis.calc(ref["gray"], new["gray"], np.ascontiguousarray(init))
        else:
            flow_np = self._dis.calc(ref["gray"], new["gray"], None)
        self.flow_calls += 1
        self._track = (ref["index"], new["index"], flow_np)
        return grid_motion(flow_np)

    def _tracked_to(self, index: int) -> tuple[int, np.ndarray] | None:
        """``(keyframe index, flow keyframe -> frame)`` tracked by the motion filter, if kept."""
        if self._track is not None and self._track[1] == index:
            return self._track[0], self._track[2]
        for (ref, idx), flow in reversed(self._pinned.items()):
            if idx == index:
                return ref, flow
        return None

    def pack(self, data: FrameData) -> dict[str, np.ndarray]:
        """Frame data for the pending store; with ``reuse_tracked_flow`` also the frame's flow
        tracked from its keyframe (``track_ref``, ``track_flow`` (H, W, 2)), which the filler's
        edge from that keyframe then uses instead of computing it again."""
        out = super().pack(data)
        tr = self._tracked_to(data["index"]) if self.cfg.reuse_tracked_flow else None
        if tr is not None:
            out["n:track_ref"] = np.int64(tr[0])
            out["n:track_flow"] = tr[1]
        return out

    def on_keyframe(self, data: FrameData) -> None:
        """``data`` became a keyframe: keep its tracked flow from the previous keyframe."""
        if self._track is not None and self._track[1] == data["index"]:
            self._pinned[(self._track[0], self._track[1])] = self._track[2]
            while len(self._pinned) > _PINNED_SIZE:
                self._pinned.popitem(last=False)

    # -- edges -------------------------------------------------------------------------------------
    def init_edges(self, data: Sequence[FrameData], ii: torch.Tensor, jj: torch.Tensor,
                   init_flow: torch.Tensor | None = None, fresh: int | None = None) -> EdgeState:
        """DIS targets ``(E, h, w, 2)`` and base weights ``(E, h, w, 2)`` of new edges.

        Each ordered pair's flow is computed once (and reused as the backward flow of the reverse
        edge). Initial flows, in order of preference: a cached (tracked) flow; for a pair whose
        reverse flow is known and whose source depth is not yet estimated (slot ``fresh``), the
        negated reverse flow; the flow induced by the current poses and depths (``init_flow``).

        Args:
            data: per-slot frame data; ii, jj: (E,) edges.
            init_flow: (E, h, w, 2) flow at 1/8 induced by the current estimate, or None.
            fresh: slot whose inverse depth is only initialised (the newest keyframe), or None.
        """
        ii_l, jj_l = ii.tolist(), jj.tolist()
        if not ii_l:
            z = torch.zeros(0, 1, 1, 2, device=self.device)
            return {"target": z, "base_weight": z}
        edge_of = {(i, j): e for e, (i, j) in enumerate(zip(ii_l, jj_l))}
        pairs: list[tuple[int, int]] = []
        for i, j in zip(ii_l, jj_l):
            for p in ((i, j), (j, i)):
                if p not in pairs:
                    pairs.append(p)
        # sources with an estimated depth first, so that their flows can initialise the reverse ones
        pairs.sort(key=lambda p: (p[0] == fresh, p not in edge_of))
        flows: dict[tuple[int, int], np.ndarray] = {}
        for a, b in pairs:
            init = None
            key = (data[a]["index"], data[b]["index"])
            if key not in self._cache and key not in self._pinned:
                rev = flows.get((b, a))
                e = edge_of.get((a, b))
                if rev is not None and (a == fresh or e is None or init_flow is None):
                    init = -rev
                elif e is not None and init_flow is not None:
                    init = self._upsample_flow(init_flow[e])
            flows[(a, b)] = self._flow(data[a], data[b], init)
        fwd = torch.from_numpy(np.stack([flows[(i, j)] for i, j in zip(ii_l, jj_l)]))  # (E, H, W, 2)
        bwd = torch.from_numpy(np.stack([flows[(j, i)] for i, j in zip(ii_l, jj_l)]))
        gi = torch.from_numpy(np.stack([data[i]["gray"] for i in ii_l])).float()  # (E, H, W)
        gj = torch.from_numpy(np.stack([data[j]["gray"] for j in jj_l])).float()
        tex = torch.stack([data[i]["tex"].cpu() for i in ii_l])  # (E, h, w, 2)
        target, weight = self.edge_measurements(fwd, bwd, gi, gj, tex)
        return {"target": target.to(self.device), "base_weight": weight.to(self.device)}

    @staticmethod
    def _upsample_flow(flow8: torch.Tensor) -> np.ndarray:
        """(h, w, 2) flow in 1/8 pixels -> (8h, 8w, 2) float32 flow in working pixels."""
        f = torch.nan_to_num(flow8.detach().float().cpu(), nan=0.0, posinf=0.0, neginf=0.0)
        up = upsample_bilinear8(f.permute(2, 0, 1)) * FEATURE_DOWNSAMPLE  # (2, H, W)
        return up.permute(1, 2, 0).contiguous().numpy()

    def edge_measurements(self, fwd: torch.Tensor, bwd: torch.Tensor, gi: torch.Tensor, gj: torch.Tensor,
                          tex: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pooled targets and base weights from full-resolution flows.

        Args:
            fwd: (E, H, W, 2) flow i -> j; bwd: (E, H, W, 2) flow j -> i.
            gi, gj: (E, H, W) grey images of i and j (0..255 floats).
            tex: (E, h, w, 2) mean squared gradients of image i per cell.
        Returns:
            target (E, h, w, 2) in 1/8 grid pixels of frame j, weight (E, h, w, 2) in [0, 1].
        """
        cfg = self.cfg
        E, H, W, _ = fwd.shape
        base = coords_grid(H, W, dtype=fwd.dtype)  # (H, W, 2) [x, y]
        pos = base[None] + fwd  # where each pixel of i lands in j
        inside = ((pos[..., 0] >= 0) & (pos[..., 0] <= W - 1) & (pos[..., 1] >= 0) & (pos[..., 1] <= H - 1))
        # normalised grid in place of pos: [-1, 1] over the pixel centres
        grid = pos
        grid[..., 0].mul_(2.0).div_(W - 1).sub_(1.0)
        grid[..., 1].mul_(2.0).div_(H - 1).sub_(1.0)
        # b(x + f) and I_j(x + f) in one bilinear sampling (per channel, the same values as two)
        src = torch.cat([bwd.permute(0, 3, 1, 2), gj[:, None]], dim=1)  # (E, 3, H, W)
        sampled = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=True)
        bw = sampled[:, :2].permute(0, 2, 3, 1)  # (E, H, W, 2)
        ij = sampled[:, 2]
        fb = ((fwd + bw) ** 2).sum(-1)
        mag = (fwd ** 2).sum(-1) + (bw ** 2).sum(-1)
        w_fb = torch.exp(-fb / (cfg.fb_alpha1 * mag + cfg.fb_alpha2))
        w_ph = torch.exp((gi - ij).abs_().div_(-cfg.photo_sigma))
        w = w_fb.mul_(w_ph).mul_(inside)[:, None]  # (E, 1, H, W)

        f = FEATURE_DOWNSAMPLE
        # the weight and the weighted flow pooled together: (E, 3, h, w)
        pooled = pool8(torch.cat([w, w * fwd.permute(0, 3, 1, 2)], dim=1))
        wsum = pooled[:, :1]  # (E, 1, h, w)
        flow8 = pooled[:, 1:] / wsum.clamp(min=_EPS)  # (E, 2, h, w)
        w8 = (wsum / _window_pixels(H, W, fwd.dtype)).permute(0, 2, 3, 1)  # (E, h, w, 1) mean reliability
        h, wd = H // f, W // f
        target = coords_grid(h, wd, dtype=fwd.dtype)[None] + flow8.permute(0, 2, 3, 1) / f
        g_tex = tex / (tex + cfg.texture_sigma ** 2)  # (E, h, w, 2)
        return target.float(), (w8 * g_tex).float()

    def robust_scale(self, r: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Per-edge Cauchy scale ``(E,)`` from the median residual norm of reliable pixels.

        Args:
            r: (E, h, w) residual norms; w: (E, h, w) base reliability x validity.
        """
        cfg = self.cfg
        rel = w > cfg.min_confidence
        rr = torch.where(rel, r, torch.full_like(r, float("nan"))).flatten(1)
        med = torch.nanmedian(rr, dim=1).values  # NaN when an edge has no reliable pixel
        c = CAUCHY_EFFICIENCY * med / RAYLEIGH_MEDIAN
        c = torch.where(torch.isfinite(c), c, torch.full_like(c, cfg.robust_scale))
        return c.clamp(cfg.robust_scale_min, cfg.robust_scale_max)

    def step(self, state: EdgeState, data: Sequence[FrameData], ii: torch.Tensor, jj: torch.Tensor,
             coords1: torch.Tensor, valid: torch.Tensor, *, disps: torch.Tensor | None = None,
             target_prev: torch.Tensor | None = None, temporal: bool = True,
             slot_states: object | None = None) -> MatchStep:
        """Fixed DIS targets; weights = base weights x IRLS(|target - coords1|) x valid."""
        target = state["target"]
        r = (target - coords1).norm(dim=-1)  # (E, h, w)
        scale: float | torch.Tensor = self.cfg.robust_scale
        if self.cfg.robust_adaptive and r.numel():
            scale = self.robust_scale(r, state["base_weight"].min(dim=-1).values * valid)[:, None, None]
        rw = robust_weight(r, self.cfg.robust, scale)
        weight = state["base_weight"] * (rw * valid)[..., None]
        weight = torch.nan_to_num(weight, nan=0.0, posinf=0.0, neginf=0.0)
        return MatchStep(targets=target, weights=weight, state=state)
