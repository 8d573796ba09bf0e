"""Peak memory of this process, for the per-stage figures of run.json / map.json / the report."""
from __future__ import annotations

import platform
import resource


def peak_memory_mb() -> float:
    """Peak resident memory of this process so far, MiB (``getrusage``: Linux reports KiB, macOS bytes).

    It never decreases: in a process that runs several stages (``stvo-map all``) it is the peak up
    to the end of the current stage.
    """
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 1024.0 if platform.system() != "Darwin" else rss / 2**20
