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
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from stvo.geom.projective import FEATURE_DOWNSAMPLE, coords_grid
from stvo.vo.config import DISConfig
from stvo.vo.matchers.base import EdgeState, FrameData, Matcher, MatchStep, pool8

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}
# Pooled reliability (mean over the 9x9 window) is divided by at least this before being used
# as a normaliser, so cells with no reliable pixel give flow 0 and weight 0 (not 0/0).
_EPS = 1e-6


def robust_weight(r: torch.Tensor, kind: str, scale: float) -> torch.Tensor:
    """IRLS weight ``psi(r) / r`` of a residual norm ``r >= 0``.

    Huber: ``min(1, c / r)``; Cauchy: ``1 / (1 + (r / c)^2)``; ``none``: 1.
    """
    if kind == "huber":
        return torch.clamp(scale / r.clamp(min=1e-12), max=1.0)
    if kind == "cauchy":
        return 1.0 / (1.0 + (r / scale) ** 2)
    return torch.ones_like(r)


class DISMatcher(Matcher):
    """OpenCV DIS flow + consistency weights + robust re-weighting (see the module docstring).

    Args:
        config: :class:`stvo.vo.config.DISConfig`.
        device: torch device of the returned tensors.
    """

    name = "dis"

    def __init__(self, config: DISConfig | None = None, device: torch.device | str = "cpu"):
        super().__init__(device)
        self.cfg = config or DISConfig()
        self.default_eta = self.cfg.eta
        self._dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[self.cfg.preset])
        self._cache: dict[tuple[int, int], np.ndarray] = {}  # last flows, keyed by frame indices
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

    def _flow(self, a: FrameData, b: FrameData) -> np.ndarray:
        """DIS flow ``a -> b`` (H, W, 2) float32 at the working resolution (cached per frame pair)."""
        key = (a["index"], b["index"])
        if key in self._cache:
            return self._cache[key]
        flow = self._dis.calc(a["gray"], b["gray"], None)
        self.flow_calls += 1
        if len(self._cache) > 64:  # the cache only serves the motion filter -> edge reuse
            self._cache.clear()
        self._cache[key] = flow
        return flow

    def motion(self, ref: FrameData, new: FrameData) -> float:
        """Mean |flow| / 8 over the 1/8 grid (DROID's mean |delta| of one update from identity)."""
        flow = torch.from_numpy(self._flow(ref, new)).permute(2, 0, 1)[None]
        f = FEATURE_DOWNSAMPLE
        pooled = F.avg_pool2d(flow, f, f)  # (1, 2, h, w)
        return float(pooled.norm(dim=1).mean()) / f

    # -- edges -------------------------------------------------------------------------------------
    def init_edges(self, data: Sequence[FrameData], ii: torch.Tensor, jj: torch.Tensor) -> EdgeState:
        """DIS targets ``(E, h, w, 2)`` and base weights ``(E, h, w, 2)`` of new edges."""
        ii_l, jj_l = ii.tolist(), jj.tolist()
        if not ii_l:
            z = torch.zeros(0, 1, 1, 2, device=self.device)
            return {"target": z, "base_weight": z}
        flows: dict[tuple[int, int], np.ndarray] = {}
        for i, j in zip(ii_l, jj_l):  # each ordered pair once; the reverse flow is reused for fb
            for a, b in ((i, j), (j, i)):
                if (a, b) not in flows:
                    flows[(a, b)] = self._flow(data[a], data[b])
        fwd = torch.from_numpy(np.stack([flows[(i, j)] for i, j in zip(ii_l, jj_l)]))  # (E, H, W, 2)
        bwd = torch.from_numpy(np.stack([flows[(j, i)] for i, j in zip(ii_l, jj_l)]))
        gi = torch.from_numpy(np.stack([data[i]["gray"] for i in ii_l])).float()  # (E, H, W)
        gj = torch.from_numpy(np.stack([data[j]["gray"] for j in jj_l])).float()
        tex = torch.stack([data[i]["tex"] for i in ii_l])  # (E, h, w, 2)
        target, weight = self.edge_measurements(fwd, bwd, gi, gj, tex)
        return {"target": target.to(self.device), "base_weight": weight.to(self.device)}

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
        grid = torch.stack([2.0 * pos[..., 0] / (W - 1) - 1.0, 2.0 * pos[..., 1] / (H - 1) - 1.0], dim=-1)
        inside = ((pos[..., 0] >= 0) & (pos[..., 0] <= W - 1) & (pos[..., 1] >= 0) & (pos[..., 1] <= H - 1)).float()
        bw = F.grid_sample(bwd.permute(0, 3, 1, 2), grid, mode="bilinear", padding_mode="border",
                           align_corners=True).permute(0, 2, 3, 1)  # b(x + f) (E, H, W, 2)
        ij = F.grid_sample(gj[:, None], grid, mode="bilinear", padding_mode="border", align_corners=True)[:, 0]
        fb = ((fwd + bw) ** 2).sum(-1)
        mag = (fwd ** 2).sum(-1) + (bw ** 2).sum(-1)
        w_fb = torch.exp(-fb / (cfg.fb_alpha1 * mag + cfg.fb_alpha2))
        w_ph = torch.exp(-(gi - ij).abs() / cfg.photo_sigma)
        w = (w_fb * w_ph * inside)[:, None]  # (E, 1, H, W)

        f = FEATURE_DOWNSAMPLE
        wsum = pool8(w)  # (E, 1, h, w)
        flow8 = pool8(w * fwd.permute(0, 3, 1, 2)) / wsum.clamp(min=_EPS)  # (E, 2, h, w)
        ones = pool8(torch.ones_like(w))
        w8 = (wsum / ones).permute(0, 2, 3, 1)  # (E, h, w, 1) mean reliability
        h, wd = H // f, W // f
        target = coords_grid(h, wd, dtype=fwd.dtype)[None] + flow8.permute(0, 2, 3, 1) / f
        g_tex = tex / (tex + cfg.texture_sigma ** 2)  # (E, h, w, 2)
        return target.float(), (w8 * g_tex).float()

    def step(self, state: EdgeState, data: Sequence[FrameData], ii: torch.Tensor, jj: torch.Tensor,
             coords1: torch.Tensor, valid: torch.Tensor) -> MatchStep:
        """Fixed DIS targets; weights = base weights x IRLS(|target - coords1|) x valid."""
        target = state["target"]
        r = (target - coords1).norm(dim=-1)  # (E, h, w)
        rw = robust_weight(r, self.cfg.robust, self.cfg.robust_scale)
        weight = state["base_weight"] * (rw * valid)[..., None]
        weight = torch.nan_to_num(weight, nan=0.0, posinf=0.0, neginf=0.0)
        return MatchStep(targets=target, weights=weight, state=state)
