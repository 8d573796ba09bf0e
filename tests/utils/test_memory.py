"""Peak memory: a process's own peak, not inherited from a large parent."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from stvo.utils.memory import peak_memory_mb


def test_peak_memory_grows_with_an_allocation_and_never_falls():
    code = ("import numpy as np; from stvo.utils.memory import peak_memory_mb as p; a = p(); "
            "b = np.ones(200 * 2**20 // 8); c = p(); del b; print(a, c, p())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    before, during, after = map(float, out.split())
    assert during - before == pytest.approx(200, abs=15)  # the 200 MiB block, touched
    assert after >= during - 1  # a peak: freeing the block does not lower it (the kernel batches RSS counters: < 1 MiB)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="VmHWM is Linux's")
def test_child_of_a_large_parent_reports_its_own_peak():
    parent_block = np.ones(400 * 2**20 // 8)  # the parent is at least 400 MiB larger than a bare interpreter
    code = "from stvo.utils.memory import peak_memory_mb; print(peak_memory_mb())"
    child = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert peak_memory_mb() > 400
    assert child < 200, child  # a bare interpreter plus this module; ru_maxrss would report the parent's peak
    del parent_block
