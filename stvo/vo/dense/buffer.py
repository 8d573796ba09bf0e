"""Bounded storage of the VO: the keyframe window, the keyframe archive and a disk spill.

Memory must not grow with the sequence length beyond what the output itself needs. Three stores:

* :class:`KeyframeWindow`: the keyframes still being optimised (a few tens), as device tensors
  (poses, inverse depths at 1/8, damping, confidence) plus each slot's matcher data, upsampling
  mask and the matcher's per-slot state, and the frame graph over the slots: the one owner of
  slot-indexed state (removal, archiving and rollback happen there).
* the archive (a list of :class:`ArchivedKeyframe`): keyframes that left the window, with the
  small per-keyframe results (pose, inverse depth at 1/8, confidence at 1/8) in RAM, and the
  large ones (image, upsampled inverse depth and confidence) in a :class:`SpillStore`.
* :class:`~stvo.vo.spill.SpillStore` (``stvo/vo/spill.py``, shared with the sparse frontend):
  :class:`PendingFrames` keeps the ordinary frames (:class:`PendingFrame`) in one.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from stvo.geom import lie
from stvo.vo.dense.graph import FactorGraph
from stvo.vo.spill import SpillStore


@dataclass
class PendingFrame:
    """An ordinary frame waiting for the trajectory filler (or, before initialisation, promotion).

    Attributes:
        frame_index: position in the input stream.
        timestamp: seconds.
        data: the matcher's frame data as numpy arrays (:meth:`Matcher.pack`).
        image: (H, W, 3) uint8 BGR, kept only while the frame may still become a keyframe
            (before initialisation), else None.
    """

    frame_index: int
    timestamp: float
    data: dict[str, np.ndarray]
    image: np.ndarray | None = None

    # keys of the spilled array dict besides the matcher's ("t:..." / "n:...", see Matcher.pack)
    _TIMESTAMP = "timestamp"
    _IMAGE = "image"

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {"m:" + k: v for k, v in self.data.items()}
        out[self._TIMESTAMP] = np.float64(self.timestamp)
        if self.image is not None:
            out[self._IMAGE] = self.image
        return out

    @classmethod
    def from_arrays(cls, frame_index: int, arrays: dict[str, np.ndarray]) -> "PendingFrame":
        data = {k[2:]: v for k, v in arrays.items() if k.startswith("m:")}
        image = arrays.get(cls._IMAGE)
        return cls(int(frame_index), float(arrays[cls._TIMESTAMP]), data, image)


class PendingFrames:
    """Frame index -> :class:`PendingFrame`, in a :class:`SpillStore` (bounded RAM)."""

    def __init__(self, keep_in_ram: int, prefix: str = "stvo-pending-"):
        self._store = SpillStore(keep_in_ram, prefix=prefix)

    def __len__(self) -> int:
        return len(self._store)

    def __contains__(self, frame_index: int) -> bool:
        return frame_index in self._store

    def keys(self) -> list[int]:
        return self._store.keys()

    @property
    def spilled(self) -> int:
        return self._store.spilled

    def put(self, frame: PendingFrame) -> None:
        self._store.put(frame.frame_index, frame.to_arrays())

    def pop(self, frame_index: int) -> PendingFrame:
        return PendingFrame.from_arrays(frame_index, self._store.pop(frame_index))

    def close(self) -> None:
        self._store.close()


@dataclass
class ArchivedKeyframe:
    """A keyframe that left the optimisation window (its values are final)."""

    timestamp: float
    frame_index: int
    pose_cw: np.ndarray  # (7,) float64 world-to-camera [t, q]
    disps: np.ndarray  # (h, w) float32 inverse depth at 1/8
    conf: np.ndarray  # (h, w) float32 confidence at 1/8


class SlotStates(Protocol):
    """A matcher's batched per-slot state (e.g. the network's TPM motion states), indexed by slot."""

    def __len__(self) -> int: ...

    def select(self, indices: torch.Tensor) -> "SlotStates": ...

    def remove(self, index: int) -> "SlotStates": ...


class KeyframeWindow:
    """The one owner of all slot-indexed VO state (DROID's ``DepthVideo`` plus its factor graph).

    Per slot: pose, inverse depth, damping ``eta``, confidence, intrinsics (device tensors),
    timestamp, frame index, matcher frame data, image, upsampling mask, and the matcher's batched
    per-slot state (:class:`SlotStates`, e.g. TPM motion states); plus the frame graph over the
    slots (:class:`~stvo.vo.dense.graph.FactorGraph`), whose edges are slot indices. Slots
    ``0..n-1`` are ordered by time. Removing a slot (:meth:`remove`), popping the oldest ones
    (:meth:`pop_oldest`, archiving) and rollback (:meth:`snapshot` / :meth:`restore`) update all
    of it here, so nothing else renumbers slots.

    Args:
        capacity: maximum number of slots.
        ht, wd: 1/8 resolution.
        intrinsics8: (4,) intrinsics at 1/8 resolution (DROID ``K / 8``).
        device: tensor device.
        max_factors: maximum number of active edges of the graph (DROID 48).
        default_eta: damping of a new slot until the matcher predicts one (the matcher's
            ``default_eta``).
        unique_inactive, readd_inactive: see :class:`~stvo.vo.dense.graph.FactorGraph`.
    """

    def __init__(self, capacity: int, ht: int, wd: int, intrinsics8: torch.Tensor, device: torch.device,
                 max_factors: int = 48, default_eta: float = 0.0, unique_inactive: bool = False,
                 readd_inactive: bool = True):
        self.capacity = capacity
        self.ht, self.wd = ht, wd
        self.device = device
        self.default_eta = float(default_eta)
        self.n = 0
        dt = torch.float32
        self.poses = lie.identity(capacity, dtype=dt, device=device)  # (C, 7) world-to-camera
        self.disps = torch.ones(capacity, ht, wd, dtype=dt, device=device)  # (C, h, w)
        self.eta = torch.zeros(capacity, ht, wd, dtype=dt, device=device)  # (C, h, w) damping
        self.conf = torch.zeros(capacity, ht, wd, dtype=dt, device=device)  # (C, h, w)
        self.intrinsics = intrinsics8.to(device, dt).reshape(1, 4).repeat(capacity, 1)  # (C, 4)
        self.timestamps: list[float] = []
        self.frame_index: list[int] = []
        self.data: list[dict] = []  # matcher data per slot
        self.images: list[np.ndarray] = []  # (H, W, 3) uint8 BGR per slot
        self.upmask: list[torch.Tensor | None] = []  # (576, h, w) convex upsampling mask per slot, or None
        self.slot_states: SlotStates | None = None  # matcher's batched per-slot state
        self.graph = FactorGraph(max_factors, device, unique_inactive=unique_inactive, readd_inactive=readd_inactive)

    def __len__(self) -> int:
        return self.n

    @property
    def full(self) -> bool:
        return self.n >= self.capacity

    def append(self, timestamp: float, frame_index: int, data: dict, image: np.ndarray,
               pose: torch.Tensor | None = None, disp: float | torch.Tensor | None = None) -> int:
        """Add a keyframe in the next slot; returns the slot index."""
        if self.full:
            raise RuntimeError("keyframe window full: archive old keyframes first")
        k = self.n
        self.poses[k] = pose if pose is not None else lie.identity(dtype=self.poses.dtype, device=self.device)
        self.disps[k] = disp if disp is not None else 1.0  # DROID: disps start at 1
        self.eta[k] = self.default_eta
        self.conf[k] = 0.0
        self.timestamps.append(float(timestamp))
        self.frame_index.append(int(frame_index))
        self.data.append(data)
        self.images.append(image)
        self.upmask.append(None)
        self.n += 1
        return k

    def apply_step(self, step: Any) -> None:
        """Store a matcher update's per-slot outputs (:class:`~stvo.vo.matchers.base.MatchStep`).

        ``eta`` / ``upmask`` of the slots ``eta_ix``, and the new :class:`SlotStates` when the
        step produced them.
        """
        if step.eta is not None:
            self.eta[step.eta_ix.to(self.device)] = step.eta
        if step.upmask is not None:
            for k, slot in enumerate(step.eta_ix.tolist()):
                self.upmask[slot] = step.upmask[k]
        if step.slot_states_updated:
            self.slot_states = step.slot_states

    def _lists(self) -> tuple[list, ...]:
        return self.timestamps, self.frame_index, self.data, self.images, self.upmask

    def _shift_tensors(self, start: int, by: int) -> None:
        """Move slots ``start+by..n-1`` to ``start..`` (tensors only)."""
        for name in ("poses", "disps", "eta", "conf", "intrinsics"):
            t = getattr(self, name)
            t[start:self.n - by] = t[start + by:self.n].clone()

    def remove(self, k: int) -> dict:
        """Delete slot ``k`` (and its edges; later slots move down); returns what it held."""
        out = self.slot(k)
        self._shift_tensors(k, 1)
        for lst in self._lists():
            del lst[k]
        self.n -= 1
        self.graph.remove_keyframe(k)
        if self.slot_states is not None and len(self.slot_states) > k:
            self.slot_states = self.slot_states.remove(k)
        return out

    def slot(self, k: int) -> dict:
        """Everything about slot ``k`` (tensors cloned)."""
        return dict(
            timestamp=self.timestamps[k], frame_index=self.frame_index[k], data=self.data[k],
            image=self.images[k], upmask=self.upmask[k], pose=self.poses[k].clone(),
            disps=self.disps[k].clone(), conf=self.conf[k].clone(),
        )

    def pop_oldest(self, count: int) -> list[dict]:
        """Remove the ``count`` oldest slots (and the edges touching them); returns them oldest first."""
        count = min(count, self.n)
        out = [self.slot(k) for k in range(count)]
        if count:
            self._shift_tensors(0, count)
            for lst in self._lists():
                del lst[:count]
            self.n -= count
        self.graph.shift(len(out))
        if self.slot_states is not None and count > 0:
            m = len(self.slot_states)
            self.slot_states = (self.slot_states.select(torch.arange(count, m, device=self.device))
                                if m > count else None)
        return out

    # -- rollback ---------------------------------------------------------------------------------
    def snapshot(self) -> dict:
        """Copy of everything (tensors cloned, lists copied, the graph's snapshot)."""
        return dict(
            n=self.n, poses=self.poses.clone(), disps=self.disps.clone(), eta=self.eta.clone(),
            conf=self.conf.clone(), intrinsics=self.intrinsics.clone(), timestamps=list(self.timestamps),
            frame_index=list(self.frame_index), data=list(self.data), images=list(self.images),
            upmask=list(self.upmask), slot_states=self.slot_states, graph=self.graph.snapshot(),
        )

    def restore(self, snap: dict) -> None:
        """Undo everything since :meth:`snapshot` (``snap`` is not reused)."""
        for k, v in snap.items():
            if k == "graph":
                self.graph.restore(v)
            else:
                setattr(self, k, v)

    def is_finite(self) -> bool:
        """True when poses and inverse depths of the filled slots are all finite."""
        n = self.n
        return bool(torch.isfinite(self.poses[:n]).all() and torch.isfinite(self.disps[:n]).all())
