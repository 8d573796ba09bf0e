"""Key-value store of numpy array dicts with bounded RAM: the most recent entries stay in memory,
older ones are written to a private temporary folder and read back on demand.

Used by both frontends and the KLT tracker (the dense frontend's pending frames and archived
keyframes, the sparse frontend's keyframe images, spilled track observations).
"""
from __future__ import annotations

import os
import shutil
import tempfile
from collections import OrderedDict
from typing import Any

import numpy as np


def _nbytes(arrays: dict[str, np.ndarray]) -> int:
    return int(sum(a.nbytes for a in arrays.values()))


class SpillStore:
    """Key-value store of numpy array dicts with bounded RAM (older entries go to disk).

    Args:
        keep_in_ram: number of most recently written entries kept in memory (``None``: no limit
            by number).
        prefix: name prefix of the temporary folder.
        ram_bytes: optional byte budget of the entries in memory: the oldest ones are written out
            while the rest exceed it, whatever their number (with ``keep_in_ram=None`` the store
            holds what fits in the budget: a short run never touches the disk).
    """

    def __init__(self, keep_in_ram: int | None = 32, prefix: str = "stvo-spill-", ram_bytes: int | None = None):
        self.keep_in_ram = None if keep_in_ram is None else max(int(keep_in_ram), 0)
        self.ram_bytes = None if ram_bytes is None else max(int(ram_bytes), 0)
        self._prefix = prefix
        self._ram: "OrderedDict[Any, dict[str, np.ndarray]]" = OrderedDict()
        self._ram_nbytes = 0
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
        self._ram_nbytes += _nbytes(self._ram[key])
        while self._ram and ((self.keep_in_ram is not None and len(self._ram) > self.keep_in_ram)
                             or (self.ram_bytes is not None and self._ram_nbytes > self.ram_bytes)):
            old_key, old = self._ram.popitem(last=False)
            self._ram_nbytes -= _nbytes(old)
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
            out = self._ram.pop(key)
            self._ram_nbytes -= _nbytes(out)
            return out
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
        self._ram_nbytes = 0
        self._disk.clear()
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def __del__(self) -> None:  # pragma: no cover - best effort cleanup
        try:
            self.close()
        except Exception:
            pass
