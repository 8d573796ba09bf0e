"""Bounded storage of the VO: the keyframe window, the keyframe archive and a disk spill.

Memory must not grow with the sequence length beyond what the output itself needs. Three stores:

* :class:`KeyframeWindow`: the keyframes still being optimised (a few tens), as device tensors
  (poses, inverse depths at 1/8, damping, confidence) plus each slot's matcher data.
* the archive (a list of :class:`ArchivedKeyframe`): keyframes that left the window, with the
  small per-keyframe results (pose, inverse depth at 1/8, confidence at 1/8) in RAM, and the
  large ones (image, upsampled inverse depth and confidence) in a :class:`SpillStore`.
* :class:`SpillStore`: key -> dict of numpy arrays; the most recent ``keep_in_ram`` entries stay
  in memory, older ones are written to a private temporary folder and read back on demand.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from stvo.geom import lie


class SpillStore:
    """Key-value store of numpy array dicts with bounded RAM (older entries go to disk).

    Args:
        keep_in_ram: number of most recently written entries kept in memory.
        prefix: name prefix of the temporary folder.
    """

    def __init__(self, keep_in_ram: int = 32, prefix: str = "stvo-spill-"):
        self.keep_in_ram = max(int(keep_in_ram), 0)
        self._prefix = prefix
        self._ram: "OrderedDict[Any, dict[str, np.ndarray]]" = OrderedDict()
        self._disk: dict[Any, str] = {}
        self._dir: str | None = None
        self._count = 0

    def __len__(self) -> int:
        return len(self._ram) + len(self._disk)

    def __contains__(self, key: Any) -> bool:
        return key in self._ram or key in self._disk

    def keys(self) -> list:
        return list(self._disk) + list(self._ram)

    @property
    def spilled(self) -> int:
        """Number of entries currently on disk."""
        return len(self._disk)

    def put(self, key: Any, arrays: dict[str, np.ndarray]) -> None:
        """Store ``arrays`` under ``key`` (replacing an older entry)."""
        self.pop(key, None)
        self._ram[key] = {k: np.asarray(v) for k, v in arrays.items()}
        while len(self._ram) > self.keep_in_ram:
            old_key, old = self._ram.popitem(last=False)
            self._spill(old_key, old)

    def _spill(self, key: Any, arrays: dict[str, np.ndarray]) -> None:
        if self._dir is None:
            self._dir = tempfile.mkdtemp(prefix=self._prefix)
        path = os.path.join(self._dir, f"{self._count:08d}.npz")
        self._count += 1
        np.savez(path, **arrays)
        self._disk[key] = path

    def get(self, key: Any) -> dict[str, np.ndarray]:
        """The arrays stored under ``key`` (KeyError when absent)."""
        if key in self._ram:
            return self._ram[key]
        path = self._disk[key]
        with np.load(path) as z:
            return {k: z[k] for k in z.files}

    def pop(self, key: Any, default: Any = KeyError) -> Any:
        """Remove and return the entry (``default`` when absent, KeyError if no default)."""
        if key in self._ram:
            return self._ram.pop(key)
        if key in self._disk:
            out = self.get(key)
            os.remove(self._disk.pop(key))
            return out
        if default is KeyError:
            raise KeyError(key)
        return default

    def close(self) -> None:
        """Delete everything, including the temporary folder."""
        self._ram.clear()
        self._disk.clear()
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def __del__(self) -> None:  # pragma: no cover - best effort cleanup
        try:
            self.close()
        except Exception:
            pass


@dataclass
class ArchivedKeyframe:
    """A keyframe that left the optimisation window (its values are final)."""

    timestamp: float
    frame_index: int
    pose_cw: np.ndarray  # (7,) float64 world-to-camera [t, q]
    disps: np.ndarray  # (h, w) float32 inverse depth at 1/8
    conf: np.ndarray  # (h, w) float32 confidence at 1/8


class KeyframeWindow:
    """The keyframes being optimised: fixed-capacity device tensors plus per-slot lists.

    Slots ``0..n-1`` are ordered by time. Removing a slot (keyframe removal) or popping the
    oldest ones (archiving) shifts the others down, as DROID's ``counter`` arithmetic does.

    Args:
        capacity: maximum number of slots.
        ht, wd: 1/8 resolution.
        intrinsics8: (4,) intrinsics at 1/8 resolution (DROID ``K / 8``).
        device: tensor device.
    """

    def __init__(self, capacity: int, ht: int, wd: int, intrinsics8: torch.Tensor, device: torch.device):
        self.capacity = capacity
        self.ht, self.wd = ht, wd
        self.device = device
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
        self.extra: list[dict] = []  # matcher per-slot extras (e.g. the network's upsampling mask)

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
        self.eta[k] = 0.0
        self.conf[k] = 0.0
        self.timestamps.append(float(timestamp))
        self.frame_index.append(int(frame_index))
        self.data.append(data)
        self.images.append(image)
        self.extra.append({})
        self.n += 1
        return k

    def _shift_tensors(self, start: int, by: int) -> None:
        """Move slots ``start+by..n-1`` to ``start..`` (tensors only)."""
        for name in ("poses", "disps", "eta", "conf", "intrinsics"):
            t = getattr(self, name)
            t[start:self.n - by] = t[start + by:self.n].clone()

    def remove(self, k: int) -> dict:
        """Delete slot ``k``; returns what it held (for the trajectory filler)."""
        out = self.slot(k)
        self._shift_tensors(k, 1)
        for lst in (self.timestamps, self.frame_index, self.data, self.images, self.extra):
            del lst[k]
        self.n -= 1
        return out

    def slot(self, k: int) -> dict:
        """Everything about slot ``k`` (tensors cloned)."""
        return dict(
            timestamp=self.timestamps[k], frame_index=self.frame_index[k], data=self.data[k],
            image=self.images[k], extra=self.extra[k], pose=self.poses[k].clone(),
            disps=self.disps[k].clone(), conf=self.conf[k].clone(),
        )

    def pop_oldest(self, count: int) -> list[dict]:
        """Remove the ``count`` oldest slots; returns them oldest first."""
        count = min(count, self.n)
        out = [self.slot(k) for k in range(count)]
        if count:
            self._shift_tensors(0, count)
            for lst in (self.timestamps, self.frame_index, self.data, self.images, self.extra):
                del lst[:count]
            self.n -= count
        return out

    # -- rollback ---------------------------------------------------------------------------------
    def snapshot(self) -> dict:
        return dict(
            n=self.n, poses=self.poses.clone(), disps=self.disps.clone(), eta=self.eta.clone(),
            conf=self.conf.clone(), intrinsics=self.intrinsics.clone(), timestamps=list(self.timestamps),
            frame_index=list(self.frame_index), data=list(self.data), images=list(self.images),
            extra=[dict(e) for e in self.extra],
        )

    def restore(self, snap: dict) -> None:
        for k, v in snap.items():
            setattr(self, k, v)

    def is_finite(self) -> bool:
        """True when poses and inverse depths of the filled slots are all finite."""
        n = self.n
        return bool(torch.isfinite(self.poses[:n]).all() and torch.isfinite(self.disps[:n]).all())
