"""One BLAS thread for small dense algebra (the sparse frontend's point BA, PnP, triangulation).

numpy and scipy each bundle an OpenBLAS that starts one thread per core. On the sparse frontend's
matrices (a few hundred rows) a second BLAS thread gains nothing and its spinning takes the core
the KLT tracker (OpenCV's own threads) needs: on the 2-core benchmark machine, KITTI 07 frames
0-159 at stride 2 took 11.2 s of CPU with the default two BLAS threads and 5.5 s with one, at the
same wall time or less (docs/experiments.md). One thread also makes the floating-point results
independent of the machine's core count (BLAS splits sums differently per thread count).

Example:
    >>> with single_blas_thread():
    ...     result = point_ba(...)
"""
from __future__ import annotations

import contextlib
import sys

_CONTROLLER = None
# len(sys.modules) when _CONTROLLER was made: threadpoolctl sees only the libraries loaded by then,
# and an import later (faiss, OpenCV) can bring its own OpenBLAS, so a changed count makes it anew.
_MODULES_SEEN = -1


def single_blas_thread() -> contextlib.AbstractContextManager:
    """Context manager limiting every loaded BLAS library to one thread (restored on exit); a no-op
    context when threadpoolctl cannot inspect the libraries. The libraries are looked up again when
    modules were imported since the last call (one of them may have loaded another BLAS)."""
    global _CONTROLLER, _MODULES_SEEN
    try:
        if _CONTROLLER is None or len(sys.modules) != _MODULES_SEEN:
            from threadpoolctl import ThreadpoolController

            _CONTROLLER = ThreadpoolController()
            _MODULES_SEEN = len(sys.modules)
        return _CONTROLLER.limit(limits=1, user_api="blas")
    except Exception:  # pragma: no cover - an exotic BLAS threadpoolctl does not know
        return contextlib.nullcontext()
