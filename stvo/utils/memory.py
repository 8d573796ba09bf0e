"""Peak memory of this process, for the per-stage figures of run.json / map.json / the report."""
from __future__ import annotations

import platform
import resource
from pathlib import Path

# Linux: the high-water mark of this process's resident set (kB), reset when a process execs.
# getrusage's ru_maxrss is not: a child started from a large parent (fork + exec) reports the
# parent's peak (measured: a VO run started by the training-and-ablation script read 1,526 MB for
# the dis matcher, the parent's size), so it is only the fallback.
_PROC_STATUS = Path("/proc/self/status")
_HWM_KEY = "VmHWM:"


def _vm_hwm_mb() -> float | None:
    try:
        for line in _PROC_STATUS.read_text().splitlines():
            if line.startswith(_HWM_KEY):
                return float(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def peak_memory_mb() -> float:
    """Peak resident memory of this process so far, MiB (Linux ``VmHWM``; elsewhere ``getrusage``:
    macOS reports bytes, other systems KiB).

    It never decreases (to within the kernel's batching of RSS counters, < 1 MiB): in a process that runs several stages (``stvo-map all``) it is the peak up
    to the end of the current stage.
    """
    hwm = _vm_hwm_mb()
    if hwm is not None:
        return hwm
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 1024.0 if platform.system() != "Darwin" else rss / 2**20
