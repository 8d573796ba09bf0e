"""The matcher interface: what the VO frontend needs from a correspondence source.

A matcher turns images into per-edge correspondence measurements for dense BA. The frontend owns
the frame graph and BA; a matcher owns how targets and weights are produced:

1. :meth:`Matcher.prepare` once per input frame (features, grey image, ...),
2. :meth:`Matcher.motion` for the motion filter (mean flow at 1/8 resolution from the last
   keyframe),
3. :meth:`Matcher.init_edges` when edges are added (correlation volumes, DIS flow, hidden state),
4. :meth:`Matcher.step` per update iteration: targets ``(E, h, w, 2)`` and weights
   ``(E, h, w, 2)`` in [0, 1] given the current reprojection ``coords1``,
5. :meth:`Matcher.upsample` for the full-resolution inverse depth of the output.

Coordinates are pixels of the 1/8 grid with DROID's convention: grid pixel ``u`` corresponds to
working-resolution pixel ``8 u`` (intrinsics ``K / 8``).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from stvo.geom.projective import FEATURE_DOWNSAMPLE

FrameData = dict  # per-frame matcher data (tensors / arrays), produced by Matcher.prepare
EdgeState = dict  # per-edge tensors with leading dimension E


@dataclass
class MatchStep:
    """Output of one matcher update.

    Attributes:
        targets: (E, h, w, 2) target coordinates of each edge's source pixels in frame ``jj``.
        weights: (E, h, w, 2) per-component confidences in [0, 1].
        state: the edges' new matcher state.
        eta: (U, h, w) inverse-depth damping for the source frames ``eta_ix`` (None: constant).
        eta_ix: (U,) slots of ``eta``.
        upmask: (U, 576, h, w) convex upsampling masks for the slots ``eta_ix`` (None: bilinear).
        slot_states: the window's new per-slot matcher state (e.g. TPM motion states) when
            ``slot_states_updated``; the window stores it (:meth:`KeyframeWindow.apply_step`).
    """

    targets: torch.Tensor
    weights: torch.Tensor
    state: EdgeState
    eta: torch.Tensor | None = None
    eta_ix: torch.Tensor | None = None
    upmask: torch.Tensor | None = None
    slot_states: object | None = None
    slot_states_updated: bool = False


@dataclass(frozen=True)
class FrontendSchedule:
    """Matcher-specific steps of the frontend's schedule (the learned matcher needs none: DROID's).

    Matchers that compute correspondences once per edge (``dis``) need a good estimate before an
    edge is built, because its flow search starts from the flow the estimate induces.
    """

    # Initialisation first optimises over the consecutive edges alone (their flows were tracked
    # frame by frame), then adds the longer neighbourhood edges with induced-flow hints.
    init_consecutive_first: bool = False
    # Motion-only updates aligning a new keyframe on the edge from the previous keyframe before
    # its other edges are built (0: none).
    prealign_iters: int = 0


class Matcher(ABC):
    """Base class of the correspondence sources (``dis``, ``stvo``)."""

    name: str = "base"
    #: constant damping used when :meth:`step` returns no ``eta``
    default_eta: float = 0.0
    #: matcher-specific frontend steps (:class:`FrontendSchedule`)
    schedule: FrontendSchedule = FrontendSchedule()

    def __init__(self, device: torch.device | str = "cpu"):
        self.device = torch.device(device)

    @abstractmethod
    def prepare(self, image: np.ndarray, frame_index: int) -> FrameData:
        """Per-frame data from a BGR uint8 image ``(H, W, 3)`` (H, W multiples of 8)."""

    @abstractmethod
    def motion(self, ref: FrameData, new: FrameData) -> float:
        """Mean flow magnitude (1/8 pixels) from ``ref`` to ``new`` (DROID's motion filter)."""

    @abstractmethod
    def init_edges(self, data: Sequence[FrameData], ii: torch.Tensor, jj: torch.Tensor,
                   init_flow: torch.Tensor | None = None, fresh: int | None = None) -> EdgeState:
        """Per-edge state of new edges ``(ii, jj) (E,)``, indices into ``data`` (per-slot data).

        Args:
            init_flow: (E, h, w, 2) flow at 1/8 induced by the current poses and depths (a hint
                that matchers may use to initialise their search), or None.
            fresh: slot whose inverse depth is only initialised (the newest keyframe), or None.
        """

    @abstractmethod
    def step(self, state: EdgeState, data: Sequence[FrameData], ii: torch.Tensor, jj: torch.Tensor,
             coords1: torch.Tensor, valid: torch.Tensor, *, disps: torch.Tensor | None = None,
             target_prev: torch.Tensor | None = None, temporal: bool = True,
             slot_states: object | None = None) -> MatchStep:
        """One update: targets and weights given the current reprojection.

        Args:
            state: the edges' state (from :meth:`init_edges` or the last :meth:`step`).
            data: per-slot frame data.
            ii, jj: (E,) edges.
            coords1: (E, h, w, 2) current reprojection of frame ``ii``'s grid into ``jj``.
            valid: (E, h, w) 1 where both depths are valid.
            disps: (N, h, w) current inverse depths of the slots.
            target_prev: (E, h, w, 2) the edges' targets before this update.
            temporal: this update belongs to the frontend's stream (False: the filler's graph).
            slot_states: the window's per-slot matcher state (:attr:`MatchStep.slot_states` of
                the last temporal update), or None.
        """

    def upsample(self, disps: torch.Tensor, upmask: torch.Tensor | None = None) -> torch.Tensor:
        """Inverse depth at the working resolution: ``(K, h, w) -> (K, 8h, 8w)``.

        Default: bilinear interpolation consistent with the ``K / 8`` convention
        (:func:`upsample_bilinear8`); network matchers override this with convex upsampling
        using their ``upmask`` (K, 576, h, w).
        """
        return upsample_bilinear8(disps)

    # -- storage of per-frame data (pending frames are spilled to disk as numpy arrays) ------------
    def pack(self, data: FrameData) -> dict[str, np.ndarray]:
        """Frame data as numpy arrays (tensor keys prefixed ``t:``, others ``n:``)."""
        out = {}
        for k, v in data.items():
            if isinstance(v, torch.Tensor):
                out["t:" + k] = v.detach().cpu().numpy()
            else:
                out["n:" + k] = np.asarray(v)
        return out

    def unpack(self, arrays: dict[str, np.ndarray], device: torch.device | str | None = None) -> FrameData:
        """Inverse of :meth:`pack`."""
        out: FrameData = {}
        for k, v in arrays.items():
            if k.startswith("t:"):
                out[k[2:]] = torch.from_numpy(np.array(v)).to(device or self.device)
            elif k.startswith("n:"):
                out[k[2:]] = v.item() if np.ndim(v) == 0 else np.asarray(v)
        return out

    def promote(self, arrays: dict[str, np.ndarray], image: np.ndarray | None, frame_index: int,
                device: torch.device | str | None = None) -> FrameData:
        """The full keyframe data of a pending frame (``arrays`` from :meth:`pack`, its BGR ``image``)
        that becomes a keyframe after all (a late initialisation). Default: :meth:`unpack`, for
        matchers whose :meth:`pack` keeps everything a keyframe slot needs."""
        return self.unpack(arrays, device)

    def on_keyframe(self, data: FrameData) -> None:
        """Notification: the frame with ``data`` was accepted as a keyframe (default: nothing)."""

    def select_state(self, state: EdgeState, mask: torch.Tensor) -> EdgeState:
        """State of a subset of edges (``mask`` (E,) bool)."""
        return {k: v[mask.to(v.device)] for k, v in state.items()}


def pool8(x: torch.Tensor) -> torch.Tensor:
    """Sum over 9x9 windows centred on working pixels ``8u``: ``(B, C, H, W) -> (B, C, H/8, W/8)``.

    Zero padding outside the image; divide two pooled quantities to get weighted averages.
    """
    f = FEATURE_DOWNSAMPLE
    return F.avg_pool2d(x, kernel_size=f + 1, stride=f, padding=f // 2, count_include_pad=True) * float((f + 1) ** 2)


def upsample_bilinear8(x: torch.Tensor) -> torch.Tensor:
    """Bilinear ``(K, h, w) -> (K, 8h, 8w)``; working pixel ``x`` reads grid position ``x / 8``.

    Positions beyond the last grid pixel repeat the border value.
    """
    K, h, w = x.shape
    f = FEATURE_DOWNSAMPLE
    H, W = h * f, w * f
    ys = torch.arange(H, device=x.device, dtype=x.dtype) / f
    xs = torch.arange(W, device=x.device, dtype=x.dtype) / f
    gx = 2.0 * xs / max(w - 1, 1) - 1.0
    gy = 2.0 * ys / max(h - 1, 1) - 1.0
    grid = torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1)  # (H, W, 2) as (x, y)
    out = F.grid_sample(x[:, None], grid[None].expand(K, H, W, 2), mode="bilinear",
                        padding_mode="border", align_corners=True)
    return out[:, 0]
