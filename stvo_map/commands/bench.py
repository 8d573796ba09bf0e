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

With --ray (or --jobs N) the VO runs go side by side as Ray tasks, each an ``stvo-map run``
with one CPU in a Ray worker (imports warm from one run to the next), on a local Ray or the cluster at --ray ADDRESS (see ``stvo-map batch
--help`` and docs/batch.md: on a cluster OUT and ROOT must be on a shared filesystem); they are
scored in the same order, so the tables are those of the sequential benchmark.
"""
from __future__ import annotations

import argparse
import sys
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
    p.add_argument("dataset", choices=DATASETS, help="benchmark name")
    p.add_argument("root", metavar="ROOT", help="the benchmark's root folder, in its own layout")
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


def _ray_run_many(args: argparse.Namespace, out: Path):
    """``BenchOptions.run_many`` on Ray: every ``stvo-map run`` a task (``stvo_map.batch``), its log in
    OUT/logs/; returns ``(exit code or None, error, seconds)`` per run."""
    import os

    from stvo_map.batch import (DEFAULT_CPUS, DEFAULT_MEMORY, LOG_DIR, STOP_FILE, RayOptions, StageJob, log_path,
                                python_command, run_jobs, start_ray)
    from stvo_map.commands.batch import CLI_MODULE, RUN_ERROR_PREFIX

    def run_many(argvs: list[list[str]]) -> list[tuple[int | None, str | None, float]]:
        stop_file = str(out.resolve() / LOG_DIR / STOP_FILE)
        names = ["_".join(Path(a[a.index("--out") + 1]).parts[-3:]) for a in argvs]  # matcher_sequence_runK
        jobs = [[StageJob(n, "run", a, log_path(out, n, "run"), stop_file=stop_file, cwd=os.getcwd(),
                          cpus=DEFAULT_CPUS, memory=DEFAULT_MEMORY["run"])] for n, a in zip(names, argvs)]
        ray = start_ray(RayOptions(address=None if args.ray == LOCAL_RAY else args.ray, num_cpus=args.jobs))
        stop = current_stop()
        if stop.installed:  # ray.init puts its own SIGTERM handler in place: the project's policy again
            stop.uninstall()
            stop.install()
        try:
            outcome = run_jobs(ray, jobs, python_command(CLI_MODULE), stop_file, unit="run")
        finally:
            ray.shutdown()
        done = [outcome.results[n][0] for n in names]
        # the error as the in-process run raises it (bench_runs.csv reads the same either way)
        return [(r.rc, (r.error or "").removeprefix(RUN_ERROR_PREFIX) or None if r.status == "failed" else None,
                 r.seconds) for r in done]

    return run_many


def _run_subcommand(argv: list[str]) -> int:
    """One ``stvo-map run`` in this process (``argv`` starts with "run")."""
    from stvo_map.cli import build_parser

    sub_args = build_parser(only="run").parse_args(argv)
    return int(sub_args.func(sub_args) or 0)


def run(args: argparse.Namespace) -> int:
    from stvo_map.bench.report import markdown, write_reports
    from stvo_map.bench.runner import BenchOptions, run_benchmark
    from stvo_map.commands.args import parse_resize

    if args.runs < 1:
        raise InputError(f"--runs must be >= 1, got {args.runs}")
    if args.max_frames is not None and args.max_frames < 1:
        raise InputError(f"--max-frames must be >= 1, got {args.max_frames}")
    if args.stride is not None and args.stride < 1:
        raise InputError(f"--stride must be >= 1, got {args.stride}")
    parse_resize(args.resize)  # one-line error now, not once per run
    if args.jobs is not None and args.jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {args.jobs}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder")
    opt = BenchOptions(dataset=args.dataset, root=Path(args.root), sequences=args.sequences,
                       matchers=list(dict.fromkeys(args.matcher)), runs=args.runs, colmap=args.colmap, out=out,
                       max_frames=args.max_frames, resize=args.resize, stride=args.stride, weights=args.weights,
                       device=args.device, calib=args.calib, overrides=list(args.set), quiet=args.quiet,
                       run_command=_run_subcommand,
                       run_many=_ray_run_many(args, out) if args.ray or args.jobs else None)
    record = run_benchmark(opt)
    if not record["sequences"]:
        write_reports(record, out)
        raise InputError(f"no sequence of {args.dataset} found under {args.root}: "
                         + "; ".join(f"{k}: {v}" for k, v in record["missing"].items()))
    write_reports(record, out)
    if not args.quiet:
        print(markdown(record))
        print(f"stvo-map bench: tables in {out / 'bench.md'}", file=sys.stderr)
    return (current_stop().exit_code or EXIT_INTERRUPTED) if record["interrupted"] else 0
