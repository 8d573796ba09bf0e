"""Temporal Propagation Module (TPM, paper section "Temporal Propagation Module").

Per source keyframe ``m`` a motion state ``m_m`` ``(D_m, h, w)`` at 1/8 resolution is kept across
update iterations and across new keyframes (:class:`MotionStates`, keyed by keyframe index, carried
by the VO frontend). In each update iteration, for every edge ``(m, n)``:

1. ``M_{m->n} = Warp(m_m; f_mn)``: bilinear sampling of ``m_m`` at the edge's current
   correspondence ``coords1 = coords0 + f_mn`` (zero outside the image). This is the paper's
   literal ``Warp(m_m; f_{m->n})`` (docs/stvo_design.md).
2. ``M_T = cat[m_m, M_{m->n}, m_n]`` ``(3 D_m)``.
3. ``TemporalEncoder`` (two 3x3 convs) on ``cat[F_corr, M_T]`` gives the motion feature ``F_motion``
   (fed to the GRU in place of ``F_corr``) and a local state ``m_{m->n}`` per edge.
4. ``m_m <- mean over the edges of E_m of m_{m->n}`` (the Source Edge Set of frame m), vectorised
   with ``index_add``.

Design decisions (the paper leaves them open; see docs/stvo_design.md):

* The motion feature is a residual ``F_motion = F_corr + dF`` whose ``dF`` output rows of the second
  conv are zero-initialised: with DROID weights the GRU sees exactly DROID's corr feature. The
  zero rows receive gradient themselves; the layers before them do once they are non-zero (after
  the first optimiser step).
* The initial state ``m^0`` is a learned per-channel vector (zeros at init), i.e. deterministic
  (the paper's random init would make inference non-deterministic).
* The paper also feeds ``M_T`` itself to the GRU. Here the GRU keeps DROID's 320 input channels
  (so ``droid.pth`` loads unchanged) and ``M_T`` reaches it through ``F_motion``, which replaces the
  corr feature (docs/stvo_design.md).
* The local state goes through ``tanh`` so that states stay bounded over long sequences.
* Edges are processed in temporal order (sorted by source, then target, see ``STVONet.update``),
  so results do not depend on the order of the edge list.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from stvo.geom.projective import sample_at_pixels
from stvo.net.update import CORR_FEATURE_DIM, cat_features, scatter_mean


@dataclass
class TPMConfig:
    """Temporal Propagation Module sizes."""

    state_dim: int = 32  # D_m: motion state channels (paper leaves it open; a quarter of the corr feature)
    hidden_dim: int = 96  # TemporalEncoder hidden channels (with D_m = 32: ~15% of the base update FLOPs)


def warp_bilinear(x: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Bilinear sampling at pixel coordinates (pixel centres at integers), zero outside: the
    paper's ``Warp`` (:func:`stvo.geom.projective.sample_at_pixels`).

    Args:
        x: ``(E, C, h, w)`` maps to sample.
        coords: ``(E, h', w', 2)`` sampling positions (x, y) in pixels of ``x``.
    Returns:
        ``(E, C, h', w')``.
    """
    return sample_at_pixels(x, coords, "bilinear")


@dataclass
class MotionStates:
    """Motion states of the TPM, one per keyframe index (the VO frontend's buffer index).

    Immutable in use: methods return a new object (so autograd can flow through states in
    training). Indices never written read as the learned initial state.

    Attributes:
        data: ``(N, D_m, h, w)`` states (rows with ``known == False`` are unused).
        known: ``(N,)`` bool, which indices hold a state.

    Example:
        >>> s = MotionStates.empty(64, 30, 40)
        >>> s = s.write(torch.tensor([0, 2]), torch.ones(2, 64, 30, 40))
        >>> s.known.tolist()
        [True, False, True]
        >>> s.remove(1).known.tolist()       # keyframe 1 removed, later keyframes shift down
        [True, True]
    """

    data: torch.Tensor
    known: torch.Tensor

    @classmethod
    def empty(cls, dim: int, h: int, w: int, *, device=None, dtype: torch.dtype = torch.float32) -> "MotionStates":
        """No state yet, for maps of ``h x w`` with ``dim`` channels."""
        return cls(torch.zeros(0, dim, h, w, device=device, dtype=dtype), torch.zeros(0, dtype=torch.bool, device=device))

    def __len__(self) -> int:
        return int(self.data.shape[0])

    @property
    def dim(self) -> int:
        return int(self.data.shape[1])

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.data.shape[2]), int(self.data.shape[3])

    def grow(self, size: int) -> "MotionStates":
        """Capacity at least ``size`` (new indices unknown)."""
        n = len(self)
        if size <= n:
            return self
        pad = self.data.new_zeros((size - n, *self.data.shape[1:]))
        return MotionStates(torch.cat([self.data, pad]), torch.cat([self.known, self.known.new_zeros(size - n)]))

    def add_keyframes(self, count: int = 1) -> "MotionStates":
        """Append ``count`` keyframe slots without a state (they read as the initial state)."""
        return self.grow(len(self) + int(count))

    def read(self, frames: torch.Tensor, init_state: torch.Tensor) -> torch.Tensor:
        """States of ``frames``.

        Args:
            frames: ``(K,)`` long keyframe indices.
            init_state: ``(D_m,)`` value of indices without a state.
        Returns:
            ``(K, D_m, h, w)``.
        """
        s = self.grow(int(frames.max()) + 1) if frames.numel() else self
        known = s.known[frames].view(-1, 1, 1, 1)
        init = init_state.to(s.data.dtype).view(1, -1, 1, 1).expand(frames.shape[0], -1, *s.hw)
        return torch.where(known, s.data[frames], init)

    def write(self, frames: torch.Tensor, values: torch.Tensor) -> "MotionStates":
        """New container with ``values (U, D_m, h, w)`` stored at distinct indices ``frames (U,)``."""
        s = self.grow(int(frames.max()) + 1) if frames.numel() else self
        data = s.data.index_copy(0, frames, values.to(s.data.dtype))
        known = s.known.index_fill(0, frames, True)
        return MotionStates(data, known)

    def select(self, indices: torch.Tensor) -> "MotionStates":
        """Re-index: new index ``k`` holds the old state of ``indices[k]`` (``-1`` = no state)."""
        s = self.grow(int(indices.max()) + 1) if indices.numel() else self
        valid = indices >= 0
        idx = indices.clamp(min=0)
        return MotionStates(s.data[idx], s.known[idx] & valid)

    def remove(self, index: int) -> "MotionStates":
        """Drop keyframe ``index``; later keyframes move down by one (DROID's ``rm_keyframe``)."""
        keep = torch.arange(len(self), device=self.data.device)
        keep = keep[keep != index]
        return MotionStates(self.data[keep], self.known[keep])

    def reset(self, frames: torch.Tensor) -> "MotionStates":
        """Forget the states of ``frames`` (they read as the initial state again)."""
        s = self.grow(int(frames.max()) + 1) if frames.numel() else self
        return MotionStates(s.data, s.known.index_fill(0, frames, False))

    def detach(self) -> "MotionStates":
        return MotionStates(self.data.detach(), self.known)

    def to(self, device=None, dtype: torch.dtype | None = None) -> "MotionStates":
        return MotionStates(self.data.to(device=device, dtype=dtype or self.data.dtype), self.known.to(device))


class TemporalEncoder(nn.Module):
    """Two 3x3 convs on ``cat[F_corr, M_T]`` -> (``F_motion``, local state).

    Args:
        corr_dim: channels of ``F_corr`` (128).
        state_dim: ``D_m``.
        hidden_dim: hidden channels.
    """

    def __init__(self, corr_dim: int = CORR_FEATURE_DIM, state_dim: int = 32, hidden_dim: int = 96) -> None:
        super().__init__()
        self.corr_dim = corr_dim
        self.conv1 = nn.Conv2d(corr_dim + 3 * state_dim, hidden_dim, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden_dim, corr_dim + state_dim, 3, padding=1)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Default conv init, then zero the ``dF`` rows (TPM starts as the identity on ``F_corr``)."""
        self.conv1.reset_parameters()
        self.conv2.reset_parameters()
        with torch.no_grad():
            self.conv2.weight[: self.corr_dim].zero_()
            self.conv2.bias[: self.corr_dim].zero_()

    def forward(self, corr_feat: torch.Tensor, motion_state: torch.Tensor):
        """Args:
            corr_feat: ``(E, 128, h, w)``.
            motion_state: ``(E, 3 D_m, h, w)`` temporal motion state ``M_T``.
        Returns:
            ``F_motion (E, 128, h, w)``, local state ``(E, D_m, h, w)``.
        """
        x = torch.relu(self.conv1(cat_features([corr_feat, motion_state], dim=1)))
        x = self.conv2(x)
        return corr_feat + x[:, : self.corr_dim], torch.tanh(x[:, self.corr_dim:])


class TemporalPropagation(nn.Module):
    """The TPM (``update.tpm.*`` parameters): motion states, warping, TemporalEncoder, source mean."""

    def __init__(self, config: TPMConfig | None = None) -> None:
        super().__init__()
        self.config = config or TPMConfig()
        self.init_state = nn.Parameter(torch.zeros(self.config.state_dim))  # m^0 (deterministic, learned)
        self.encoder = TemporalEncoder(CORR_FEATURE_DIM, self.config.state_dim, self.config.hidden_dim)

    def empty_states(self, h: int, w: int, device=None, dtype=torch.float32) -> MotionStates:
        """A container without states for ``h x w`` maps."""
        return MotionStates.empty(self.config.state_dim, h, w, device=device, dtype=dtype)

    def forward(self, corr_feat: torch.Tensor, flow: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor,
                states: MotionStates, group: torch.Tensor, sources: torch.Tensor):
        """One TPM step over all edges (vectorised).

        Args:
            corr_feat: ``(E, 128, h, w)`` correlation features.
            flow: ``(E, 2, h, w)`` current flow ``coords1 - coords0`` (x, y) of each edge.
            ii, jj: ``(E,)`` source / target keyframe indices.
            states: motion states before this iteration.
            group: ``(E,)`` index of ``ii[e]`` in ``sources``.
            sources: ``(U,)`` distinct source keyframes.
        Returns:
            ``F_motion (E, 128, h, w)`` and the new :class:`MotionStates` (sources updated).
        """
        e, _, h, w = corr_feat.shape
        if states.hw != (h, w) or states.dim != self.config.state_dim:
            raise ValueError(f"motion states are {states.dim}x{states.hw}, expected {self.config.state_dim}x{(h, w)}")
        m_src = states.read(ii, self.init_state)
        m_tgt = states.read(jj, self.init_state)
        ys, xs = torch.meshgrid(torch.arange(h, device=flow.device, dtype=flow.dtype),
                                torch.arange(w, device=flow.device, dtype=flow.dtype), indexing="ij")
        coords1 = torch.stack([xs + flow[:, 0], ys + flow[:, 1]], dim=-1)  # (E, h, w, 2)
        warped = warp_bilinear(m_src, coords1)
        motion, local = self.encoder(corr_feat, torch.cat([m_src, warped, m_tgt], dim=1))
        new = scatter_mean(local, group, int(sources.shape[0]))
        return motion, states.write(sources, new)
