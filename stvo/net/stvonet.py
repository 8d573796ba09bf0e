"""STVONet: DROID-VO's network plus the Temporal Propagation and Spatial Activation Modules.

With ``STVOConfig(tpm=False, sam=False)`` this *is* DROID-VO's ``DroidNet`` (same parameter names
and shapes, same outputs); with the modules on and their fresh parameters (TPM ``dF`` rows and SAM
alphas at zero) the outputs are still exactly DROID's, so training can start from ``droid.pth``.

API for the VO frontend (all tensors unbatched; ``E`` edges, ``N`` keyframes, ``h, w = H/8, W/8``)::

    model, report = load_checkpoint(path)            # stvo.net.checkpoint; or STVONet(STVOConfig())
    model.eval()                                     # and run under torch.no_grad()
    feats = model.extract_features(images)           # images (N, 3, H, W) raw BGR 0..255 float
    #   feats.fmaps (N, 128, h, w), feats.net (N, 128, h, w) tanh, feats.inp (N, 128, h, w) relu
    corr_fn = model.correlation(fmaps)               # over per-frame features (N, 128, h, w)
    corr = corr_fn(coords1, ii, jj)                  # (E, 196, h, w); memory_light=True: same values
    #   (or manage per-edge volumes yourself: CorrPyramid.from_frames / .select / .cat, OnDemandCorr)
    motion = motion_input(coords0, coords1, target)  # (E, 4, h, w), DROID's clamp to +-64
    states = model.empty_states(h, w, device)        # MotionStates (TPM), None when the TPM is off
    out = model.update(net_e, inp_e, corr, motion, ii, jj, states=states, sam_disps=disps, num_frames=N)
    #   out.net (E, 128, h, w)   new hidden states (keep per edge for the next update)
    #   out.delta (E, h, w, 2)   flow revision: target = coords1 + delta
    #   out.weight (E, h, w, 2)  confidence in (0, 1) (BA uses 0.001 * weight)
    #   out.eta (N, h, w)        inverse-depth damping per frame (DROID frontend passes 0.2 * eta + 1e-7)
    #   out.upmask (N, 576, h, w) convex-upsampling logits per frame
    #   (eta / upmask rows of frames without outgoing edges are 0); out.sources (U,) = unique(ii)
    #   out.states               MotionStates after this step (None without TPM): pass to the next update
    disps_up = model.upsample(disps, out.upmask)     # (N, 8h, 8w) convex 8x upsampling

Notes:

* ``ii``, ``jj`` are keyframe indices (long) into the frontend's buffer; ``net_e`` / ``inp_e`` are
  per-edge (``feats.net[ii]`` / ``feats.inp[ii]``, DROID's convention: ``inp_e`` must be the
  source frame's context, identical for edges sharing a source).
* Edges are processed in temporal order (sorted by ``(ii, jj)`` internally) and returned in the
  caller's order: permuting the edge list permutes the outputs, bit for bit on CPU. On CUDA the
  per-source means (:func:`stvo.net.update.scatter_mean`, ``index_add``) use atomic adds, so the
  outputs agree only to float rounding there, unless ``torch.use_deterministic_algorithms(True)``
  (deterministic ``index_add``; with ``torch.backends.cudnn.benchmark`` off) is set.
* Without autograd (inference) the GRU computes the context's share of its gate convolutions once
  per source frame (:meth:`stvo.net.update.ConvGRU.forward_shared`, the same function to float
  rounding); with autograd (training) it runs on the per-edge copies (:meth:`ConvGRU.forward`).
* ``sam_disps`` ``(N, h, w)`` (required when the SAM is on) is the inverse depth per keyframe the
  SAM attends with: the current BA inverse depth (``config.sam_depth == "ba"``) or an external one
  (``"external"``; see :func:`stvo.net.sam.depth_to_sam_disp` for metric depth maps). The attention
  is computed once per source frame, ``(U, hw, hw)``, never per edge.
* TPM motion states live per keyframe index in :class:`MotionStates`: keep ``out.states`` across
  updates and keyframes; when keyframe ``k`` is removed call ``states = states.remove(k)`` (later
  indices shift down, as DROID's buffer does); ``states.select(old_index_of_each_new_index)`` for
  any other re-indexing, ``states.reset(frames)`` to forget states. New keyframes start from the
  learned initial state automatically.

The training-time forward (:meth:`STVONet.forward`, DROID's ``DroidNet.forward``) runs
``num_steps`` update iterations, each followed by 2 dense-BA iterations
(:func:`stvo.geom.ba.dense_ba`), and returns per-iteration poses, upsampled inverse depths and
residuals for the losses.
"""
from __future__ import annotations

from contextlib import nullcontext
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from stvo.geom.ba import BAConfig, dense_ba
from stvo.geom.projective import reproject
from stvo.net.corr import CORR_LEVELS, CORR_RADIUS, CorrPyramid, OnDemandCorr, corr_channels, coords_grid
from stvo.net.extractor import BasicEncoder
from stvo.net.sam import SAMConfig, SpatialActivation
from stvo.net.tpm import MotionStates, TemporalPropagation, TPMConfig
from stvo.net.update import CONTEXT_DIM, HIDDEN_DIM, MOTION_CLAMP, UpdateBlock
from stvo.net.upsample import upsample_disp

FEATURE_DIM = 128  # DROID: fnet output
IMAGENET_MEAN = (0.485, 0.456, 0.406)  # DROID: RGB normalisation after /255
IMAGENET_STD = (0.229, 0.224, 0.225)
PIXEL_MAX = 255.0
SAM_DEPTH_SOURCES = ("ba", "external")
TRAIN_BA_ITERS = 2  # DROID: 2 BA iterations after every update in training
TRAIN_FIXED_POSES = 2  # DROID: the first 2 poses are fixed in training (fixedp)
TRAIN_STEPS = 12  # DROID DroidNet.forward default num_steps (train.py uses 15)
TRAIN_MAX_DISP = 10.0  # DROID training BA: inverse depths above 10 are reset


@dataclass
class STVOConfig:
    """Network configuration. ``tpm=False, sam=False`` is DROID-VO."""

    tpm: bool = True  # Temporal Propagation Module on/off
    sam: bool = True  # Spatial Activation Module on/off
    sam_depth: str = "ba"  # SAM depth source: "ba" (BA inverse depth) or "external" (given per frame)
    tpm_config: TPMConfig = field(default_factory=TPMConfig)
    sam_config: SAMConfig = field(default_factory=SAMConfig)
    corr_levels: int = CORR_LEVELS  # DROID: 4
    corr_radius: int = CORR_RADIUS  # DROID: 3

    def __post_init__(self) -> None:
        if self.sam_depth not in SAM_DEPTH_SOURCES:
            raise ValueError(f"sam_depth must be one of {SAM_DEPTH_SOURCES}, got '{self.sam_depth}'")
        if isinstance(self.tpm_config, dict):
            self.tpm_config = TPMConfig(**self.tpm_config)
        if isinstance(self.sam_config, dict):
            self.sam_config = SAMConfig(**self.sam_config)

    @classmethod
    def droid_vo(cls) -> "STVOConfig":
        """The baseline: both modules off."""
        return cls(tpm=False, sam=False)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "STVOConfig":
        return cls(**d)


@dataclass
class Features:
    """Per-frame encoder outputs at 1/8 resolution."""

    fmaps: torch.Tensor  # (N, 128, h, w) matching features
    net: torch.Tensor  # (N, 128, h, w) initial GRU hidden state (tanh)
    inp: torch.Tensor  # (N, 128, h, w) context input (relu)


@dataclass
class UpdateOutput:
    """Result of one update step (edges in the caller's order)."""

    net: torch.Tensor  # (E, 128, h, w)
    delta: torch.Tensor  # (E, h, w, 2) flow revision (1/8 px)
    weight: torch.Tensor  # (E, h, w, 2) confidence in (0, 1)
    eta: torch.Tensor  # (N, h, w) BA damping per frame (0 for frames without outgoing edges)
    upmask: torch.Tensor  # (N, 576, h, w) convex-upsampling logits per frame (0 likewise)
    sources: torch.Tensor  # (U,) frames with outgoing edges (sorted)
    states: MotionStates | None  # TPM motion states after this step


@dataclass
class TrainOutput:
    """Per-iteration results of the training-time forward."""

    poses_cw: list  # num_steps x (N, 7|8)
    disps_up: list  # num_steps x (N, H, W) upsampled inverse depths
    residuals: list  # num_steps x (E, h, w, 2) valid * (target - coords1)
    disps: list  # num_steps x (N, h, w) BA inverse depths at 1/8 resolution
    ii: torch.Tensor  # (E,) edges, as given
    jj: torch.Tensor


def motion_input(coords0: torch.Tensor, coords1: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """DROID's flow-encoder input ``cat[coords1 - coords0, target - coords1]`` clamped to +-64.

    Args:
        coords0: ``(h, w, 2)`` or ``(E, h, w, 2)`` pixel grid.
        coords1: ``(E, h, w, 2)`` current reprojection.
        target: ``(E, h, w, 2)`` current flow target.
    Returns:
        ``(E, 4, h, w)``.
    """
    m = torch.cat([coords1 - coords0, target - coords1], dim=-1)
    return m.permute(0, 3, 1, 2).clamp(-MOTION_CLAMP, MOTION_CLAMP).contiguous()


class _EdgeCorr:
    """Correlation of a frame window, callable as ``corr_fn(coords1, ii, jj)``."""

    def __init__(self, fmaps: torch.Tensor, levels: int, radius: int, memory_light: bool) -> None:
        self.fmaps, self.levels, self.radius = fmaps, levels, radius
        self.on_demand = OnDemandCorr(fmaps, levels, radius) if memory_light else None
        self._pyr: CorrPyramid | None = None  # pyramid of the last edge set (rebuilt when it changes)
        self._ii: torch.Tensor | None = None
        self._jj: torch.Tensor | None = None

    def __call__(self, coords: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor) -> torch.Tensor:
        if self.on_demand is not None:
            return self.on_demand(coords, ii, jj)
        same = self._pyr is not None and self._ii.shape == ii.shape and torch.equal(self._ii, ii) and torch.equal(self._jj, jj)
        if not same:
            self._pyr = CorrPyramid.from_frames(self.fmaps, ii, jj, num_levels=self.levels, radius=self.radius)
            self._ii, self._jj = ii.clone(), jj.clone()
        return self._pyr(coords)


class STVONet(nn.Module):
    """DROID-VO network + TPM + SAM.

    Args:
        config: :class:`STVOConfig` (default: both modules on).

    Parameters: ``fnet.*``, ``cnet.*``, ``update.*`` (DROID's keys), ``update.tpm.*`` (TPM),
    ``sam.*`` (SAM).
    """

    def __init__(self, config: STVOConfig | None = None) -> None:
        super().__init__()
        self.config = config or STVOConfig()
        self.fnet = BasicEncoder(output_dim=FEATURE_DIM, norm="instance")
        self.cnet = BasicEncoder(output_dim=HIDDEN_DIM + CONTEXT_DIM, norm="none")
        # registered as "update" (DROID's key prefix); the attribute name is taken by the method update()
        self._modules["update"] = UpdateBlock(corr_channels(self.config.corr_levels, self.config.corr_radius))
        if self.config.tpm:
            self.update_block.tpm = TemporalPropagation(self.config.tpm_config)
        self.sam = SpatialActivation(self.config.sam_config) if self.config.sam else None
        mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
        self.register_buffer("_mean", mean, persistent=False)
        self.register_buffer("_std", std, persistent=False)

    @property
    def update_block(self) -> UpdateBlock:
        """DROID's update operator (registered as submodule ``update``; the name is shadowed by :meth:`update`)."""
        return self._modules["update"]

    @property
    def tpm(self) -> TemporalPropagation | None:
        return getattr(self.update_block, "tpm", None)

    # ------------------------------------------------------------------------------------------
    def extract_features(self, images: torch.Tensor) -> Features:
        """Encode frames.

        Args:
            images: ``(N, 3, H, W)`` raw BGR images as float 0..255 (H, W multiples of 8).
        Returns:
            :class:`Features` at ``(h, w) = (H/8, W/8)``.
        """
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (N, 3, H, W) BGR, got {tuple(images.shape)}")
        x = images[:, [2, 1, 0]] / PIXEL_MAX
        x = (x - self._mean.to(x.dtype)) / self._std.to(x.dtype)
        fmaps = self.fnet(x)
        net, inp = self.cnet(x).split([HIDDEN_DIM, CONTEXT_DIM], dim=1)
        return Features(fmaps, torch.tanh(net), torch.relu(inp))

    def correlation(self, fmaps: torch.Tensor, memory_light: bool = False) -> _EdgeCorr:
        """Correlation function ``corr_fn(coords (E, h, w, 2), ii, jj) -> (E, 196, h, w)`` over frames ``fmaps (N, 128, h, w)``.

        ``memory_light=False`` builds DROID's all-pairs pyramid for the edge set (rebuilt when the
        edges change); ``True`` computes the same values on demand without the ``(hw)^2`` volume.
        """
        return _EdgeCorr(fmaps, self.config.corr_levels, self.config.corr_radius, memory_light)

    def empty_states(self, h: int, w: int, device=None, dtype=torch.float32) -> MotionStates | None:
        """An empty TPM state container (``None`` when the TPM is off)."""
        return None if self.tpm is None else self.tpm.empty_states(h, w, device=device, dtype=dtype)

    # ------------------------------------------------------------------------------------------
    def update(self, net: torch.Tensor, inp: torch.Tensor, corr: torch.Tensor, motion: torch.Tensor,
               ii: torch.Tensor, jj: torch.Tensor, *, states: MotionStates | None = None,
               sam_disps: torch.Tensor | None = None, num_frames: int | None = None) -> UpdateOutput:
        """One update step over all edges (vectorised, independent of the order of the edge list).

        Args:
            net: ``(E, 128, h, w)`` GRU hidden states.
            inp: ``(E, 128, h, w)`` context of each edge's source frame.
            corr: ``(E, 196, h, w)`` correlation lookup at ``coords1``.
            motion: ``(E, 4, h, w)`` :func:`motion_input`.
            ii, jj: ``(E,)`` long source / target frame indices (keyframe indices).
            states: TPM motion states (``None``: start from the initial state).
            sam_disps: ``(N, h, w)`` per-frame inverse depth for the SAM (required when SAM is on).
            num_frames: ``N`` for the dense ``eta`` / ``upmask`` (default ``max(ii, jj) + 1``).
        Returns:
            :class:`UpdateOutput`.
        """
        e, _, h, w = net.shape
        if e == 0 or ii.shape != (e,) or jj.shape != (e,):
            raise ValueError(f"update needs E >= 1 edges with ii, jj of shape (E,) = ({e},), got {tuple(ii.shape)}, {tuple(jj.shape)}")
        for name, t, c in (("inp", inp, CONTEXT_DIM), ("corr", corr, self.update_block.corr_encoder[0].in_channels), ("motion", motion, 4)):
            if t.shape != (e, c, h, w):
                raise ValueError(f"{name} must be (E, {c}, h, w) = {(e, c, h, w)}, got {tuple(t.shape)}")
        ii = ii.to(device=net.device, dtype=torch.long)
        jj = jj.to(device=net.device, dtype=torch.long)
        span = int(torch.maximum(ii.max(), jj.max())) + 1
        n = int(num_frames) if num_frames is not None else span
        if int(torch.minimum(ii.min(), jj.min())) < 0 or span > n:
            raise ValueError(f"edge indices must lie in [0, num_frames={n}), got range [{int(torch.minimum(ii.min(), jj.min()))}, {span - 1}]")
        # temporal ordering: edges sorted by source frame, then target (paper "Temporal Ordering")
        order = torch.argsort(ii * n + jj, stable=True)
        if not torch.equal(order, torch.arange(e, device=order.device)):
            net, inp, corr, motion, ii, jj = (t[order] for t in (net, inp, corr, motion, ii, jj))
        else:
            order = None
        sources, group, counts = torch.unique_consecutive(ii, return_inverse=True, return_counts=True)
        first = torch.cumsum(counts, 0) - counts

        ub = self.update_block
        feat = ub.corr_encoder(corr)
        flow_feat = ub.flow_encoder(motion)
        if self.tpm is not None:
            if states is None:
                states = self.empty_states(h, w, device=net.device, dtype=net.dtype)
            feat, states = self.tpm(feat, motion[:, :2], ii, jj, states, group, sources)
        if self.sam is not None:
            if sam_disps is None:
                raise ValueError("the SAM is on: pass sam_disps (N, h, w), the per-frame inverse depth")
            if sam_disps.dim() != 3 or tuple(sam_disps.shape[-2:]) != (h, w) or sam_disps.shape[0] <= int(sources.max()):
                raise ValueError(f"sam_disps must be (N, {h}, {w}) covering frame {int(sources.max())}, got {tuple(sam_disps.shape)}")
            rank = torch.arange(e, device=net.device) - first[group]
            # attention once per source frame; context per source frame, motion feature per edge
            ctx, feat = self.sam(sam_disps[sources].to(net.dtype), inp[first], feat, group, rank, counts)
        else:
            ctx = inp[first]  # DROID's convention: the edges of a source carry its context
        if torch.is_grad_enabled():
            net = ub.gru(net, ctx[group], feat, flow_feat)
        else:  # inference: the context's share of the gate convolutions once per source frame
            net = ub.gru.forward_shared(net, ctx, group, feat, flow_feat)
        delta = ub.delta(net).permute(0, 2, 3, 1)
        weight = ub.weight(net).permute(0, 2, 3, 1)
        eta_u, upmask_u = ub.agg(net, group, int(sources.shape[0]))
        eta = eta_u.new_zeros(n, h, w).index_copy(0, sources, eta_u)
        upmask = upmask_u.new_zeros(n, *upmask_u.shape[1:]).index_copy(0, sources, upmask_u)
        if order is not None:
            inv = torch.empty_like(order)
            inv[order] = torch.arange(e, device=order.device)
            net, delta, weight = net[inv], delta[inv], weight[inv]
        return UpdateOutput(net, delta.contiguous(), weight.contiguous(), eta, upmask, sources, states)

    @staticmethod
    def upsample(disps: torch.Tensor, upmask: torch.Tensor) -> torch.Tensor:
        """Convex 8x upsampling ``(N, h, w), (N, 576, h, w) -> (N, 8h, 8w)``."""
        return upsample_disp(disps, upmask)

    # ------------------------------------------------------------------------------------------
    def forward(self, images: torch.Tensor, poses_cw: torch.Tensor, disps: torch.Tensor, intrinsics: torch.Tensor,
                ii: torch.Tensor, jj: torch.Tensor, *, num_steps: int = TRAIN_STEPS, fixedp: int = TRAIN_FIXED_POSES,
                ba_iters: int = TRAIN_BA_ITERS, sam_disps: torch.Tensor | None = None,
                memory_light: bool = False, ba_config=None, no_grad_steps: int = 0,
                amp_dtype: torch.dtype | None = None, warm_target: torch.Tensor | None = None,
                warm_ok: torch.Tensor | None = None) -> TrainOutput:
        """Training-time forward (DROID's ``DroidNet.forward``) on one clip.

        Per step: correlation at ``coords1``, update, ``target = coords1 + delta``, ``ba_iters``
        dense-BA iterations on poses ``[fixedp, N)`` and all inverse depths, reprojection. Poses,
        inverse depths and coordinates are detached at the start of each step (DROID); the GRU
        hidden state and the TPM motion states carry gradients across steps.

        Args:
            images: ``(N, 3, H, W)`` raw BGR 0..255 floats.
            poses_cw: ``(N, 7)`` initial world-to-camera poses (lie storage).
            disps: ``(N, h, w)`` initial inverse depths at 1/8 resolution.
            intrinsics: ``(N, 4)`` ``[fx, fy, cx, cy]`` at 1/8 resolution (``K / 8``).
            ii, jj: ``(E,)`` edges.
            num_steps: update iterations.
            fixedp: number of leading poses held fixed in BA.
            ba_iters: BA iterations per update.
            sam_disps: ``(N, h, w)`` external inverse depth for the SAM (``sam_depth="external"``);
                by default the SAM uses the current BA inverse depth.
            memory_light: use :class:`OnDemandCorr` instead of the all-pairs pyramid.
            ba_config: ``stvo.geom.ba.BAConfig``; default DROID's training BA (``max_disp=10``).
            no_grad_steps: truncated back-propagation: the first ``no_grad_steps`` of the
                ``num_steps`` iterations run without autograd (about a third of the cost of a step
                with its backward pass) and are not returned; only the remaining steps carry
                gradients and appear in the output lists.
            amp_dtype: run the encoders and the update operator under ``torch.autocast`` with this
                dtype (``torch.bfloat16`` / ``torch.float16``); the BA and the geometry always run
                in float32.
            warm_target: ``(E, h, w, 2)`` warm start (the VO's ``stvo.warm_start="dis"`` on every
                update): where ``warm_ok`` holds, every step looks up the correlation at this flow
                and revises it (``target = warm_target + delta``), with the induced flow in place
                of the previous target (motion input ``[warm - coords0, coords1 - warm]``: how far
                the current geometry is from it); elsewhere DROID's induced flow.
            warm_ok: ``(E, h, w)`` bool, the cells of ``warm_target`` to use (default: all).
        Returns:
            :class:`TrainOutput` (``num_steps - no_grad_steps`` entries per list).
        """
        if not 0 <= no_grad_steps < num_steps:
            raise ValueError(f"no_grad_steps must lie in [0, num_steps={num_steps}), got {no_grad_steps}")
        n = images.shape[0]
        h, w = images.shape[-2] // 8, images.shape[-1] // 8
        if disps.shape != (n, h, w):
            raise ValueError(f"disps must be (N, H/8, W/8) = {(n, h, w)}, got {tuple(disps.shape)}")
        if self.sam is not None and self.config.sam_depth == "external" and sam_disps is None:
            raise ValueError("sam_depth='external' needs sam_disps (N, h, w)")
        ii = ii.to(device=images.device, dtype=torch.long)
        jj = jj.to(device=images.device, dtype=torch.long)
        if ba_config is None:
            ba_config = BAConfig(max_disp=TRAIN_MAX_DISP)
        amp = (lambda: torch.autocast(images.device.type, dtype=amp_dtype)) if amp_dtype is not None else nullcontext
        with amp():
            feats = self.extract_features(images)
        feats = Features(*(t.float() for t in (feats.fmaps, feats.net, feats.inp)))
        net, inp = feats.net[ii], feats.inp[ii]
        corr_fn = self.correlation(feats.fmaps, memory_light=memory_light)
        coords0 = coords_grid(h, w, dtype=images.dtype, device=images.device)
        coords1 = reproject(poses_cw, disps, intrinsics, ii, jj).coords
        target = coords1.clone()
        states = self.empty_states(h, w, device=images.device, dtype=images.dtype)
        if warm_target is not None:
            warm_target = warm_target.to(device=images.device, dtype=coords1.dtype)
            use = (torch.ones(warm_target.shape[:3], dtype=torch.bool, device=images.device) if warm_ok is None
                   else warm_ok.to(device=images.device, dtype=torch.bool))[..., None]  # (E, h, w, 1)
        out_poses, out_disps, out_res, out_low = [], [], [], []
        for step in range(num_steps):
            poses_cw, disps = poses_cw.detach(), disps.detach()
            coords1, target = coords1.detach(), target.detach()
            look = coords1
            if warm_target is not None:  # the VO's start_coords with warm updates left on every edge
                look = torch.where(use, warm_target, coords1)
                target = torch.where(use, coords1, target)
            with torch.set_grad_enabled(torch.is_grad_enabled() and step >= no_grad_steps):
                corr = corr_fn(look, ii, jj)
                motion = motion_input(coords0, look, target)
                depth = sam_disps if (self.config.sam_depth == "external" and sam_disps is not None) else disps
                with amp():
                    out = self.update(net, inp, corr, motion, ii, jj, states=states, sam_disps=depth, num_frames=n)
                net, states = out.net.float(), out.states
                target = look + out.delta.float()
                poses_cw, disps = dense_ba(poses_cw, disps, intrinsics, target, out.weight.float(), out.eta.float(),
                                           ii, jj, fixedp, n, iters=ba_iters, config=ba_config)
                rep = reproject(poses_cw, disps, intrinsics, ii, jj)
                coords1 = rep.coords
            if step < no_grad_steps:
                continue
            out_poses.append(poses_cw)
            out_disps.append(upsample_disp(disps, out.upmask.float()))
            out_res.append(rep.valid.unsqueeze(-1) * (target - coords1))
            out_low.append(disps)
        return TrainOutput(out_poses, out_disps, out_res, out_low, ii, jj)

