"""The ``stvo`` matcher: the STVO network (:class:`stvo.net.stvonet.STVONet`) as correspondence source.

DROID-VO's recurrent update inside the VO frame graph: per frame the feature / context encoders;
per edge a GRU hidden state (initialised with the source frame's context ``net``); per update the
correlation lookup at the current reprojection, the update operator (with the Temporal
Propagation Module's per-keyframe motion states and the Spatial Activation Module on the current
BA inverse depth when the checkpoint has them), ``target = coords1 + delta`` with the predicted
weights, damping ``eta`` and convex-upsampling masks.

SAM depth: the current BA inverse depth of the slots, or, with ``depth_prior`` (a monocular model
such as :class:`stvo.net.depth_anything.DepthAnything`), an external inverse depth per keyframe:
computed once when a frame becomes a keyframe (:meth:`STVOMatcher.on_keyframe`), area-averaged
to the 1/8 grid and mean-normalised (:func:`stvo.net.depth_anything.sam_disp_from_inverse_depth`),
kept in the keyframe's data as ``sam_disp`` (h, w). A slot without one (a frame promoted to a
keyframe at a late initialisation) falls back to its BA inverse depth.

Weights: a checkpoint path (``STVOMatcherConfig.weights``; the project's trained checkpoint by
default, any DROID-compatible state dict works). A randomly initialised network is only used
when explicitly allowed (tests, smoke runs).
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
from typing import Sequence

import cv2
import numpy as np
import torch

from stvo.errors import InputError
from stvo.geom.projective import coords_grid
from stvo.net.corr import CorrPyramid
from stvo.vo.config import DISConfig, STVOMatcherConfig
from stvo.vo.matchers.base import EdgeState, FrameData, FrontendSchedule, Matcher, MatchStep
from stvo.vo.matchers.dis_motion import TrackedDISMotion


# Edges the volume cache must hold at once: DROID's frontend max_factors (48 active edges).
MAX_CACHED_EDGES = 48
# Edge-state key of the cached correlation pyramid (its levels side by side, CorrPyramid.volume).
_CORR_KEY = "corr"
# Edge-state keys of the warm start (STVOMatcherConfig.warm_start): the DIS targets (E, h, w, 2),
# the cells where DIS had a reliable pixel (E, h, w) and the warm-started updates left (E,).
_WARM_TARGET, _WARM_OK, _WARM_LEFT = "warm_target", "warm_ok", "warm_left"
WARM_EVERY_UPDATE = 1 << 40  # warm_updates=0: a count no edge's life (max_age updates) reaches
# Frame-data key of the per-cell texture energy the DIS edge weights need (computed once per frame).
_DIS_TEX = "dis_tex"


def inference_dtype(precision: str, device) -> torch.dtype | None:
    """The autocast dtype of ``STVOMatcherConfig.precision`` on ``device`` (None: float32)."""
    dev = torch.device(device)
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if dev.type == "cpu":
        return torch.bfloat16 if torch.ops.mkldnn._is_mkldnn_bf16_supported() else None
    if dev.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    return None


def _float_output(out):
    """An :class:`~stvo.net.stvonet.UpdateOutput` with its floating tensors in float32 (the frontend
    indexes and concatenates them with float32 states), dense in their layout: the GRU state stays
    channels-last, the layout the next update's convolutions and element-wise ops work in."""
    def f(t):
        if not (isinstance(t, torch.Tensor) and t.is_floating_point()):
            return t
        t = t.float()
        cl = t.dim() == 4 and t.is_contiguous(memory_format=torch.channels_last)
        return t if cl or t.is_contiguous() else t.contiguous()
    states = out.states
    if states is not None and states.data.dtype != torch.float32:
        states = dataclasses.replace(states, data=f(states.data))
    return type(out)(f(out.net), f(out.delta), f(out.weight), f(out.eta), f(out.upmask), out.sources, states)


def pyramid_bytes(h: int, w: int, levels: int, bytes_per_value: int = 4) -> int:
    """Bytes of one edge's all-pairs correlation pyramid at feature size ``h x w``."""
    total, hl, wl = 0, h, w
    for _ in range(levels):
        total += h * w * hl * wl * bytes_per_value
        hl, wl = hl // 2, wl // 2
    return total


class STVOMatcher(Matcher):
    """STVONet-based matcher.

    Args:
        config: :class:`~stvo.vo.config.STVOMatcherConfig`.
        device: torch device.
        weights: checkpoint path overriding ``config.weights``.
        model: an already built network (overrides the checkpoint; for tests / training code).
        depth_prior: monocular depth model with ``infer(images_bgr (N, H, W, 3)) -> (N, H, W)``
            relative inverse depth, the SAM's external depth (None: the BA inverse depth).
    """

    name = "stvo"

    def __init__(self, config: STVOMatcherConfig | None = None, device: torch.device | str = "cpu",
                 weights: str | None = None, model=None, depth_prior=None):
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
        self.amp_dtype = inference_dtype(self.cfg.precision, self.device)
        if self.amp_dtype is not None:  # bfloat16 convolutions are fastest on channels-last weights
            self.model.to(memory_format=torch.channels_last)
        self.depth_prior = depth_prior
        if depth_prior is not None and self.model.sam is None:
            raise InputError("an external SAM depth (--depth-prior) needs an STVO checkpoint with the Spatial "
                             "Activation Module; these weights have none (DROID-VO)")
        self._last_frame: tuple[int, np.ndarray] | None = None  # (index, image) for on_keyframe
        # motion filter by tracked DIS flow instead of the network's first update (config.motion)
        self._dis_motion = TrackedDISMotion(self.cfg.motion_dis_preset) if self.cfg.motion == "dis" else None
        # warm start (config.warm_start): the dis matcher's flows as the first lookups of new edges;
        # it also tracks the motion filter's flow (the same tracked DIS flow as TrackedDISMotion),
        # so a keyframe's flow from the previous one is kept for that edge
        self._warm = None
        self.warm_start = self._resolve_warm_start()
        if self.warm_start == "dis":
            from stvo.vo.matchers.dis import DISMatcher

            self._warm = DISMatcher(DISConfig(preset=self.cfg.motion_dis_preset), device=self.device)
            self._dis_motion = None
            if self.cfg.warm_schedule:
                self.schedule = FrontendSchedule(init_consecutive_first=DISMatcher.schedule.init_consecutive_first,
                                                 prealign_iters=DISMatcher.schedule.prealign_iters)
        self.n_prior_keyframes = 0  # keyframes whose SAM depth came from depth_prior

    def _resolve_warm_start(self) -> str:
        """``"dis"`` or ``"none"``: the configured warm start, or for ``"auto"`` the start state the
        weights were trained from (``"dis"`` when their training config has ``data.warm_prob`` > 0;
        weights passed as a model or randomly initialised: ``"none"``)."""
        if self.cfg.warm_start != "auto":
            return self.cfg.warm_start
        if self.load_report is None:  # a model passed in, or random weights
            return "none"
        train = self.load_report.extra.get("train") or {}
        data = (train.get("config") or {}).get("data") or {}
        return "dis" if float(data.get("warm_prob") or 0.0) > 0 else "none"

    def _autocast(self):
        """bfloat16 autocast of the network's convolutions (``precision``), else a no-op context."""
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.amp_dtype)

    # -- frames ------------------------------------------------------------------------------------
    @torch.no_grad()
    def prepare(self, image: np.ndarray, frame_index: int) -> FrameData:
        """Features ``fmap``, context ``net`` / ``inp`` (128, h, w) of a BGR uint8 image; with
        ``motion="dis"`` also the grey image ``gray`` (H, W) uint8 the motion filter tracks."""
        x = torch.from_numpy(np.ascontiguousarray(image)).to(self.device).permute(2, 0, 1)[None].float()
        with self._autocast():
            f = self.model.extract_features(x)
        if self.amp_dtype is not None:  # the kept per-frame data stays float32 (correlation, GRU state)
            f = type(f)(*(t.float().contiguous() for t in (f.fmaps, f.net, f.inp)))
        if self.depth_prior is not None:
            self._last_frame = (int(frame_index), image)  # the monocular depth is for keyframes only
        data = {"fmap": f.fmaps[0], "net": f.net[0], "inp": f.inp[0], "index": int(frame_index)}
        if self._dis_motion is not None or self._warm is not None:
            data["gray"] = np.ascontiguousarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image)
        return data

    @torch.no_grad()
    def on_keyframe(self, data: FrameData) -> None:
        """With ``depth_prior``: the keyframe's SAM inverse depth ``sam_disp`` (h, w), once."""
        from stvo.net.depth_anything import sam_disp_from_inverse_depth

        if self._warm is not None:  # keep the keyframe's tracked DIS flow from the previous keyframe
            self._warm.on_keyframe(data)
        if self.depth_prior is None or "sam_disp" in data:
            return
        if self._last_frame is None or self._last_frame[0] != data["index"]:
            return  # not the frame prepared last: the slot falls back to its BA inverse depth
        inv = self.depth_prior.infer(self._last_frame[1][None])  # (1, H, W)
        h, w = data["fmap"].shape[-2:]
        data["sam_disp"] = sam_disp_from_inverse_depth(torch.from_numpy(inv).to(self.device), (h, w))[0]
        self._last_frame = None
        self.n_prior_keyframes += 1

    def sam_depth(self, data: Sequence[FrameData], disps: torch.Tensor | None, h: int, w: int) -> torch.Tensor:
        """The SAM's inverse depth of the slots ``(N, h, w)``: ``sam_disp`` where a slot has one, else
        ``disps`` (BA), else ones."""
        sam = disps if disps is not None else torch.ones(len(data), h, w, device=self.device)
        if self.depth_prior is None or not any("sam_disp" in d for d in data):
            return sam
        return torch.stack([d["sam_disp"].to(sam.dtype) if "sam_disp" in d else sam[k] for k, d in enumerate(data)])

    def pack(self, data: FrameData) -> dict[str, np.ndarray]:
        """Ordinary frames only need their matching features (as DROID's filler), and the grey
        image when the motion filter tracks DIS flow (a pending frame may become its reference)."""
        keep = {"fmap": data["fmap"], "index": data["index"]}
        if "gray" in data:
            keep["gray"] = data["gray"]
        return super().pack(keep)

    def promote(self, arrays: dict[str, np.ndarray], image: np.ndarray | None, frame_index: int,
                device: torch.device | str | None = None) -> FrameData:
        """A pending frame's keyframe data: :meth:`pack` dropped the context ``net`` / ``inp`` that
        every keyframe slot needs (the GRU state of its edges), so the frame is encoded again from
        its kept image (a frame is promotable only while its image is kept)."""
        data = self.unpack(arrays, device)
        if "net" in data and "inp" in data:
            return data
        if image is None:
            raise RuntimeError(f"frame {frame_index}: a pending frame without its image cannot become a keyframe")
        return self.prepare(image, frame_index)

    @torch.no_grad()
    def motion(self, ref: FrameData, new: FrameData) -> float:
        """DROID's motion filter: mean |delta| of one update from the identity (zero motion input);
        with ``motion="dis"`` the mean tracked DIS flow (:class:`TrackedDISMotion`), 1/8 pixels."""
        from stvo.net.stvonet import motion_input

        if self._dis_motion is not None:
            return self._dis_motion.measure(ref["gray"], ref["index"], new["gray"], new["index"])
        if self._warm is not None and self.cfg.motion == "dis":
            return self._warm.motion(ref, new)
        h, w = ref["fmap"].shape[-2:]
        fmaps = torch.stack([ref["fmap"], new["fmap"]])
        ii, jj = torch.tensor([0], device=self.device), torch.tensor([1], device=self.device)
        coords0 = coords_grid(h, w, device=self.device)[None]
        corr = self.model.correlation(fmaps, memory_light=False)(coords0, ii, jj)  # one small volume
        motion = motion_input(coords0[0], coords0, coords0)
        sam = torch.ones(2, h, w, device=self.device)
        out = self.model.update(ref["net"][None], ref["inp"][None], corr, motion, ii, jj, states=None,
                                sam_disps=sam, num_frames=2)
        return float(out.delta.norm(dim=-1).mean())

    # -- edges -------------------------------------------------------------------------------------
    def caches_volumes(self, h: int, w: int) -> bool:
        """Whether edges keep their correlation pyramid (a full window of them fits ``corr_cache_mb``)."""
        need = MAX_CACHED_EDGES * pyramid_bytes(h, w, self.model.config.corr_levels)
        return need <= self.cfg.corr_cache_mb * 2**20

    @torch.no_grad()
    def init_edges(self, data: Sequence[FrameData], ii: torch.Tensor, jj: torch.Tensor,
                   init_flow: torch.Tensor | None = None, fresh: int | None = None) -> EdgeState:
        """Per-edge state (DROID ``add_factors``).

        ``net`` (E, 128, h, w): GRU hidden state, the source frame's context. When
        :meth:`caches_volumes`: ``corr`` (E, h*w, S), the edge's all-pairs correlation pyramid
        (``CorrPyramid.volume``: the ``S = sum_l h_l*w_l`` values of its levels side by side),
        built once here (it depends only on the two frames' features). With ``warm_start="dis"``:
        the edges' DIS targets ``warm_target`` (E, h, w, 2) (the dis matcher's, ``init_flow`` and
        ``fresh`` initialising its search as there), ``warm_ok`` (E, h, w) the cells where DIS had a
        reliable pixel (a positive weight), ``warm_left`` (E,) the warm-started updates left.
        """
        if ii.numel() == 0:
            return {"net": torch.zeros(0, 1, 1, 1, device=self.device)}
        net = torch.stack([data[i]["net"] for i in ii.tolist()])
        state = {"net": net}
        h, w = net.shape[-2:]
        if self.caches_volumes(h, w):
            fmaps = torch.stack([d["fmap"] for d in data])
            cfg = self.model.config
            pyr = CorrPyramid.from_frames(fmaps, ii.to(self.device), jj.to(self.device),
                                          num_levels=cfg.corr_levels, radius=cfg.corr_radius)
            state[_CORR_KEY] = pyr.volume.view(len(ii), h * w, -1)
        if self._warm is not None:
            ds = self._warm.init_edges([self._dis_data(d) for d in data], ii, jj, init_flow=init_flow, fresh=fresh)
            state[_WARM_TARGET] = ds["target"].to(self.device)
            # the cells with any DIS weight (the stricter DISConfig.min_confidence of the dis matcher's
            # robust scale measured worse on the real validation frames: docs/training.md)
            state[_WARM_OK] = ds["base_weight"].to(self.device).amax(dim=-1) > 0
            left = int(self.cfg.warm_updates) or WARM_EVERY_UPDATE
            state[_WARM_LEFT] = torch.full((len(ii),), left, dtype=torch.long, device=self.device)
        return state

    def _dis_data(self, data: FrameData) -> FrameData:
        """The dis matcher's frame data (grey image, texture energy, index) of a frame's data; the
        texture is computed once and kept in ``data``."""
        if _DIS_TEX not in data:
            data[_DIS_TEX] = self._warm.prepare(data["gray"], data["index"])["tex"]
        return {"gray": data["gray"], "tex": data[_DIS_TEX], "index": data["index"]}

    @staticmethod
    def start_coords(state: EdgeState, coords1: torch.Tensor,
                     target_prev: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Where the next update of each edge starts: ``(coords, target_prev)`` (E, h, w, 2).

        The induced flow ``coords1`` (DROID), except for edges with warm-started updates left
        (``warm_left`` > 0), whose reliable cells start at their DIS target, with the induced flow
        in place of the previous target: the motion input's second half is then ``coords1 -
        target_dis``, how far the current poses and depths are from the classical flow (the
        network's cue to trust or reject it; ``STVONet.forward`` trains the same convention).
        """
        if _WARM_LEFT not in state or not bool((state[_WARM_LEFT] > 0).any()):
            return coords1, target_prev
        use = (state[_WARM_OK] & (state[_WARM_LEFT] > 0)[:, None, None])[..., None]
        coords = torch.where(use, state[_WARM_TARGET].to(coords1.dtype), coords1)
        prev = torch.where(use, coords1, coords if target_prev is None else target_prev)
        return coords, prev

    def _lookup(self, state: EdgeState, data: Sequence[FrameData], ii: torch.Tensor, jj: torch.Tensor,
                coords1: torch.Tensor) -> torch.Tensor:
        """Correlation windows ``(E, 196, h, w)``: from the cached pyramids (channels-last when the
        network runs channels-last: the lookup's own layout, no copy), else on demand."""
        cfg = self.model.config
        E, h, w = coords1.shape[:3]
        if _CORR_KEY in state:
            vol = state[_CORR_KEY]
            sizes = [(h >> k, w >> k) for k in range(cfg.corr_levels)]
            pyr = CorrPyramid.from_volume(vol.reshape(E * h * w, vol.shape[-1]), sizes, (E, h, w),
                                          cfg.corr_levels, cfg.corr_radius)
            fmt = torch.channels_last if self.amp_dtype is not None else torch.contiguous_format
            return pyr(coords1, memory_format=fmt)
        fmaps = torch.stack([d["fmap"] for d in data])
        return self.model.correlation(fmaps, memory_light=True)(coords1, ii, jj)

    @torch.no_grad()
    def step(self, state: EdgeState, data: Sequence[FrameData], ii: torch.Tensor, jj: torch.Tensor,
             coords1: torch.Tensor, valid: torch.Tensor, *, disps: torch.Tensor | None = None,
             target_prev: torch.Tensor | None = None, temporal: bool = True,
             slot_states: object | None = None) -> MatchStep:
        """One network update.

        Args:
            disps: (N, h, w) current BA inverse depths of the slots (the SAM's depth source).
            target_prev: (E, h, w, 2) the edges' current targets (DROID's motion input).
            temporal: use and update the frontend's TPM motion states (False for the filler,
                which works on its own small graph).
            slot_states: the window's TPM motion states (:class:`~stvo.net.tpm.MotionStates`)
                from the last temporal update, or None; the new ones are returned in the step.
        """
        from stvo.net.stvonet import motion_input

        dev = self.device
        N = len(data)
        h, w = coords1.shape[1:3]
        ii_d, jj_d = ii.to(dev), jj.to(dev)
        coords1, target_prev = self.start_coords(state, coords1, target_prev)
        corr = self._lookup(state, data, ii_d, jj_d, coords1)
        coords0 = coords_grid(h, w, device=dev)
        motion = motion_input(coords0, coords1, coords1 if target_prev is None else target_prev)
        inp = torch.stack([data[i]["inp"] for i in ii.tolist()])
        sam = self.sam_depth(data, disps, h, w)
        states = slot_states if temporal else None
        if states is not None and len(states) > N:
            states = states.select(torch.arange(N, device=dev))
        with self._autocast():
            out = self.model.update(state["net"], inp, corr, motion, ii_d, jj_d, states=states, sam_disps=sam,
                                    num_frames=N)
        if self.amp_dtype is not None:
            out = _float_output(out)
        targets = coords1 + out.delta
        new_state = dict(state, net=out.net)
        if _WARM_LEFT in state:
            new_state[_WARM_LEFT] = (state[_WARM_LEFT] - 1).clamp(min=0)
        src = out.sources
        return MatchStep(targets=targets, weights=out.weight, state=new_state, eta=out.eta[src], eta_ix=src,
                         upmask=out.upmask[src], slot_states=out.states if temporal else None,
                         slot_states_updated=temporal)

    def upsample(self, disps: torch.Tensor, upmask: torch.Tensor | None = None) -> torch.Tensor:
        if upmask is None:
            return super().upsample(disps)
        return self.model.upsample(disps, upmask.to(disps.dtype))
