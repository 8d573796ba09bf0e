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
            at once (``stvo-map bench --ray``: as Ray tasks; given the costliest first, to be
            started in that order) and returns ``(exit code or None when cancelled, one-line error
            or None, seconds)`` for each, in the order given; scored as sequential.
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


# Relative cost of one VO run, used only to hand the longest runs to Ray first (the order in which
# the runs start, never a result, depends on it): frames x pixels at the working size, times these.
# The sparse frontend measured 6-9x faster than the dense one on KITTI (configs/vo/kitti.yaml,
# docs/experiments.md): 1/7.
SPARSE_FRONTEND_COST = 1 / 7
# The STVO network's matcher ran at 1.0-1.1 frames/s where dis ran at 12-18 on the real validation
# frames (docs/training.md, "State of the real fine-tuning run"): 12x.
STVO_MATCHER_COST = 12.0


def run_cost(n_frames: int, size_wh: tuple[int, int], frontend: str, matcher: str) -> float:
    """Relative CPU cost of a VO run over ``n_frames`` frames of ``size_wh = (W, H)`` pixels with
    ``frontend`` (``dense`` / ``sparse``) and ``matcher`` (``dis`` / ``stvo``; the constants above)."""
    cost = float(n_frames) * size_wh[0] * size_wh[1]
    if frontend == "sparse":
        return cost * SPARSE_FRONTEND_COST
    return cost * (STVO_MATCHER_COST if matcher == "stvo" else 1.0)


def _frontend_and_matcher(opt: BenchOptions, matcher: str) -> tuple[str, str]:
    """The frontend and matcher a run with ``--matcher matcher`` uses, for :func:`run_cost`: a sparse
    preset stays sparse unless a matcher or weights are asked for (as ``stvo-map run`` decides);
    ``auto`` counts as ``dis`` unless ``--weights`` is given (the run makes the choice)."""
    from stvo.vo.config import load_preset

    try:
        frontend = load_preset(opt.protocol().preset, list(opt.overrides)).frontend
    except InputError:  # the run itself reports a bad --set
        frontend = "dense"
    if frontend == "sparse" and matcher == "auto" and not opt.weights:
        return "sparse", "klt"
    return "dense", "stvo" if matcher == "stvo" or (matcher == "auto" and opt.weights) else "dis"


@dataclass
class BenchPlan:
    """One benchmark ready to run (:func:`plan_benchmark`).

    Attributes:
        opt: its options.
        record: the benchmark record without results (see :mod:`stvo_map.bench.report`).
        jobs: ``(method, sequence, run index)`` in the sequential order (sequence-major).
        gts: sequence label -> its ground truth ``(timestamps, T_wc)``, or None (not readable: no run).
        costs: ``(matcher, sequence label)`` -> the relative cost of one VO run (:func:`run_cost`).
    """

    opt: BenchOptions
    record: dict
    jobs: list[tuple[str, Sequence, int]] = field(default_factory=list)
    gts: dict[str, object] = field(default_factory=dict)
    costs: dict[tuple[str, str], float] = field(default_factory=dict)

    def vo_runs(self) -> list[tuple[tuple[str, str, int], list[str], float]]:
        """``((method, sequence label, k), run argv, cost)`` of every VO run to execute, in the
        sequential order (sequences without ground truth are not run: their row shows "-")."""
        return [((m, s.label, k), _run_args(s, m, _vo_run_dir(s, m, k, self.opt), k, self.opt),
                 self.costs.get((m, s.label), 0.0))
                for m, s, k in self.jobs if m != COLMAP_METHOD and self.gts.get(s.label) is not None]


def plan_benchmark(opt: BenchOptions) -> BenchPlan:
    """The sequences found, the runs to do, each sequence's ground truth and each VO run's cost.

    A missing sequence is recorded under ``missing`` (and said on stderr); one whose frames or
    ground truth cannot be read is recorded there too, and its runs are not done.
    """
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
    plan = BenchPlan(opt, record)
    if not present:  # nothing to run: the command says so in one line
        return plan
    for label, why in record["missing"].items():
        print(f"stvo-map bench: sequence {label} skipped: {why}", file=sys.stderr)
    plan.jobs = [(m, s, k) for s in present for m in methods for k in range(1 if m == COLMAP_METHOD else opt.runs)]
    for s in present:
        try:
            src = _open(s, opt)
            plan.gts[s.label] = src.ground_truth()
        except STVOError as e:
            plan.gts[s.label] = None
            record["missing"][s.label] = str(e)
            continue
        for m in opt.matchers:
            plan.costs[(m, s.label)] = run_cost(len(src), src.image_size, *_frontend_and_matcher(opt, m))
    return plan


def score_plan(plan: BenchPlan, ran: dict[tuple, tuple] | None = None, interrupted: bool = False) -> dict:
    """Run (``ran`` None: one after another through ``run_command``) and score every run of ``plan``
    in the sequential order; returns its record. ``ran``: ``(method, label, k) -> (exit code, error,
    seconds)`` of the VO runs already done (Ray); then only those are scored after a Ctrl-C.
    ``interrupted``: the runs were stopped before they all ran."""
    from tqdm import tqdm

    opt, record = plan.opt, plan.record
    if not record["sequences"]:
        return record
    record["interrupted"] = record["interrupted"] or interrupted
    bar = tqdm(total=len(plan.jobs), desc=f"bench {opt.dataset}", unit="run", disable=opt.quiet, file=sys.stderr,
               dynamic_ncols=True)
    stop = current_stop()  # the command line's interrupt policy: stop between runs (a run stops itself)
    try:
        for m, s, k in plan.jobs:
            if stop.requested or interrupted:
                record["interrupted"] = True
                if ran is None:
                    break
                if m == COLMAP_METHOD or (m, s.label, k) not in ran:
                    continue  # after a stop, only the runs that already ran are scored
            bar.set_postfix_str(f"{METHOD_LABELS.get(m, m)} {s.label} #{k + 1}")
            gt = plan.gts.get(s.label)
            runs = record["results"][m].setdefault(s.label, [])
            if gt is None:
                runs.append({"status": "failed", "error": record["missing"].get(s.label, "no ground truth")})
            elif m == COLMAP_METHOD:
                runs.append(run_colmap(s, gt, opt))
            else:
                rec = run_vo(s, m, k, gt, opt, None if ran is None else ran.get((m, s.label, k)))
                runs.append(rec)
                if rec.get("status") == "interrupted":
                    record["interrupted"] = True
                    if ran is None:
                        break
            bar.update(1)
    except KeyboardInterrupt:
        record["interrupted"] = True
    finally:
        bar.close()
    record["partial"] = record["interrupted"]  # the tables hold the finished runs only
    return record


def longest_first(costs: list[float]) -> list[int]:
    """Indices of ``costs`` from the largest to the smallest (ties in the given order): the order in
    which runs are handed to parallel workers so that no long run starts last (the LPT rule)."""
    return sorted(range(len(costs)), key=lambda i: -costs[i])


def run_suite(opts: list[BenchOptions], run_many=None) -> list[dict]:
    """Run several benchmarks; returns their records, in order.

    ``run_many`` None: each benchmark after the other, each of its runs through its
    ``run_command`` (a Ctrl-C stops the suite: the later benchmarks are recorded interrupted,
    without runs). Otherwise ``run_many`` (:attr:`BenchOptions.run_many`) gets every VO run of every
    benchmark at once, the costliest first (:func:`longest_first`), so that one pool of workers
    (one Ray) packs them all; each benchmark is then scored in its sequential order, so its record
    and tables are the sequential ones.
    """
    plans = [plan_benchmark(o) for o in opts]
    rans: list[dict | None] = [None] * len(plans)
    stopped = False
    if run_many is not None:
        todo = [(i, key, argv, cost) for i, p in enumerate(plans) for key, argv, cost in p.vo_runs()]
        order = longest_first([t[3] for t in todo])
        rans = [{} for _ in plans]
        try:
            done = run_many([todo[j][2] for j in order]) if todo else []
        except KeyboardInterrupt:  # stopped before the runs were started (the local Ray's start-up)
            done, stopped = [], True
        for j, result in zip(order, done):
            rans[todo[j][0]][todo[j][1]] = result
    records = []
    for plan, ran in zip(plans, rans):
        if ran is None and (stopped or current_stop().requested) and plan.record["sequences"]:
            stopped = True  # a sequential suite stopped in an earlier benchmark: this one is not run
            plan.record["interrupted"] = plan.record["partial"] = True
            records.append(plan.record)
            continue
        records.append(score_plan(plan, ran, interrupted=stopped))
    return records


def run_benchmark(opt: BenchOptions) -> dict:
    """Run every method on every sequence; returns the benchmark record (see :mod:`stvo_map.bench.report`).

    A missing sequence is recorded under ``missing`` and skipped; a failed run is recorded with
    ``status="failed"``; Ctrl-C stops after the current run (``interrupted: true``). With
    ``opt.run_many`` the VO runs go to it at once, longest first (:func:`run_suite`).
    """
    return run_suite([opt], opt.run_many)[0]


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
