"""stvo.utils.interrupt with real signals sent to this process (main thread)."""
from __future__ import annotations

import os
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from stvo.utils import interrupt
from stvo.utils.interrupt import Aborted, StopRequested


@pytest.fixture
def stop():
    s = interrupt.install("stvo-map test")
    yield s
    interrupt.uninstall()


def _deliver(sig: int) -> None:
    """Send ``sig`` to this process and let the handler run (it runs between bytecodes)."""
    os.kill(os.getpid(), sig)
    for _ in range(100):
        time.sleep(0.001)


def test_first_signal_in_a_unit_sets_the_flag_second_aborts(stop, capsys):
    assert interrupt.current() is stop and not interrupt.stop_requested()
    with stop.unit("keyframe"):
        _deliver(signal.SIGINT)
        assert stop.requested and interrupt.stop_requested() and stop.exit_code == 130
        assert capsys.readouterr().err.strip() == \
            "stvo-map test: Ctrl-C: stopping after the current keyframe (Ctrl-C again to abort)"
        with pytest.raises(StopRequested) as e:
            interrupt.check_stop()
        assert e.value.exit_code == 130
        with pytest.raises(Aborted):
            _deliver(signal.SIGINT)


def test_sigterm_exit_code_and_units_end_the_loop(stop):
    done = []
    with stop.unit("frame"):
        for i in interrupt.units(range(10), "frame"):
            done.append(i)
            if i == 3:
                _deliver(signal.SIGTERM)
    assert done == [0, 1, 2, 3] and stop.signum == signal.SIGTERM and stop.exit_code == 143
    assert interrupt.is_stop_code(143) and interrupt.is_stop_code(130) and not interrupt.is_stop_code(2)


def test_outside_a_unit_the_stop_is_immediate(stop):
    with pytest.raises(StopRequested):
        _deliver(signal.SIGINT)
    assert stop.requested


def test_uninstall_restores_the_previous_handlers():
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    s = interrupt.install()
    assert signal.getsignal(signal.SIGINT) == s._handle
    interrupt.uninstall()
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    assert not interrupt.current().installed and not interrupt.stop_requested()


def test_a_stop_cancels_the_queued_tasks_of_a_pool(stop):
    started, release = threading.Event(), threading.Event()

    def task(k):
        started.set()
        release.wait(10)
        return k

    with stop.unit("task"):
        with stop.cancel_on_stop(ThreadPoolExecutor(max_workers=1)) as pool:
            futures = [pool.submit(task, k) for k in range(5)]
            started.wait(10)
            _deliver(signal.SIGINT)  # the running task finishes its unit, the queued ones never start
            release.set()
        assert futures[0].result() == 0
        assert all(f.cancelled() for f in futures[1:])


def test_no_policy_installed_never_stops():
    interrupt.uninstall()
    assert not interrupt.stop_requested()
    interrupt.check_stop()  # nothing raised
    assert list(interrupt.units(range(3), "x")) == [0, 1, 2]
