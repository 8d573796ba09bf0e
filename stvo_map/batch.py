"""Many inputs on Ray: each stage of each input is one Ray task running one command line.

A *job* is the chain of stages of one input (``run`` -> ``fuse`` -> ``colmap-check`` -> ``render``,
each a :class:`StageJob`); every stage is submitted as its own Ray task with its CPUs and memory
declared (``num_cpus=``, ``memory=``), and a stage's task receives the ObjectRef of the previous
stage of the same input, so Ray starts it only once that one is finished (and it does nothing when
that one did not succeed). Stages of different inputs run side by side, as many as the cluster's
CPUs and memory allow.

A task runs its stage as a subprocess (``command + argv``, the caller's command line, e.g.
``python -m stvo_map.cli run ...``), not in the Ray worker's own interpreter:

* the stage gets the command line's own signal handling (:mod:`stvo.utils.interrupt`): a cancelled
  task forwards SIGINT to it, and it stops after its current unit of work and writes what is
  complete (``"partial": true``), exactly as Ctrl-C does on a single ``stvo-map run``;
* Ray workers are long-lived and reused between tasks: a subprocess returns its memory (torch,
  Open3D, the VO's buffers) to the system when the stage ends, and its thread count is set by its
  environment (``OMP_NUM_THREADS`` = the task's CPUs) instead of whatever the worker had;
* the exit code and the one-line error message are the command's own (2 and
  ``stvo-map run: error: ...`` for bad input), so a batch row says what a single run would.

It costs a Python start-up and the stage's imports per task (seconds: 8-17 s for a run on a 2-core
machine under load, docs/experiments.md), small beside a stage of a real sequence.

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
from typing import Callable, Iterable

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
# OMP_NUM_THREADS is set to the same number, so the declaration is what it uses.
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
    """

    input_name: str
    stage: str
    argv: list[str]
    log: str
    stop_file: str
    cwd: str | None = None
    cpus: float = DEFAULT_CPUS
    memory: int = 2 * GIB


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
    """Run one stage as a subprocess (module docstring); the body of the Ray task.

    The driver's Ctrl-C reaches a running stage through ``job.stop_file`` (looked at every
    :data:`POLL_S`; Ray's ``ray.cancel(force=False)`` of a task blocked in a system call does not
    interrupt it): the first is passed on to the stage as SIGINT, the second as a second SIGINT
    (which aborts it), and the stage's exit code is returned as usual.
    """
    if previous is not None and not previous.lets_next_run():
        return StageResult(job.input_name, job.stage, "skipped", error=f"{previous.stage} {previous.status}")
    if stop_level(job.stop_file):  # Ctrl-C came before this task started: it is cancelled
        return StageResult(job.input_name, job.stage, "cancelled", error="cancelled by Ctrl-C")
    env = dict(os.environ, OMP_NUM_THREADS=str(max(1, int(job.cpus))))
    t0 = time.perf_counter()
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
    with contextlib.suppress(OSError):
        write_text_atomic(job.log, f"$ {' '.join([*command, *job.argv])}\n{text}\n[exit code {rc}]\n")
    if rc == 0:
        status, error = "ok", None
    elif is_stop_code(rc) or sent:
        status, error = "interrupted", "stopped by Ctrl-C" if rc == EXIT_SIGINT else f"stopped (exit code {rc})"
    else:
        status, error = "failed", error_line(text, job.stage, rc)
    return StageResult(job.input_name, job.stage, status, rc=rc, error=error, seconds=seconds, node=os.uname().nodename)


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
    :data:`POLL_S`: at the first Ctrl-C every task not finished is cancelled (``ray.cancel``: a
    queued one never starts; a running one is told through ``stop_file`` and its stage stops after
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
                    write_text_atomic(stop_file, "1\n")
                    for ref in pending:
                        ray.cancel(ref, force=False)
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
