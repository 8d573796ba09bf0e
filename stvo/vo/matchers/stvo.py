"""The ``stvo`` matcher: the STVO network (:class:`stvo.net.stvonet.STVONet`) as correspondence source.

DROID-VO's recurrent update inside the VO frame graph: per frame the feature / context encoders;
per edge a GRU hidden state (initialised with the source frame's context ``net``); per update the
correlation lookup at the current reprojection, the update operator (with the Temporal
Propagation Module's per-keyframe motion states and the Spatial Activation Module on the current
BA inverse depth when the checkpoint has them), ``target = coords1 + delta`` with the predicted
weights, damping ``eta`` and convex-upsampling masks.

Weights: a checkpoint path (``STVOMatcherConfig.weights``; the project's trained checkpoint by
default, any DROID-compatible state dict works). A randomly initialised network is only used
when explicitly allowed (tests, smoke runs).
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np
import torch

from stvo.errors import InputError
from stvo.geom.projective import coords_grid
from stvo.vo.config import STVOMatcherConfig
from stvo.vo.matchers.base import EdgeState, FrameData, Matcher, MatchStep


class STVOMatcher(Matcher):
    """STVONet-based matcher.

    Args:
        config: :class:`~stvo.vo.config.STVOMatcherConfig`.
        device: torch device.
        weights: checkpoint path overriding ``config.weights``.
        model: an already built network (overrides the checkpoint; for tests / training code).
    """

    name = "stvo"

    def __init__(self, config: STVOMatcherConfig | None = None, device: torch.device | str = "cpu",
                 weights: str | None = None, model=None):
        super().__init__(device)
        from stvo.net.checkpoint import load_checkpoint
        from stvo.net.stvonet import STVOConfig, STVONet

        self.cfg = config or STVOMatcherConfig()
        self.load_report = None
        if model is not None:
            self.weights_path = None
        else:
            path = weights or self.cfg.weights
            if path and os.path.isfile(path):
                model, self.load_report = load_checkpoint(path)
                self.weights_path = str(path)
            elif weights is None and self.cfg.allow_random_init:
                torch.manual_seed(self.cfg.seed)
                model = STVONet(STVOConfig())
                self.weights_path = None
            else:
                raise InputError(f"STVO weights not found: {path} (pass --weights PATH, or use --matcher dis, "
                                 "which needs no weights)")
        self.model = model.to(self.device).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.states = None  # TPM motion states of the frontend's keyframe slots

    # -- frames ------------------------------------------------------------------------------------
    @torch.no_grad()
    def prepare(self, image: np.ndarray, frame_index: int) -> FrameData:
        """Features ``fmap``, context ``net`` / ``inp`` (128, h, w) of a BGR uint8 image."""
        x = torch.from_numpy(np.ascontiguousarray(image)).to(self.device).permute(2, 0, 1)[None].float()
        f = self.model.extract_features(x)
        return {"fmap": f.fmaps[0], "net": f.net[0], "inp": f.inp[0], "index": int(frame_index)}

    def pack(self, data: FrameData) -> dict[str, np.ndarray]:
        """Ordinary frames only need their matching features (as DROID's filler)."""
        return super().pack({"fmap": data["fmap"], "index": data["index"]})

    @torch.no_grad()
    def motion(self, ref: FrameData, new: FrameData) -> float:
        """DROID's motion filter: mean |delta| of one update from the identity (zero motion input)."""
        from stvo.net.stvonet import motion_input

        h, w = ref["fmap"].shape[-2:]
        fmaps = torch.stack([ref["fmap"], new["fmap"]])
        ii, jj = torch.tensor([0], device=self.device), torch.tensor([1], device=self.device)
        coords0 = coords_grid(h, w, device=self.device)[None]
        corr = self.model.correlation(fmaps, memory_light=True)(coords0, ii, jj)
        motion = motion_input(coords0[0], coords0, coords0)
        sam = torch.ones(2, h, w, device=self.device)
        out = self.model.update(ref["net"][None], ref["inp"][None], corr, motion, ii, jj, states=None,
                                sam_disps=sam, num_frames=2)
        return float(out.delta.norm(dim=-1).mean())

    # -- edges -------------------------------------------------------------------------------------
    def init_edges(self, data: Sequence[FrameData], ii: torch.Tensor, jj: torch.Tensor,
                   init_flow: torch.Tensor | None = None, fresh: int | None = None) -> EdgeState:
        """GRU hidden state per edge: the source frame's context ``net`` (DROID ``add_factors``)."""
        if ii.numel() == 0:
            return {"net": torch.zeros(0, 1, 1, 1, device=self.device)}
        net = torch.stack([data[i]["net"] for i in ii.tolist()])
        return {"net": net}

    @torch.no_grad()
    def step(self, state: EdgeState, data: Sequence[FrameData], ii: torch.Tensor, jj: torch.Tensor,
             coords1: torch.Tensor, valid: torch.Tensor, *, disps: torch.Tensor | None = None,
             target_prev: torch.Tensor | None = None, temporal: bool = True) -> MatchStep:
        """One network update.

        Args:
            disps: (N, h, w) current BA inverse depths of the slots (the SAM's depth source).
            target_prev: (E, h, w, 2) the edges' current targets (DROID's motion input).
            temporal: use and update the frontend's TPM motion states (False for the filler,
                which works on its own small graph).
        """
        from stvo.net.stvonet import motion_input

        dev = self.device
        N = len(data)
        h, w = coords1.shape[1:3]
        ii_d, jj_d = ii.to(dev), jj.to(dev)
        fmaps = torch.stack([d["fmap"] for d in data])
        corr = self.model.correlation(fmaps, memory_light=True)(coords1, ii_d, jj_d)
        coords0 = coords_grid(h, w, device=dev)
        motion = motion_input(coords0, coords1, coords1 if target_prev is None else target_prev)
        inp = torch.stack([data[i]["inp"] for i in ii.tolist()])
        sam = disps if disps is not None else torch.ones(N, h, w, device=dev)
        states = self.states if temporal else None
        if states is not None and len(states) > N:
            states = states.select(torch.arange(N, device=dev))
        out = self.model.update(state["net"], inp, corr, motion, ii_d, jj_d, states=states, sam_disps=sam,
                                num_frames=N)
        if temporal:
            self.states = out.states
        targets = coords1 + out.delta
        new_state = {"net": out.net}
        src = out.sources
        return MatchStep(targets=targets, weights=out.weight, state=new_state, eta=out.eta[src], eta_ix=src,
                         upmask=out.upmask[src])

    def upsample(self, disps: torch.Tensor, upmask: torch.Tensor | None = None) -> torch.Tensor:
        if upmask is None:
            return super().upsample(disps)
        return self.model.upsample(disps, upmask.to(disps.dtype))

    # -- slot bookkeeping of the TPM states ----------------------------------------------------------
    def on_slot_removed(self, k: int) -> None:
        if self.states is not None and len(self.states) > k:
            self.states = self.states.remove(k)

    def on_slots_shifted(self, count: int) -> None:
        if self.states is not None and count > 0:
            n = len(self.states)
            self.states = self.states.select(torch.arange(count, max(n, count), device=self.device)) if n > count \
                else None

    def snapshot(self) -> object:
        return self.states

    def restore(self, snap: object) -> None:
        self.states = snap
