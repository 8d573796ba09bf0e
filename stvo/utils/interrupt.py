"""The one interrupt policy of every command and long stage: Ctrl-C / SIGTERM stop at the next unit of work.

* The first SIGINT or SIGTERM sets a flag and prints one line, ``stvo-map run: stopping after the
  current frame (Ctrl-C again to abort)``; the loops of the long stages (VO frames, MVS keyframes,
  TSDF keyframes, consistency filter, COLMAP steps, renders, benchmark runs, training steps) look
  at the flag once per unit (:func:`stop_requested` / :func:`check_stop`) and the command writes
  what is complete, atomically, with ``"partial": true`` in its JSON record, then exits with
  :attr:`StopRequest.exit_code` (130 for SIGINT, 143 for SIGTERM: 128 + the signal number, the
  shell convention).
* A second signal raises :class:`Aborted` at once (no output beyond what is already complete;
  the atomic writers remove their temporary files on it).
* Outside every unit of work (start-up: imports, opening the input, loading a network) there is
  nothing to save: the first signal raises :class:`StopRequested` at once. A command names its
  units with :meth:`StopRequest.unit` (a block) or :meth:`StopRequest.enter` (until the end), and
  from the first unit on, the stop waits for the unit's end.
* Callbacks registered with :meth:`StopRequest.on_stop` run at the first signal: worker pools
  cancel their queued tasks there (:meth:`StopRequest.cancel_on_stop`).

The handlers are installed by the command line (:func:`install`, in the main thread, before the
heavy imports, so that a signal during start-up is not lost or turned into a traceback; a
process started with SIGINT ignored, e.g. a background job of a script, still stops on an
explicit ``kill -INT``). Library code without an installed policy sees :func:`stop_requested`
always False.

Example:
    >>> stop = install("stvo-map fuse")
    >>> with stop.unit("keyframe"):
    ...     for i in range(K):
    ...         if stop.requested:
    ...             break
    ...         work(i)
"""
from __future__ import annotations

import contextlib
import signal
import sys
import threading
from typing import Callable, Iterator

# exit status of a process stopped by a signal: 128 + the signal number (the shell's convention)
EXIT_SIGINT = 128 + signal.SIGINT  # 130
EXIT_SIGTERM = 128 + signal.SIGTERM  # 143
STOP_EXIT_CODES = (EXIT_SIGINT, EXIT_SIGTERM)
HANDLED_SIGNALS = (signal.SIGINT, signal.SIGTERM)
DEFAULT_UNIT = "step"


def is_stop_code(rc: int) -> bool:
    """Whether a command's exit status says it was stopped by a signal (130 / 143)."""
    return int(rc) in STOP_EXIT_CODES


def exit_code_for(signum: int | None) -> int:
    """Exit status for a stop by ``signum`` (130 for SIGINT or unknown, 143 for SIGTERM)."""
    return EXIT_SIGTERM if signum == signal.SIGTERM else EXIT_SIGINT


class _SignalInterrupt(KeyboardInterrupt):
    """An interrupt caused by signal ``signum``; :attr:`exit_code` is the shell's 128 + signal."""

    def __init__(self, message: str, signum: int | None):
        super().__init__(message)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return exit_code_for(self.signum)


class StopRequested(_SignalInterrupt):
    """Raised by :func:`check_stop` at a unit boundary after the first signal; the command catches
    it, writes what is complete (``partial: true``) and exits with :attr:`exit_code`."""

    def __init__(self, signum: int | None = None):
        super().__init__(f"stopped by {_describe(signum)}", signum)


class Aborted(_SignalInterrupt):
    """Raised by the handler itself at the second signal: abort at once."""

    def __init__(self, signum: int | None = None):
        super().__init__(f"aborted by a second {_describe(signum)}", signum)


def _describe(signum: int | None) -> str:
    return "Ctrl-C" if signum == signal.SIGINT else _signal_name(signum)


def _signal_name(signum: int | None) -> str:
    try:
        return signal.Signals(signum).name if signum is not None else "a signal"
    except ValueError:
        return f"signal {signum}"


class StopRequest:
    """The stop flag and its signal handlers (module docstring).

    Args:
        prog: the message's prefix (``"stvo-map run"``).
    """

    def __init__(self, prog: str = "stvo-map"):
        self.prog = prog
        self.signum: int | None = None
        self._unit = [DEFAULT_UNIT]
        self._callbacks: list[Callable[[], None]] = []
        self._old: dict[int, object] = {}
        self._lock = threading.Lock()
        self.closing = False  # the command has returned: a late signal is ignored (no traceback at exit)

    # -- state -----------------------------------------------------------------------------------
    @property
    def requested(self) -> bool:
        """A first signal arrived (the current unit should be the last)."""
        return self.signum is not None

    @property
    def exit_code(self) -> int:
        """130 (SIGINT) or 143 (SIGTERM); 0 while no stop was requested."""
        return exit_code_for(self.signum) if self.requested else 0

    @property
    def installed(self) -> bool:
        return bool(self._old)

    def check(self) -> None:
        """Raise :class:`StopRequested` when a stop was requested (call at a unit boundary)."""
        if self.signum is not None:
            raise StopRequested(self.signum)

    def request(self, signum: int = signal.SIGINT) -> None:
        """What the first signal does (also callable directly, e.g. from a GUI)."""
        with self._lock:
            first = self.signum is None
            if first:
                self.signum = signum
            callbacks = list(self._callbacks) if first else []
        for cb in callbacks:
            try:
                cb()
            except Exception:  # noqa: BLE001 - a failing cancel must not hide the stop
                pass

    @property
    def in_unit(self) -> bool:
        """Inside a unit of work (a stop then waits for its end; outside one it is immediate)."""
        return len(self._unit) > 1

    @contextlib.contextmanager
    def unit(self, name: str) -> Iterator["StopRequest"]:
        """Name the unit of work of the enclosed loop (for the message: "after the current <name>")."""
        self._unit.append(name)
        try:
            yield self
        finally:
            self._unit.pop()

    def enter(self, name: str) -> None:
        """Enter a unit of work for the rest of the command (e.g. writing the outputs after its loop)."""
        self._unit.append(name)

    def leave(self) -> None:
        """Leave the unit last entered with :meth:`enter`."""
        if self.in_unit:
            self._unit.pop()

    def on_stop(self, callback: Callable[[], None]) -> Callable[[], None]:
        """Run ``callback`` at the first signal (at once if a stop is already requested); returns
        the function that unregisters it."""
        with self._lock:
            self._callbacks.append(callback)
            already = self.signum is not None
        if already:
            callback()

        def remove():
            with self._lock:
                if callback in self._callbacks:
                    self._callbacks.remove(callback)
        return remove

    @contextlib.contextmanager
    def cancel_on_stop(self, executor) -> Iterator[object]:
        """Cancel the queued tasks of a ``concurrent.futures`` executor at the first signal (the
        running ones finish their unit); the executor is shut down when the block ends."""
        remove = self.on_stop(lambda: executor.shutdown(wait=False, cancel_futures=True))
        try:
            yield executor
        finally:
            remove()
            executor.shutdown(wait=True, cancel_futures=self.requested)

    # -- handlers --------------------------------------------------------------------------------
    def _handle(self, signum, frame) -> None:
        if self.closing:
            return
        if self.signum is not None:
            raise Aborted(signum)
        self.request(signum)
        if not self.in_unit:  # start-up: nothing to save, stop at once
            raise StopRequested(signum)
        what = _describe(signum)
        try:
            print(f"\n{self.prog}: {what}: stopping after the current {self._unit[-1]} (Ctrl-C again to abort)",
                  file=sys.stderr, flush=True)
        except (OSError, ValueError):  # closed or broken stderr: the stop still happens
            pass

    def install(self) -> "StopRequest":
        """Install the SIGINT / SIGTERM handlers (main thread only; elsewhere nothing happens)."""
        if threading.current_thread() is not threading.main_thread() or self._old:
            return self
        for s in HANDLED_SIGNALS:
            self._old[s] = signal.signal(s, self._handle)
        return self

    def uninstall(self) -> None:
        """Restore the handlers that were there before :meth:`install`."""
        for s, old in self._old.items():
            with contextlib.suppress(ValueError, TypeError):
                signal.signal(s, old)
        self._old = {}

    def __enter__(self) -> "StopRequest":
        return self.install()

    def __exit__(self, *exc) -> bool:
        self.uninstall()
        return False


_NOT_INSTALLED = StopRequest()  # library use without a command line: never requested
_current: StopRequest = _NOT_INSTALLED


def install(prog: str = "stvo-map") -> StopRequest:
    """Make a fresh :class:`StopRequest` the process's current one and install its handlers."""
    global _current
    if _current is not _NOT_INSTALLED:
        _current.uninstall()
    _current = StopRequest(prog).install()
    return _current


def uninstall() -> None:
    """Remove the current policy's handlers (the flag of a later :func:`current` is False)."""
    global _current
    _current.uninstall()
    _current = _NOT_INSTALLED


def current() -> StopRequest:
    """The installed :class:`StopRequest` (a never-requested one when none is installed)."""
    return _current


def stop_requested() -> bool:
    """Whether a stop was requested (False when no policy is installed)."""
    return _current.requested


def check_stop() -> None:
    """Raise :class:`StopRequested` when a stop was requested (:meth:`StopRequest.check`)."""
    _current.check()


def units(iterable, name: str):
    """Iterate ``iterable`` inside the unit ``name``, ending early (before the next item) once a
    stop is requested; the caller looks at :func:`stop_requested` after the loop."""
    stop = _current
    with stop.unit(name):
        for item in iterable:
            if stop.requested:
                return
            yield item


def stop_unit(name: str):
    """``with stop_unit("keyframe"):`` names the unit of the current loop (:meth:`StopRequest.unit`)."""
    return _current.unit(name)
