"""Run a benchmark: every method on every sequence, several runs each, scored against ground truth.

Each VO run IS an ``stvo-map run`` (the subcommand's own code, called in-process with the
protocol's options), so the benchmark's numbers are the ones ``run`` gives for the same sequence
and options; its outputs stay in ``OUT/runs/<method>/<sequence>/run<k>/``. COLMAP (``--colmap``)
runs once per sequence on the same frames (:func:`stvo_map.colmap.sfm.run_sfm`); the share of
frames it registers is its posed fraction.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from stvo.errors import InputError, STVOError
from stvo.utils.interrupt import current as current_stop
from stvo.utils.interrupt import is_stop_code
from stvo_map.bench.protocols import PROTOCOLS, Protocol, Sequence, find_sequences
from stvo_map.bench.scoring import score_trajectory

COLMAP_METHOD = "colmap"
# Row labels of the methods (the paper's "STVO(Ours)"; DIS is this project's classical matcher).
METHOD_LABELS = {"stvo": "STVO", "dis": "DIS-VO", "klt": "KLT-VO (sparse)", COLMAP_METHOD: "COLMAP"}


@dataclass
class BenchOptions:
    """What ``stvo-map bench`` runs.

    Attributes:
        dataset, root: benchmark name and root folder.
        sequences: labels / folder names (``None``: the paper's list, or all TartanAir trajectories).
        matchers: VO matchers, one table row each (``dis``, ``stvo``, ``auto``).
        runs: runs per sequence and matcher, averaged (the paper: 5).
        colmap: add a COLMAP row.
        out: output folder.
        max_frames: cap on frames per sequence (after the stride), for quick checks.
        resize, stride: override the protocol's (``None``: the protocol's).
        weights, device, calib: passed to ``stvo-map run`` (``calib="auto"``: self-calibration).
        overrides: ``--set KEY=VALUE`` items for ``run``.
        quiet: no progress output.
        run_command: runs one ``stvo-map run`` from its argument list and returns its exit code
            (given by the command-line layer, ``stvo_map.commands.bench``: the mapping library never
            imports the CLI).
        run_many: instead of ``run_command`` one after another: runs every VO run's argument list
            at once (``stvo-map bench --ray``: as Ray tasks) and returns ``(exit code or None when
            cancelled, one-line error or None, seconds)`` for each, in order; scored as sequential.
    """

    dataset: str
    root: Path
    sequences: list[str] | None = None
    matchers: list[str] = field(default_factory=lambda: ["auto"])
    runs: int = 5
    colmap: bool = False
    out: Path = Path("bench")
    max_frames: int | None = None
    resize: str | None = None
    stride: int | None = None
    weights: str | None = None
    device: str = "auto"
    calib: str | None = None
    overrides: list[str] = field(default_factory=list)
    run_command: Callable[[list[str]], int] | None = None
    run_many: Callable[[list[list[str]]], list[tuple[int | None, str | None, float]]] | None = None
    quiet: bool = False

    def protocol(self) -> Protocol:
        return PROTOCOLS[self.dataset]

    def effective_stride(self) -> int:
        return self.stride if self.stride is not None else self.protocol().stride

    def resize_arg(self) -> str | None:
        if self.resize is not None:
            return self.resize
        r = self.protocol().resize
        if r is None:
            return None
        return f"{r[0]}x{r[1]}" if isinstance(r, tuple) else str(r)


def _open(seq: Sequence, opt: BenchOptions):
    from stvo.data import open_input
    from stvo.data.preprocess import parse_resize

    stride = opt.effective_stride()
    end = None if opt.max_frames is None else opt.max_frames * stride
    return open_input(seq.path, stride=stride, end=end, resize=parse_resize(opt.resize_arg()))


def _run_args(seq: Sequence, matcher: str, run_dir: Path, k: int, opt: BenchOptions) -> list[str]:
    argv = ["run", str(seq.path), "--out", str(run_dir), "--matcher", matcher, "--preset", opt.protocol().preset,
            "--stride", str(opt.effective_stride()), "--device", opt.device, "--quiet"]
    argv += ["--resize", opt.resize_arg() or "native"]  # the protocol's size: run's default is auto
    if opt.max_frames is not None:
        argv += ["--max-frames", str(opt.max_frames)]
    if opt.weights:
        argv += ["--weights", opt.weights]
    if opt.calib:
        argv += ["--calib", opt.calib]
    for item in opt.overrides:
        argv += ["--set", item]
    if k > 0:  # runs differ by their seed (the first keeps the preset's), as repeated paper runs do
        argv += ["--set", f"seed={k}"]
    return argv


def _vo_run_dir(seq: Sequence, matcher: str, k: int, opt: BenchOptions) -> Path:
    return opt.out / "runs" / matcher / seq.label.replace("/", "_") / f"run{k}"


def run_vo(seq: Sequence, matcher: str, k: int, gt, opt: BenchOptions,
           done: tuple[int | None, str | None, float] | None = None) -> dict:
    """One ``stvo-map run`` of ``seq``, scored. Returns the score dict plus ``run_dir``, ``seconds``, ``rc``.

    ``done``: the run already ran (``BenchOptions.run_many``): its exit code, error and seconds.
    """
    from stvo.io.run_dir import RunDir

    if opt.run_command is None and done is None:
        raise ValueError("BenchOptions.run_command is not set (the CLI layer provides it)")
    run_dir = _vo_run_dir(seq, matcher, k, opt)
    if done is not None:
        rc, error, seconds = done
        rc = 130 if rc is None else rc  # cancelled before it started: as a stopped run
    else:
        argv = _run_args(seq, matcher, run_dir, k, opt)
        t0 = time.perf_counter()
        rc, error = 0, None
        try:
            rc = int(opt.run_command(argv) or 0)
        except STVOError as e:  # tracking lost / could not start, bad calibration...: the row shows "-"
            error = str(e)
        seconds = time.perf_counter() - t0
    rec = {"run_dir": str(run_dir), "seconds": seconds, "rc": rc}
    rd = RunDir(run_dir)
    if is_stop_code(rc):
        rec.update(status="interrupted", error="stopped by Ctrl-C" if rc == 130 else "stopped by SIGTERM")
        return rec
    if error is not None or not rd.trajectory.is_file():
        rec.update(status="failed", error=error or "no trajectory written")
        return rec
    try:  # the matcher "auto" resolved to (the row label says which)
        rec["matcher"] = rd.read_info()["matcher"]["name"]
    except (InputError, KeyError, TypeError):
        pass
    t, T = rd.read_trajectory()
    rec.update(score_trajectory(t, T, gt, opt.protocol(), opt.effective_stride()))
    return rec


def run_colmap(seq: Sequence, gt, opt: BenchOptions) -> dict:
    """COLMAP SfM on the same frames, scored like a VO run (posed fraction = registered fraction)."""
    from stvo_map.colmap.sfm import run_sfm

    t0 = time.perf_counter()
    try:
        sfm = run_sfm(_open(seq, opt), progress=not opt.quiet)
    except STVOError as e:
        return {"status": "failed", "error": str(e), "seconds": time.perf_counter() - t0}
    rec = {"seconds": time.perf_counter() - t0, "registered": sfm.n_registered, "frames": sfm.n_frames}
    if not sfm.ok:
        rec.update(status="failed", error=f"COLMAP registered {sfm.n_registered} of {sfm.n_frames} frames")
        return rec
    t, T = sfm.registered_trajectory()
    rec.update(score_trajectory(t, T, gt, opt.protocol(), opt.effective_stride()))
    return rec


def run_benchmark(opt: BenchOptions) -> dict:
    """Run every method on every sequence; returns the benchmark record (see :mod:`stvo_map.bench.report`).

    A missing sequence is recorded under ``missing`` and skipped; a failed run is recorded with
    ``status="failed"``; Ctrl-C stops after the current run (``interrupted: true``).
    """
    from tqdm import tqdm

    proto = opt.protocol()
    seqs = find_sequences(opt.dataset, opt.root, opt.sequences)
    present = [s for s in seqs if s.path is not None]
    methods = list(opt.matchers) + ([COLMAP_METHOD] if opt.colmap else [])
    record = {
        "dataset": opt.dataset, "root": str(Path(opt.root).resolve()),
        "protocol": {"resize": opt.resize_arg(), "stride": opt.effective_stride(), "preset": proto.preset,
                     "align": "se3" if proto.scale_known else "sim3", "origin": proto.origin,
                     "max_frames": opt.max_frames, "runs": opt.runs},
        "sequences": [s.label for s in present],
        "missing": {s.label: s.reason for s in seqs if s.path is None},
        "methods": methods, "results": {m: {} for m in methods}, "interrupted": False,
    }
    if not present:  # nothing to run: the command says so in one line
        return record
    for label, why in record["missing"].items():
        print(f"stvo-map bench: sequence {label} skipped: {why}", file=sys.stderr)
    jobs = [(m, s, k) for s in present for m in methods for k in range(1 if m == COLMAP_METHOD else opt.runs)]
    bar = tqdm(total=len(jobs), desc=f"bench {opt.dataset}", unit="run", disable=opt.quiet, file=sys.stderr,
               dynamic_ncols=True)
    gts: dict[str, object] = {}
    stop = current_stop()  # the command line's interrupt policy: stop between runs (a run stops itself)
    ran: dict[tuple, tuple] = {}
    try:
        if opt.run_many is not None:  # every VO run at once (Ray); scored below in the sequential order
            vo = [(m, s, k) for m, s, k in jobs if m != COLMAP_METHOD]
            ran = dict(zip([(m, s.label, k) for m, s, k in vo],
                           opt.run_many([_run_args(s, m, _vo_run_dir(s, m, k, opt), k, opt) for m, s, k in vo])))
        for m, s, k in jobs:
            if stop.requested:
                record["interrupted"] = True
                if opt.run_many is None:
                    break
                if m == COLMAP_METHOD or (m, s.label, k) not in ran:
                    continue  # after a stop, only the runs that already ran are scored
            bar.set_postfix_str(f"{METHOD_LABELS.get(m, m)} {s.label} #{k + 1}")
            if s.label not in gts:
                try:
                    src = _open(s, opt)
                    gts[s.label] = src.ground_truth()
                except STVOError as e:
                    gts[s.label] = None
                    record["missing"][s.label] = str(e)
            gt = gts[s.label]
            runs = record["results"][m].setdefault(s.label, [])
            if gt is None:
                runs.append({"status": "failed", "error": record["missing"].get(s.label, "no ground truth")})
            elif m == COLMAP_METHOD:
                runs.append(run_colmap(s, gt, opt))
            else:
                rec = run_vo(s, m, k, gt, opt, ran.get((m, s.label, k)))
                runs.append(rec)
                if rec.get("status") == "interrupted":
                    record["interrupted"] = True
                    if opt.run_many is None:
                        break
            bar.update(1)
    except KeyboardInterrupt:
        record["interrupted"] = True
    finally:
        bar.close()
    record["partial"] = record["interrupted"]  # the tables hold the finished runs only
    return record


def method_label(record: dict, method: str) -> str:
    """Row label: the paper's name of the method (``auto`` shows the matcher it resolved to)."""
    if method == "auto":
        names = {r.get("matcher") for runs in record["results"].get(method, {}).values() for r in runs} - {None}
        if len(names) == 1:
            return METHOD_LABELS.get(names.pop(), method)
    return METHOD_LABELS.get(method, method)


def aggregate(runs: list[dict], key: str) -> float | None:
    """Mean of ``key`` over the runs; ``None`` ("-") when any run failed; NaN ("n/a") when the runs
    succeeded but the metric does not apply (e.g. KITTI drift on a trajectory shorter than 100 m)."""
    runs = [r for r in runs if r.get("status") != "interrupted"]  # Ctrl-C: only the finished runs count
    if not runs or any(r.get("status") != "ok" for r in runs):
        return None
    if any(r.get(key) is None for r in runs):
        return float("nan")
    return float(np.mean([r[key] for r in runs]))
