"""single_blas_thread: numpy's and scipy's BLAS at one thread inside, as before outside."""
from __future__ import annotations

import numpy as np
import scipy.linalg  # noqa: F401  (loads scipy's own BLAS too)
from threadpoolctl import threadpool_info, threadpool_limits

from stvo.utils.blas import single_blas_thread


def _blas_threads() -> list[int]:
    return [d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"]


def test_one_blas_thread_inside_and_the_old_count_after():
    np.ones((4, 4)) @ np.ones((4, 4))
    with threadpool_limits(2, user_api="blas"):  # as on a 2-core machine without OMP_NUM_THREADS
        before = _blas_threads()
        assert before and max(before) == 2  # numpy's BLAS is loaded, with two threads
        with single_blas_thread():
            assert _blas_threads() == [1] * len(before)
            a = np.random.default_rng(0).normal(size=(64, 64))
            np.testing.assert_allclose(a @ np.linalg.inv(a), np.eye(64), atol=1e-8)
        assert _blas_threads() == before
