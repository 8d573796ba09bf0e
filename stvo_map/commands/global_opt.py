"""``stvo-map global-opt RUN_DIR``: the global optimization stage again on a finished run folder.

Reads what the odometry stage of ``stvo-map run`` wrote (``trajectory_vo_tum.txt``, ``keyframes_vo.npz``:
the VO's own poses and keyframes; ``run.json``: the tracking quality, whose lost frames cut the
trajectory into segments) and writes what ``run`` writes after its global optimization (loop closure,
relocalization across lost frames, Sim(3) pose graph, global BA; docs/global_optimization.md):

  trajectory_tum.txt   the optimised pose of every frame (the VO's, byte for byte, when nothing was
                       verified)
  keyframes.npz        the optimised keyframes (a hard link to keyframes_vo.npz when they are the VO's)
  ate.json             with the run's ground truth (its --gt file or the dataset's)
  run.json             "global_opt" (counts, segments, edges, seconds), "warnings", "seconds", "ate"
                       replaced; the VO's entries kept

The files are the ones ``stvo-map run`` writes with the global optimization on: a run with
``--no-global-opt`` followed by ``global-opt`` gives the run with it. A partial run (stopped by
Ctrl-C) or a failed one is not optimised (exit 2). The later stages (``fuse``, ``render``) read the
new ``keyframes.npz`` / ``trajectory_tum.txt``: run them again after this.

Ctrl-C / SIGTERM waits for the stage to write its files (it has no smaller unit of work), then exits
with 130 / 143.
"""
from __future__ import annotations

import argparse
import sys

from stvo.io.run_dir import KEYFRAMES_VO_FILE, TRAJECTORY_VO_FILE, RunDir

EPILOG = """examples:
  stvo-map global-opt outputs/run
  stvo-map global-opt runs/v --quiet
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "global-opt",
        help="the global optimization (loops, relocalization, pose graph, BA) again on a run folder",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", metavar="RUN_DIR",
                   help=f"folder of 'stvo-map run' (with {TRAJECTORY_VO_FILE} and {KEYFRAMES_VO_FILE})")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from stvo.utils.interrupt import current as current_stop
    from stvo_map.pipeline import GlobalOptOptions, global_optimization

    stop = current_stop()
    stop.enter("stage (the global optimization)")  # a Ctrl-C waits for the files
    rd = RunDir(args.run_dir)
    go = global_optimization(rd, GlobalOptOptions(enabled=True, strict=True, quiet=args.quiet))
    if go.failure is not None:
        raise go.failure  # after run.json recorded it (the traceback: error.log)
    for w in (go.record or {}).get("warnings", []):
        print(f"stvo-map global-opt: warning: {w}", file=sys.stderr)
    ate = go.info.get("ate") or {}
    if "rmse" in ate:
        vo = (go.record or {}).get("ate_rmse_vo")
        print(f"ATE {ate['rmse']:.4f} (Sim3)" + ("" if vo is None else f"; the VO's {vo:.4f}"))
    for name in go.info["outputs"][:2]:
        print(f"  wrote {rd.path / name}")
    print(f"  wrote {rd.info}")
    return stop.exit_code
