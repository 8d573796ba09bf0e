"""``stvo-map batch INPUT... --out DIR``: many inputs at once, each stage of each input a Ray task.

Every INPUT (a video, an image folder or a dataset sequence, as for ``stvo-map run``) gets the run
folder DIR/<name>/ (<name>: the input's file or folder name without its suffix), and its stages run
in order, each as one Ray task: ``run`` (the VO options below are passed on to it as given) ->
``fuse`` -> ``colmap-check`` -> ``render`` (choose with --stages; default run,fuse). A stage
starts when the previous stage of the same input has finished; stages of different inputs run side
by side. Each task declares its CPUs (--cpus-per-task, default 1: the stages are mostly one-threaded
at these sizes, and the stage's threads are set to the same number) and its memory
(--memory-per-task, default per stage: about 3x the peak measured, see stvo_map.batch).

Ray: without --ray a local Ray is started on this machine with --jobs CPUs (default all), no
dashboard, no usage statistics, and stopped at the end. To spread the inputs over several machines:

  machine 1:      ray start --head --port 6379
  other machines: ray start --address HOST1:6379
  then, on any:   stvo-map batch IN... --out /shared/runs --ray HOST1:6379   (or --ray auto on a node)

Every node needs this project installed in the same Python environment, and DIR and the inputs
must be on a filesystem mounted at the same path on every node (NFS, a cluster filesystem): each
stage writes its outputs there and the next stage, perhaps on another node, reads them.

Each task runs its stage with the single command's own code in the Ray worker (its imports stay
warm from one stage to the next; its Ctrl-C handling, exit code and one-line error are the
command's), or with --isolate as a subprocess ``python -m stvo_map.cli STAGE ...`` (stvo_map.batch
explains both); its output goes to DIR/logs/<name>.<stage>.log.

Writes DIR/batch.json (atomically): one row per input (status, frames, keyframes, ATE when the
input has ground truth, seconds per stage, the error of a failed stage) and prints the same table.
An input that fails (bad input: the stage's one-line error; another exit code: that code) is
reported and the others finish; the exit code is then 1. Ctrl-C cancels the tasks: those not
started never start, the running stages stop after their current unit of work and write what is
complete ("partial": true, as Ctrl-C on a single run); every finished run folder stays complete;
exit code 130 (a second Ctrl-C aborts the running stages).

Without --ray and for a single input, ``stvo-map run`` / ``stvo-map all`` are the commands to use:
they run in this process and need no Ray.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from stvo.errors import InputError
from stvo.utils.atomic import write_json_atomic
from stvo.utils.interrupt import current as current_stop
from stvo_map.commands.args import calib_file_of, add_vo_args, choice_list, forward_argv

EPILOG = """examples:
  stvo-map batch outputs/scene/video.mkv --out outputs/batch --calib outputs/scene/calib.txt --jobs 1
  stvo-map batch clips/*.mp4 --out runs/ --intrinsics 525,525,319.5,239.5
  stvo-map batch kitti/sequences/0? --out runs/kitti --preset kitti --stages run --jobs 2
  stvo-map batch /nfs/captures/* --out /nfs/runs --stages run,fuse,render --ray head-node:6379
"""
EXIT_SOME_FAILED = 1  # at least one input failed (its row and batch.json say why)
BATCH_JSON = "batch.json"
CLI_MODULE = "stvo_map.cli"  # what each task runs: python -m stvo_map.cli STAGE ...
RUN_ERROR_PREFIX = "stvo-map run: error: "  # the one-line error of a failed run, before its message


def add_parser(sub) -> None:
    from stvo_map.batch import DEFAULT_CPUS, DEFAULT_STAGES, STAGES

    p = sub.add_parser(
        "batch",
        help="many inputs at once on Ray (local, or a cluster with --ray): run -> fuse -> ... per input",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="videos, image folders or dataset sequences")
    p.add_argument("--out", required=True, metavar="DIR", help="folder of the run folders DIR/<name>/ and batch.json")
    p.add_argument("--stages", type=choice_list(STAGES, "stage"), default=list(DEFAULT_STAGES),
                   metavar=",".join(STAGES), help=f"stages per input, in this order (default {','.join(DEFAULT_STAGES)})")
    p.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="join this Ray cluster (HOST:PORT, or auto) instead of starting a local one")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="CPUs of the local Ray (default: all of this machine's); ignored with --ray")
    p.add_argument("--cpus-per-task", type=float, default=DEFAULT_CPUS, metavar="N",
                   help=f"CPUs declared by each stage task (default {DEFAULT_CPUS})")
    p.add_argument("--memory-per-task", type=float, default=None, metavar="GIB",
                   help="memory declared by each stage task in GiB (default per stage, stvo_map.batch.DEFAULT_MEMORY)")
    p.add_argument("--mvs-size", default="auto", metavar="auto|WxH|N|native", help="as fuse --mvs-size")
    p.add_argument("--isolate", action="store_true",
                   help="run each stage as a subprocess of its own (python -m stvo_map.cli STAGE: a Python start-up "
                        "and the imports per stage, all its memory returned when it ends) instead of in the Ray "
                        "worker, whose imports stay warm between stages")
    p.set_defaults(func=run, run_actions=add_vo_args(p))


def input_name(path: str) -> str:
    """The run folder's name of an input: its file name without the suffix, or its folder's name."""
    p = Path(path)
    return (p.stem if p.is_file() else p.resolve().name) or "input"


def stage_argv(stage: str, inp: str, run_dir: Path, args: argparse.Namespace) -> list[str]:
    """The command line of one stage on one input (the same words ``stvo-map all`` uses)."""
    if stage == "run":
        return ["run", inp, "--out", str(run_dir), *forward_argv(args, args.run_actions), "--quiet"]
    if stage == "fuse":
        return ["fuse", str(run_dir), "--no-progress"] + (["--mvs-size", args.mvs_size] if args.mvs_size != "auto" else [])
    if stage == "colmap-check":
        argv = ["colmap-check", str(run_dir), "--quiet"]
        # a self-calibrated run's camera is in its run.json (inputs.intrinsics_arg), which colmap-check reads
        # when the task starts (this argv is built before the run stage has written anything)
        calib = calib_file_of(args)
        if calib or args.intrinsics:
            argv += ["--calib", calib] if calib else ["--intrinsics", args.intrinsics]
        return argv
    return ["render", str(run_dir), "--quiet"]


def _row(name: str, inp: str, run_dir: Path, results) -> dict:
    """One table row: the stages' results and what the run folder says (frames, keyframes, ATE)."""
    from stvo.io.run_dir import RunDir

    rd = RunDir(run_dir)
    info, ate = None, None
    try:
        info, ate = rd.read_info(), rd.read_ate()
    except InputError:  # a damaged record: the row shows no numbers
        pass
    bad = next((r for r in results if r.status != "ok"), None)
    status = "ok" if bad is None else bad.status
    if bad is not None and bad.status == "skipped":  # the cause is the stage before
        status = "failed"
    row = {"input": inp, "name": name, "run_dir": str(run_dir), "status": status,
           "frames": (info or {}).get("frames"), "keyframes": (info or {}).get("keyframes"),
           "partial": (info or {}).get("partial"), "ate_rmse": (ate or {}).get("rmse"),
           "seconds": {r.stage: round(r.seconds, 2) for r in results if r.rc is not None},
           "stages": [{"stage": r.stage, "status": r.status, "rc": r.rc, "error": r.error, "node": r.node}
                      for r in results],
           "error": None if bad is None else bad.error if str(bad.error).startswith("stvo-map ")
           else f"{bad.stage}: {bad.error}"}
    return row


def table_lines(rows: list[dict], stages: list[str]) -> list[str]:
    """The printed table (markdown): input, status, frames, keyframes, ATE, seconds per stage, error."""
    head = ["input", "status", "frames", "keyframes", "ATE"] + [f"{s} s" for s in stages] + ["error"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        ate = "-" if r["ate_rmse"] is None else f"{r['ate_rmse']:.4f}"
        secs = [f"{r['seconds'][s]:.1f}" if s in r["seconds"] else "-" for s in stages]
        cells = [r["name"], r["status"] + (" (partial)" if r["partial"] else ""),
                 "-" if r["frames"] is None else str(r["frames"]),
                 "-" if r["keyframes"] is None else str(r["keyframes"]), ate, *secs, r["error"] or ""]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def run(args: argparse.Namespace) -> int:
    from stvo_map.batch import (DEFAULT_MEMORY, GIB, LOG_DIR, STOP_FILE, RayOptions, StageJob, log_path,
                                python_command, ray_summary, run_jobs, start_ray)
    from stvo_map.fusion.map_size import parse_mvs_size

    parse_mvs_size(args.mvs_size)  # a bad value fails now, not in every task
    if args.jobs is not None and args.jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {args.jobs}")
    if args.cpus_per_task <= 0 or (args.memory_per_task is not None and args.memory_per_task <= 0):
        raise InputError("--cpus-per-task and --memory-per-task must be > 0")
    out = Path(args.out).resolve()
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder")
    names: dict[str, str] = {}
    for inp in args.inputs:
        name = input_name(inp)
        if name in names:
            raise InputError(f"inputs {names[name]} and {inp} would share the run folder {out / name}: rename one")
        names[name] = inp
    out.mkdir(parents=True, exist_ok=True)
    stages = [s for s in ("run", "fuse", "colmap-check", "render") if s in args.stages]
    jobs = []
    for name, inp in names.items():
        absolute = str(Path(inp).resolve())  # the tasks run elsewhere (another folder, another node)
        jobs.append([StageJob(name, s, stage_argv(s, absolute, out / name, args), log_path(out, name, s),
                              stop_file=str(out / LOG_DIR / STOP_FILE), cwd=os.getcwd(), cpus=args.cpus_per_task,
                              memory=int(args.memory_per_task * GIB) if args.memory_per_task else DEFAULT_MEMORY[s],
                              isolated=args.isolate)
                     for s in stages])
    t0 = time.perf_counter()
    print(f"stvo-map batch: {len(jobs)} inputs x {len(stages)} stages ({','.join(stages)}) on "
          + (f"the Ray cluster at {args.ray}" if args.ray else "a local Ray"), file=sys.stderr, flush=True)
    ray = start_ray(RayOptions(address=args.ray, num_cpus=args.jobs))
    stop = current_stop()
    if stop.installed:  # ray.init puts its own SIGTERM handler in place: the project's policy again
        stop.uninstall()
        stop.install()
    try:
        cluster = ray_summary(ray)

        def report(r):
            what = "" if r.status == "ok" else f": {r.error}"
            print(f"stvo-map batch: {r.input_name} {r.stage} {r.status} ({r.seconds:.1f} s){what}",
                  file=sys.stderr, flush=True)

        outcome = run_jobs(ray, jobs, python_command(CLI_MODULE), str(out / LOG_DIR / STOP_FILE), on_result=report)
    finally:
        ray.shutdown()
    rows = [_row(name, inp, out / name, outcome.results[name]) for name, inp in names.items()]
    record = {"command": "stvo-map batch", "out": str(out), "stages": stages,
              "ray": {"address": args.ray or "local", **cluster, "cpus_per_task": args.cpus_per_task},
              "inputs": rows, "interrupted": outcome.interrupted, "partial": outcome.interrupted,
              "seconds": round(time.perf_counter() - t0, 2)}
    write_json_atomic(out / BATCH_JSON, record)
    print("\n".join(table_lines(rows, stages)))
    print(f"stvo-map batch: table in {out / BATCH_JSON}", file=sys.stderr)
    if outcome.interrupted:
        return current_stop().exit_code or 130
    return EXIT_SOME_FAILED if any(r["status"] != "ok" for r in rows) else 0
