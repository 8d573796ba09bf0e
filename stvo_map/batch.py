"""Many inputs on Ray: each stage of each input is one Ray task running one command line.

A *job* is the chain of stages of one input (``run`` -> ``fuse`` -> ``colmap-check`` -> ``render``,
each a :class:`StageJob`); every stage is submitted as its own Ray task with its CPUs and memory
declared (``num_cpus=``, ``memory=``), and a stage's task receives the ObjectRef of the previous
stage of the same input, so Ray starts it only once that one is finished (and it does nothing when
that one did not succeed). Stages of different inputs run side by side, as many as the cluster's
CPUs and memory allow.

A task runs its stage as the command line's own code, ``MODULE.main(argv)`` (``stvo_map.cli``),
in the Ray worker's interpreter (:func:`run_stage_in_worker`): a worker pays the imports (torch,
OpenCV, Open3D, pycolmap) once, not once per stage, and what a process of its own gave is kept:

* the stage gets the command line's own signal handling (:mod:`stvo.utils.interrupt`): the
  driver's Ctrl-C reaches it as a simulated SIGINT, and it stops after its current unit of work
  and writes what is complete (``"partial": true``), exactly as Ctrl-C does on a single ``stvo-map run``;
* its threads (torch, OpenCV) are set to the task's CPUs for the stage, and its memory is collected
  and the freed heap given back when it ends;
* the exit code and the one-line error message are the command's own (2 and
  ``stvo-map run: error: ...`` for bad input), so a batch row says what a single run would.

With :attr:`StageJob.isolated` (``stvo-map batch --isolate``) the stage is a subprocess
``python -m stvo_map.cli STAGE ...`` instead (:func:`run_stage_subprocess`: ``OMP_NUM_THREADS`` =
the task's CPUs, every byte of its memory returned when it ends), at the price of a Python start-up
and the stage's imports per task (seconds: 8-17 s for a run on a 2-core machine under load,
docs/experiments.md).

Outputs are written by the stage itself into its run folder: a path the driver and every node
read and write (on a cluster: a shared filesystem mounted at the same path on every node). The
task returns only a small :class:`StageResult` (exit code, error line, seconds) and writes its
stage's log next to the run folders (``<out>/logs/<input>.<stage>.log``).
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator

from stvo.errors import InputError
from stvo.utils.atomic import write_text_atomic
from stvo.utils.interrupt import EXIT_SIGINT, current as current_stop, is_stop_code

# Stages a batch can run, in their order (the commands over one run folder, as `stvo-map all` chains them).
STAGES = ("run", "fuse", "colmap-check", "render")
DEFAULT_STAGES = ("run", "fuse")
# Exit codes after which the next stage still runs: colmap-check exits 1 when COLMAP registers too
# few frames (its colmap_check.json says so; `stvo-map all` goes on to render the same way).
CONTINUE_CODES = {"colmap-check": (0, 1)}
# CPUs declared per stage task: one. The stages are mostly one-threaded at these image sizes (the
# sparse frontend pins BLAS to one thread; torch's intra-op threads gain little on 1/8-resolution
# maps), so several inputs side by side use the cores better than threads inside one; the stage's
# threads are set to the same number (run_stage_in_worker; OMP_NUM_THREADS for a subprocess), so the
# declaration is what it uses.
DEFAULT_CPUS = 1
GIB = 2 ** 30
# Memory declared per stage task (Ray schedules by it; it is not a hard limit): about 3x the peak
# resident memory the commands record (run.json / map.json "peak_memory_mb"): the VO 0.36 GB (sparse,
# 24 frames at 160x120) to 0.72 GB (the dense STVO network, README's ablation table), fuse 0.55 GB
# (MVS and TSDF, 160x120 keyframes; its default budget is 320x240 pixels); COLMAP's SfM holds every
# frame's features at once (3 GiB); the renderer one mesh and its images.
DEFAULT_MEMORY = {"run": 2 * GIB, "fuse": 2 * GIB, "colmap-check": 3 * GIB, "render": 2 * GIB}
# The local Ray's object store holds only the tasks' small result records: a small store keeps the
# default (30 % of RAM, in /dev/shm) from being reserved on a shared machine.
OBJECT_STORE_BYTES = 128 * 2 ** 20
POLL_S = 0.25  # the driver looks at the stop flag this often while tasks run
LOG_DIR = "logs"  # <out>/logs/<input>.<stage>.log: each stage's stdout and stderr
STOP_FILE = "stop"  # <out>/logs/stop: the driver's Ctrl-C count, read by the running tasks
ERROR_TAIL_LINES = 40  # lines of a failed stage's output searched for its one-line error


@dataclass
class StageJob:
    """One stage of one input: the command line run by one Ray task.

    Attributes:
        input_name: the input's name (its run folder's name).
        stage: one of :data:`STAGES`.
        argv: the stage's arguments (after ``command``).
        log: where the stage's output is written (absolute path on the shared filesystem).
        stop_file: the driver's Ctrl-C count (:func:`stop_level`), on the shared filesystem.
        cwd: the driver's folder, where relative paths in ``argv`` (--calib FILE, --gt) start;
            the worker's own when it does not exist there.
        cpus, memory: the task's declared CPUs and bytes of memory.
        isolated: run the stage as a subprocess of its own (:func:`run_stage_subprocess`) instead
            of in the Ray worker's interpreter (:func:`run_stage_in_worker`).
    """

    input_name: str
    stage: str
    argv: list[str]
    log: str
    stop_file: str
    cwd: str | None = None
    cpus: float = DEFAULT_CPUS
    memory: int = 2 * GIB
    isolated: bool = False


@dataclass
class StageResult:
    """What a stage task returns (the outputs themselves are in the run folder).

    ``status``: ``ok`` (exit 0), ``failed`` (another exit code; ``error`` holds its one-line
    message), ``interrupted`` (stopped by a signal: 130 / 143, its run folder says ``partial``),
    ``skipped`` (an earlier stage of the input did not succeed), ``cancelled`` (never started).
    """

    input_name: str
    stage: str
    status: str
    rc: int | None = None
    error: str | None = None
    seconds: float = 0.0
    node: str | None = None
    started: float | None = None  # when the stage began (seconds since the epoch, the node's clock)

    def lets_next_run(self) -> bool:
        return self.rc is not None and self.rc in CONTINUE_CODES.get(self.stage, (0,))


def error_line(output: str, stage: str, rc: int) -> str:
    """The one-line message a failed command printed (``stvo-map run: error: ...``), else the exit code."""
    lines = [ln.strip() for ln in output.replace("\r", "\n").splitlines() if ln.strip()][-ERROR_TAIL_LINES:]
    for prefix in (f"stvo-map {stage}: error:", f"stvo-map {stage}: internal error:", f"stvo-map {stage}:",
                   "error:"):
        hits = [ln for ln in lines if prefix in ln]
        if hits:
            return hits[-1][hits[-1].index(prefix):]
    return f"stvo-map {stage} exited with code {rc}"


def stop_level(path: str) -> int:
    """How many times the driver was interrupted (0: not; 1: stop after the unit; 2: abort)."""
    try:
        return int(Path(path).read_text().strip() or 0)
    except (OSError, ValueError):
        return 0


def _stage_preexec() -> None:
    """In the stage's process, before it starts: a process group of its own, SIGINT / SIGTERM
    unblocked (a Ray worker blocks SIGINT, and a blocked signal stays blocked across exec: the stage
    would never see the driver's Ctrl-C), and SIGTERM when the Ray worker dies (a forced cancel or a
    shutdown), so that no stage outlives its task (Linux prctl(PR_SET_PDEATHSIG); elsewhere nothing)."""
    os.setpgrp()  # its own process group: a terminal's Ctrl-C reaches the driver only, which passes it on
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    with contextlib.suppress(Exception):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG


def run_stage(job: StageJob, command: list[str], previous: StageResult | None = None) -> StageResult:
    """Run one stage (module docstring); the body of the Ray task.

    ``command``: the command line's entry, ``[python, "-m", MODULE]`` (:func:`python_command`):
    with ``job.isolated`` it is started as a subprocess (:func:`run_stage_subprocess`), otherwise
    ``MODULE.main(argv)`` runs in this worker's interpreter (:func:`run_stage_in_worker`).
    """
    if previous is not None and not previous.lets_next_run():
        return StageResult(job.input_name, job.stage, "skipped", error=f"{previous.stage} {previous.status}")
    if stop_level(job.stop_file):  # Ctrl-C came before this task started: it is cancelled
        return StageResult(job.input_name, job.stage, "cancelled", error="cancelled by Ctrl-C")
    if job.isolated:
        return run_stage_subprocess(job, command)
    return run_stage_in_worker(job, command[-1])


def _result_of(job: StageJob, rc: int, text: str, sent: int, seconds: float, shown: str,
               started: float | None = None) -> StageResult:
    """The stage's :class:`StageResult` from its exit code and output; its log written."""
    with contextlib.suppress(OSError):
        write_text_atomic(job.log, f"$ {shown}\n{text}\n[exit code {rc}]\n")
    if rc == 0:
        status, error = "ok", None
    elif is_stop_code(rc) or sent:
        status, error = "interrupted", "stopped by Ctrl-C" if rc == EXIT_SIGINT else f"stopped (exit code {rc})"
    else:
        status, error = "failed", error_line(text, job.stage, rc)
    return StageResult(job.input_name, job.stage, status, rc=rc, error=error, seconds=seconds, node=os.uname().nodename,
                       started=started)


def task_threads(job: StageJob) -> int:
    """Threads a stage may use: its declared CPUs (at least one)."""
    return max(1, int(job.cpus))


@contextlib.contextmanager
def _output_to(file) -> Iterator[None]:
    """File descriptors 1 and 2 (Python's and the libraries' output: tqdm, COLMAP, Open3D) go to
    ``file`` inside the block."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        os.dup2(file.fileno(), 1)
        os.dup2(file.fileno(), 2)
        yield
    finally:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved:
            os.close(fd)


def _return_memory() -> None:
    """After a stage in a long-lived worker: collect its objects and give the freed heap back to
    the system (glibc ``malloc_trim``; elsewhere only the collection)."""
    import gc

    gc.collect()
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def run_stage_in_worker(job: StageJob, module: str) -> StageResult:
    """Run one stage as ``MODULE.main(job.argv)`` in this process (a Ray worker), so that the
    imports (torch, OpenCV, Open3D, pycolmap) and loaded weights stay warm from one task to the next.

    What a subprocess gave, kept here:

    * Ctrl-C: ``main`` installs the command line's interrupt policy (:mod:`stvo.utils.interrupt`)
      in this, the worker's main thread; a watcher thread reads ``job.stop_file`` every
      :data:`POLL_S` and passes the driver's first and second Ctrl-C on as simulated SIGINTs
      (``_thread.interrupt_main``: the policy's own handler runs, as for a real signal; the driver
      does not ``ray.cancel``, which would arrive the same way and count twice). The stage stops
      after its current unit and writes what is complete, or aborts at the second.
    * threads: torch's intra-op threads and OpenCV's are set to the task's declared CPUs
      (:func:`task_threads`) for the stage, as ``OMP_NUM_THREADS`` does for a subprocess;
    * output and exit code: file descriptors 1 and 2 go to the stage's log while it runs; the exit
      code and the one-line error are ``main``'s (an ``argparse`` error: its ``SystemExit`` code);
    * memory: the stage's objects are collected and the freed heap returned when it ends.
    """
    import _thread
    import importlib
    import threading

    from stvo.utils import interrupt

    main = importlib.import_module(module).main
    threads = task_threads(job)
    restore = _set_threads(threads)
    stop_watch = threading.Event()
    sent = {"n": 0}

    def watch() -> None:
        aborted = False
        while not stop_watch.wait(POLL_S):
            level = stop_level(job.stop_file)
            if level >= 1 and not interrupt.current().requested:  # again until the policy has it
                sent["n"] = max(sent["n"], 1)  # (interrupts not yet handled coalesce into one)
                _thread.interrupt_main(signal.SIGINT)
            elif level >= 2 and not aborted and interrupt.current().requested:
                aborted = True
                sent["n"] = 2
                _thread.interrupt_main(signal.SIGINT)

    cwd = os.getcwd()
    started, t0 = time.time(), time.perf_counter()
    with tempfile.TemporaryFile("w+b") as out:
        watcher = threading.Thread(target=watch, name="stvo-stop-watch", daemon=True)
        rc = None
        try:
            if job.cwd and os.path.isdir(job.cwd):
                os.chdir(job.cwd)
            with _output_to(out):
                watcher.start()
                try:
                    rc = int(main(list(job.argv)) or 0)
                except SystemExit as e:  # argparse: usage errors exit 2 after printing the message
                    rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
                finally:
                    stop_watch.set()
                    watcher.join()
        except KeyboardInterrupt:  # a Ctrl-C outside the command's own policy (before / after it)
            rc = EXIT_SIGINT if rc is None else rc
        finally:
            stop_watch.set()  # (again: an interrupt may have cut the block above short)
            os.chdir(cwd)
            restore()
        seconds = time.perf_counter() - t0
        out.seek(0)
        text = out.read().decode("utf-8", errors="replace")
    _return_memory()
    shown = " ".join(["python -m", module, *job.argv]) + " (in the Ray worker)"
    return _result_of(job, rc, text, sent["n"], seconds, shown, started)


def _set_threads(n: int) -> Callable[[], None]:
    """torch's and OpenCV's thread counts set to ``n``; returns the function that restores them."""
    restores = []
    try:
        import torch

        old = torch.get_num_threads()
        torch.set_num_threads(n)
        restores.append(lambda: torch.set_num_threads(old))
    except ImportError:
        pass
    try:
        import cv2

        old_cv = cv2.getNumThreads()
        cv2.setNumThreads(n)
        restores.append(lambda: cv2.setNumThreads(old_cv))
    except ImportError:
        pass
    return lambda: [r() for r in restores]


def run_stage_subprocess(job: StageJob, command: list[str]) -> StageResult:
    """Run one stage as a subprocess ``command + job.argv`` (``job.isolated``).

    The driver's Ctrl-C reaches a running stage through ``job.stop_file`` (looked at every
    :data:`POLL_S`): the first is passed on to the stage as SIGINT, the second as a second SIGINT
    (which aborts it), and the stage's exit code is returned as usual.
    """
    env = dict(os.environ, OMP_NUM_THREADS=str(task_threads(job)))
    started, t0 = time.time(), time.perf_counter()
    with tempfile.TemporaryFile("w+") as out:
        proc = subprocess.Popen([*command, *job.argv], stdout=out, stderr=subprocess.STDOUT, env=env,
                                cwd=job.cwd if job.cwd and os.path.isdir(job.cwd) else None,
                                stdin=subprocess.DEVNULL, preexec_fn=_stage_preexec)
        sent = 0  # SIGINTs passed on: the first stops the stage after its unit, the second aborts it
        while True:
            try:
                rc = proc.wait(timeout=POLL_S)
                break
            except subprocess.TimeoutExpired:
                want = stop_level(job.stop_file)
            except KeyboardInterrupt:  # Ray's cancel, when it reaches the running task
                want = sent + 1
            while sent < min(want, 2):
                proc.send_signal(signal.SIGINT)
                sent += 1
        seconds = time.perf_counter() - t0
        out.seek(0)
        text = out.read()
    return _result_of(job, rc, text, sent, seconds, " ".join([*command, *job.argv]), started)


# ---------------------------------------------------------------------------------------------
# Ray
@dataclass
class RayOptions:
    """How the driver joins Ray.

    Attributes:
        address: an existing cluster's address (``HOST:6379``, ``auto``), or None: start a local Ray.
        num_cpus: the local Ray's CPUs (None: all of this machine's); ignored with ``address``.
    """

    address: str | None = None
    num_cpus: int | None = None


def start_ray(opt: RayOptions):
    """``ray.init`` quietly, without the dashboard and usage statistics (nothing reached over the
    network beyond the cluster itself); returns the ``ray`` module."""
    import logging

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage report (and no attempt to send it)
    try:
        import ray
    except ImportError as e:
        raise InputError("this needs Ray: pip install 'stvo-map[batch]' (or pip install ray)") from e

    kwargs = dict(include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
                  configure_logging=True)
    if opt.address:
        ray.init(address=opt.address, **kwargs)
    else:
        ray.init(num_cpus=opt.num_cpus or os.cpu_count() or 1, object_store_memory=OBJECT_STORE_BYTES, **kwargs)
    return ray


class _DropThreadNote:
    """Logging filter: Ray's note that it set no SIGTERM handler (ray.init off the main thread, on
    purpose: the command line's interrupt policy keeps its handlers)."""

    @staticmethod
    def filter(record) -> bool:
        return "SIGTERM handler is not set" not in record.getMessage()


class RayStart:
    """:func:`start_ray` in a background thread, begun at once: the driver's own start-up (its
    imports, reading the inputs, planning the tasks) runs while the local Ray's processes start,
    instead of after them. ``ray.init`` off the main thread leaves the process's signal handlers
    alone. :meth:`get` waits for Ray; :meth:`shutdown_soon` stops it in the background (while the
    driver writes its tables) and :meth:`close` waits for that.

    The same thread starts and stops Ray and lives in between: the local Ray's processes die with
    the thread that started them (Ray ties them to it with Linux's parent-death signal, which
    follows the starting thread, not the process)."""

    def __init__(self, opt: RayOptions):
        import logging
        import threading

        logging.getLogger("ray._private.worker").addFilter(_DropThreadNote)
        self._ray = None
        self._error: BaseException | None = None
        self._up = threading.Event()
        self._stop = threading.Event()
        self.seconds: float | None = None  # how long joining Ray took
        self._thread = threading.Thread(target=self._life, args=(opt,), name="stvo-ray", daemon=True)
        self._thread.start()

    def _life(self, opt: RayOptions) -> None:
        t0 = time.perf_counter()
        try:
            self._ray = start_ray(opt)
        except BaseException as e:  # handed to the main thread by get()
            self._error = e
        self.seconds = time.perf_counter() - t0
        self._up.set()
        if self._ray is None:
            return
        self._stop.wait()
        self._ray.shutdown()

    def get(self):
        """The ``ray`` module once Ray is up (or the error that stopped it)."""
        while not self._up.wait(POLL_S):  # (a wait with a timeout lets the main thread take Ctrl-C)
            pass
        if self._error is not None:
            raise self._error
        return self._ray

    def shutdown_soon(self) -> None:
        """Ray stopped in the background."""
        self._stop.set()

    def close(self) -> None:
        """Ray shut down (after a start-up still going on); returns when it is."""
        self._stop.set()
        self._thread.join()


@dataclass
class BatchOutcome:
    """Every stage's :class:`StageResult` by input (in the given order), and whether Ctrl-C stopped it."""

    results: dict[str, list[StageResult]] = field(default_factory=dict)
    interrupted: bool = False


def run_jobs(ray, jobs: Iterable[list[StageJob]], command: list[str], stop_file: str,
             on_result: Callable[[StageResult], None] | None = None, unit: str = "stage") -> BatchOutcome:
    """Submit every input's chain of stages and wait for all of them (module docstring).

    ``jobs``: one list of stages per input, in order (their ``stop_file`` is ``stop_file``). The
    process's interrupt policy (:func:`stvo.utils.interrupt.current`) is looked at every
    :data:`POLL_S`: at the first Ctrl-C every task not finished is told through ``stop_file`` (one
    not started returns "cancelled" without running its stage; a running one's stage stops after
    its current unit, writing what is complete), and the driver waits for the running ones; a
    second Ctrl-C aborts the running stages (a second SIGINT) and waits only for them to exit.
    ``unit`` names a task in the Ctrl-C message ("stopping after the current <unit>").
    """
    Path(stop_file).parent.mkdir(parents=True, exist_ok=True)
    Path(stop_file).unlink(missing_ok=True)
    remote = ray.remote(max_retries=0)(run_stage)  # a failed stage is a result, never retried
    refs, order = [], []
    for chain in jobs:
        prev = None
        for job in chain:
            prev = remote.options(num_cpus=job.cpus, memory=job.memory,
                                  name=f"{job.input_name}:{job.stage}").remote(job, command, prev)
            refs.append(prev)
            order.append(job)
    outcome = BatchOutcome({job.input_name: [] for job in order})
    got: dict[int, StageResult] = {}
    index = {ref: i for i, ref in enumerate(refs)}
    pending = list(refs)
    stop = current_stop()
    cancelled = False
    with stop.unit(unit):
        while pending:
            try:
                if stop.requested and not cancelled:
                    # the stop file alone: a task not started returns "cancelled" without running its
                    # stage, a running one passes it on (ray.cancel would interrupt a running stage a
                    # second time, which aborts it)
                    write_text_atomic(stop_file, "1\n")
                    cancelled = True
                done, pending = ray.wait(pending, num_returns=1, timeout=POLL_S)
                for ref in done:
                    got[index[ref]] = r = _result(ray, ref, order[index[ref]])
                    if on_result is not None:
                        on_result(r)
            except KeyboardInterrupt:  # a second Ctrl-C (Aborted): abort the running stages
                write_text_atomic(stop_file, "2\n")
                pending = [ref for ref in pending if index[ref] not in got]
    for i, job in enumerate(order):
        r = got.get(i) or StageResult(job.input_name, job.stage, "cancelled", error="cancelled by Ctrl-C")
        outcome.results[job.input_name].append(r)
    outcome.interrupted = cancelled or stop.requested
    return outcome


def _result(ray, ref, job: StageJob) -> StageResult:
    from ray.exceptions import RayError, TaskCancelledError

    try:
        return ray.get(ref)
    except TaskCancelledError:  # cancelled before it started
        return StageResult(job.input_name, job.stage, "cancelled", error="cancelled by Ctrl-C")
    except RayError as e:  # the worker died (killed, out of memory): the others go on
        return StageResult(job.input_name, job.stage, "failed", error=f"Ray task failed: {str(e).splitlines()[0]}")


def run_dicts(outcome: BatchOutcome) -> dict[str, list[dict]]:
    """The outcome as JSON-ready lists of dicts."""
    return {name: [asdict(r) for r in rs] for name, rs in outcome.results.items()}


def ray_summary(ray) -> dict:
    """The cluster the batch ran on: its nodes and CPUs."""
    res = ray.cluster_resources()
    return {"nodes": len([n for n in ray.nodes() if n.get("Alive")]), "cpus": res.get("CPU", 0.0)}


def log_path(out: Path, input_name: str, stage: str) -> str:
    return str(Path(out).resolve() / LOG_DIR / f"{input_name}.{stage}.log")


def python_command(module: str) -> list[str]:
    """``[sys.executable, "-m", module]``: the same interpreter and environment on the workers."""
    return [sys.executable, "-m", module]
