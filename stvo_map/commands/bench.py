"""``stvo-map bench``: run the VO on a benchmark in its own layout and print the paper's tables.

Datasets and their protocols (DROID-SLAM's evaluation settings, which the paper follows; see
docs/benchmarks.md):

  tum        ROOT/rgbd_dataset_freiburg1_<seq>/    320x240, stride 2, preset tum
  euroc      ROOT/<V1_01_easy>/mav0/...             512x320, stride 1, preset euroc
  eth3d      ROOT/<cables_1>/                       area 384*512, stride 1, preset eth3d
  kitti      ROOT/sequences/NN + ROOT/poses/NN.txt  area 384*512, stride 3, preset kitti
  tartanair  ROOT/.../<trajectory>/image_left/      native size, stride 1, preset default

Every run is an ``stvo-map run`` with those options (outputs under OUT/runs/); each sequence is
run --runs times (the paper averages 5 runs) and scored with evo: ATE (Sim(3)-aligned), RPE per
frame and, on KITTI, translation drift [%] and rotation drift [deg/100 m] over 100..800 m. A
sequence that fails (tracking lost, or under 90% of its frames posed) shows "-". A sequence not
found under ROOT is reported and skipped.

Writes into --out: bench.md (the tables), bench.json, bench_<metric>.csv (same layout),
bench_runs.csv (every run), bench_ate.png (bar chart). Ctrl-C stops after the current frame
and still writes the tables of the runs finished so far (exit code 130).

--suite FILE runs several benchmarks in one command (a YAML file naming each one's dataset, root
and sequences; roots relative to --root DIR or to the file's folder; configs/bench/ has examples):
each gets the files above in OUT/<name>/, and OUT/suite.md / suite.json gather them.

With --ray (or --jobs N) the VO runs go side by side as Ray tasks, each an ``stvo-map run``
with one CPU in a Ray worker (imports warm from one run to the next), on a local Ray or the cluster at --ray ADDRESS (see ``stvo-map batch
--help`` and docs/batch.md: on a cluster OUT and ROOT must be on a shared filesystem); they are
scored in the same order, so the tables are those of the sequential benchmark. The runs are
handed to Ray the longest first (frames x pixels, by frontend and matcher); with --suite every
benchmark's runs go to the one Ray.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

from stvo.errors import EXIT_INTERRUPTED, InputError
from stvo.utils.interrupt import current as current_stop

LOCAL_RAY = "local"  # --ray without an address: start a local Ray
EPILOG = """examples:
  stvo-map bench tartanair outputs/tartan --matcher dis --runs 1 --out outputs/bench
  stvo-map bench kitti /data/kitti --matcher stvo --runs 5 --out bench/kitti
  stvo-map bench tum /data/tum --sequences xyz desk --matcher dis stvo --colmap
  stvo-map bench tartanair datasets/tartanair --matcher dis --runs 1 --max-frames 60
  stvo-map bench kitti /data/kitti --matcher dis --runs 5 --ray --jobs 2
  stvo-map bench --suite configs/bench/clips.yaml --root /data --runs 3 --ray --jobs 2
"""


def add_parser(sub) -> None:
    from stvo_map.bench.protocols import DATASETS, PAPER_RUNS

    p = sub.add_parser(
        "bench",
        help="benchmark: VO (and COLMAP) on TUM / EuRoC / ETH3D / KITTI / TartanAir -> the paper's tables",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", nargs="?", choices=DATASETS, help="benchmark name (or --suite)")
    p.add_argument("root", nargs="?", metavar="ROOT", help="the benchmark's root folder, in its own layout")
    p.add_argument("--suite", metavar="FILE",
                   help="several benchmarks in one command: a YAML file of name -> dataset, root, sequences "
                        "(instead of DATASET ROOT; examples in configs/bench/)")
    p.add_argument("--root", dest="suite_root", metavar="DIR",
                   help="with --suite: the folder the suite's relative roots start from (default: the file's folder)")
    p.add_argument("--sequences", nargs="+", metavar="SEQ",
                   help="sequences to run (column labels such as 07 or xyz, or folder names; default: the paper's)")
    p.add_argument("--matcher", nargs="+", default=["auto"], choices=["auto", "dis", "stvo"],
                   help="VO matcher(s), one table row each (default auto: stvo with --weights, or when "
                        "the project checkpoint beat dis in its recorded evaluation; else dis)")
    p.add_argument("--runs", type=int, default=PAPER_RUNS,
                   help=f"runs per sequence, averaged (default {PAPER_RUNS}, as the paper)")
    p.add_argument("--colmap", action="store_true", help="add a COLMAP row (pycolmap SfM on the same frames)")
    p.add_argument("--out", default="bench", metavar="DIR", help="output folder (default ./bench)")
    p.add_argument("--max-frames", type=int, metavar="N", help="use at most N frames per sequence (quick checks)")
    p.add_argument("--resize", metavar="WxH", help="override the protocol's resize (WxH or a pixel area)")
    p.add_argument("--stride", type=int, metavar="N", help="override the protocol's frame stride")
    p.add_argument("--weights", metavar="PATH", help="STVO checkpoint for --matcher stvo")
    p.add_argument("--calib", choices=["auto"], help="auto: self-calibrate each sequence (for data without calibration)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="VO override, as for run")
    p.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or table on stdout")
    p.add_argument("--ray", nargs="?", const=LOCAL_RAY, default=None, metavar="ADDRESS",
                   help="run the VO runs side by side as Ray tasks (one CPU each, as stvo-map batch): --ray "
                        "alone starts a local Ray, --ray HOST:PORT joins a cluster; the tables are the same")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="CPUs of the local Ray (default: all of this machine's); implies --ray")
    p.set_defaults(func=run)


class _RayRuns:
    """``BenchOptions.run_many`` on Ray: every ``stvo-map run`` a task (``stvo_map.batch``), its log in
    OUT/logs/; returns ``(exit code or None, error, seconds)`` per run.

    Ray is joined in the background from the moment this is made (``stvo_map.batch.RayStart``), while
    the driver imports and reads the sequences; after the runs it is shut down in the background
    while the driver scores them and writes the tables; :meth:`close` waits for that. The tasks'
    start times and seconds go to OUT/logs/ray_tasks.json."""

    def __init__(self, args: argparse.Namespace, out: Path):
        from stvo_map.batch import RayOptions, RayStart

        self.out = out
        self.t0 = time.time()
        self.ray = RayStart(RayOptions(address=None if args.ray == LOCAL_RAY else args.ray, num_cpus=args.jobs))

    def __call__(self, argvs: list[list[str]]) -> list[tuple[int | None, str | None, float]]:
        from stvo.utils.atomic import write_json_atomic
        from stvo_map.batch import (DEFAULT_CPUS, DEFAULT_MEMORY, LOG_DIR, STOP_FILE, StageJob, log_path,
                                    python_command, run_jobs)
        from stvo_map.commands.batch import CLI_MODULE, RUN_ERROR_PREFIX

        out = self.out
        stop_file = str(out.resolve() / LOG_DIR / STOP_FILE)
        names = _task_names(argvs, out)
        jobs = [[StageJob(n, "run", a, log_path(out, n, "run"), stop_file=stop_file, cwd=os.getcwd(),
                          cpus=DEFAULT_CPUS, memory=DEFAULT_MEMORY["run"])] for n, a in zip(names, argvs)]
        submitted_after = time.time()
        ray = self.ray.get()
        stop = current_stop()
        if stop.installed:  # in case Ray put its own SIGTERM handler in place: the project's policy again
            stop.uninstall()
            stop.install()
        ray_up = time.time()
        try:
            outcome = run_jobs(ray, jobs, python_command(CLI_MODULE), stop_file, unit="run")
        finally:
            ended = time.time()
            self.ray.shutdown_soon()
        done = [outcome.results[n][0] for n in names]
        with contextlib.suppress(OSError):  # where the wall time went (scripts/bench_ray.py reads it)
            write_json_atomic(out / LOG_DIR / "ray_tasks.json", {
                "start": self.t0, "planned": round(submitted_after - self.t0, 3), "ray_up": round(ray_up - self.t0, 3),
                "ray_start_s": self.ray.seconds, "runs_done": round(ended - self.t0, 3),
                "tasks": [{"name": n, "order": i, "node": r.node, "status": r.status, "seconds": round(r.seconds, 3),
                           "started": None if r.started is None else round(r.started - self.t0, 3)}
                          for i, (n, r) in enumerate(zip(names, done))]})
        # the error as the in-process run raises it (bench_runs.csv reads the same either way)
        return [(r.rc, (r.error or "").removeprefix(RUN_ERROR_PREFIX) or None if r.status == "failed" else None,
                 r.seconds) for r in done]

    def close(self) -> None:
        self.ray.close()


def _task_names(argvs: list[list[str]], out: Path) -> list[str]:
    """One name per run (its log's and Ray task's): the run folder below OUT without ``runs/``,
    ``matcher_sequence_runK`` (``name_matcher_sequence_runK`` in a suite)."""
    names = []
    for a in argvs:
        rel = Path(os.path.relpath(Path(a[a.index("--out") + 1]).resolve(), out.resolve())).parts
        names.append("_".join(rel[:-4] + rel[-3:]))  # <name>/runs/<matcher>/<sequence>/run<k>
    return names


def _run_subcommand(argv: list[str]) -> int:
    """One ``stvo-map run`` in this process (``argv`` starts with "run")."""
    from stvo_map.cli import build_parser

    sub_args = build_parser(only="run").parse_args(argv)
    return int(sub_args.func(sub_args) or 0)


def _options(args: argparse.Namespace, dataset: str, root: Path, sequences, out: Path, run_many) -> "BenchOptions":
    from stvo_map.bench.runner import BenchOptions

    return BenchOptions(dataset=dataset, root=root, sequences=None if sequences is None else list(sequences),
                        matchers=list(dict.fromkeys(args.matcher)), runs=args.runs, colmap=args.colmap, out=out,
                        max_frames=args.max_frames, resize=args.resize, stride=args.stride, weights=args.weights,
                        device=args.device, calib=args.calib, overrides=list(args.set), quiet=args.quiet,
                        run_command=_run_subcommand, run_many=run_many)


def _check_args(args: argparse.Namespace) -> None:
    """The checks that need no heavy import (--resize is checked once Ray is starting)."""
    if args.suite:
        if args.dataset or args.root:
            raise InputError("give DATASET ROOT or --suite FILE, not both")
        if args.sequences:
            raise InputError("--sequences is for one benchmark: a suite names each benchmark's sequences")
    elif not (args.dataset and args.root):
        raise InputError("give DATASET ROOT (or --suite FILE)")
    elif args.suite_root:
        raise InputError("--root is for --suite (one benchmark's root is ROOT)")
    if args.runs < 1:
        raise InputError(f"--runs must be >= 1, got {args.runs}")
    if args.max_frames is not None and args.max_frames < 1:
        raise InputError(f"--max-frames must be >= 1, got {args.max_frames}")
    if args.stride is not None and args.stride < 1:
        raise InputError(f"--stride must be >= 1, got {args.stride}")
    if args.jobs is not None and args.jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {args.jobs}")


def run(args: argparse.Namespace) -> int:
    _check_args(args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder")
    entries = None
    if args.suite:
        from stvo_map.bench.suite import load_suite

        entries = load_suite(args.suite, args.suite_root)
        for e in entries:  # a root that is not there: one line before anything runs
            if not e.root.is_dir():
                raise InputError(f"suite {args.suite}: benchmark {e.name}: root not found or not a folder: {e.root}")
    run_many = _RayRuns(args, out) if args.ray or args.jobs else None  # Ray starts now, in the background
    try:
        return _run(args, out, entries, run_many)
    finally:
        if run_many is not None:
            run_many.close()


def _run(args: argparse.Namespace, out: Path, entries, run_many) -> int:
    from stvo_map.bench.report import markdown, write_reports
    from stvo_map.bench.runner import run_suite
    from stvo_map.commands.args import parse_resize

    parse_resize(args.resize)  # one-line error now, not once per run
    if entries is not None:
        return _run_suite(args, out, entries, run_many)
    record = run_suite([_options(args, args.dataset, Path(args.root), args.sequences, out, run_many)], run_many)[0]
    if not record["sequences"]:
        write_reports(record, out)
        raise InputError(f"no sequence of {args.dataset} found under {args.root}: "
                         + "; ".join(f"{k}: {v}" for k, v in record["missing"].items()))
    write_reports(record, out)
    if not args.quiet:
        print(markdown(record))
        print(f"stvo-map bench: tables in {out / 'bench.md'}", file=sys.stderr)
    return (current_stop().exit_code or EXIT_INTERRUPTED) if record["interrupted"] else 0


def _run_suite(args: argparse.Namespace, out: Path, entries, run_many) -> int:
    """``--suite``: every benchmark of the file, its tables in OUT/<name>/, all gathered in
    OUT/suite.md and OUT/suite.json."""
    from stvo.utils.atomic import write_json_atomic, write_text_atomic
    from stvo_map.bench.report import markdown, write_reports
    from stvo_map.bench.runner import run_suite
    from stvo_map.bench.suite import suite_markdown

    opts = [_options(args, e.dataset, e.root, e.sequences, out / e.name, run_many) for e in entries]
    records = run_suite(opts, run_many)
    for e, record in zip(entries, records):
        write_reports(record, out / e.name)
    mds = [markdown(r) for r in records]
    write_text_atomic(out / "suite.md", suite_markdown([e.name for e in entries], mds) + "\n")
    write_json_atomic(out / "suite.json", {
        "suite": str(Path(args.suite).resolve()), "root": None if args.suite_root is None else
        str(Path(args.suite_root).resolve()), "ray": bool(run_many), "interrupted": any(r["interrupted"] for r in records),
        "benchmarks": [{"name": e.name, "dataset": e.dataset, "root": str(e.root.resolve()), "out": e.name,
                        "sequences": r["sequences"], "missing": r["missing"], "interrupted": r["interrupted"],
                        "bench_json": f"{e.name}/bench.json"} for e, r in zip(entries, records)]})
    if not args.quiet:
        print("\n".join(mds))
        print(f"stvo-map bench: tables in {out / 'suite.md'}", file=sys.stderr)
    empty = [e.name for e, r in zip(entries, records) if not r["sequences"]]
    if empty:
        raise InputError(f"suite {args.suite}: no sequence found for {', '.join(empty)} (see {out / 'suite.md'})")
    return (current_stop().exit_code or EXIT_INTERRUPTED) if any(r["interrupted"] for r in records) else 0
