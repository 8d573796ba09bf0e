"""``stvo-map demo``: the whole pipeline on a built-in synthetic scene, end to end.

1. ``synth``: render a textured room with a handheld camera to a lossless video + calib + GT;
2. ``all`` on that video: ``run`` (visual odometry, ``dis`` matcher unless ``--matcher``, ATE vs
   the GT), ``fuse`` (TSDF mesh + point cloud + COLMAP model of the keyframes), ``render`` (the
   map with the keyframe cameras, the trajectory against the ground truth, keyframe depth maps,
   the fly-through video) and ``report.html``, whose path is printed last.

Every step is the same code path as the corresponding subcommand, so the demo is also a smoke test
of a fresh installation. It needs no weights, data or network access.

Ctrl-C / SIGTERM stops the running step at its next unit of work (stvo.utils.interrupt; what it
completed is kept, "partial": true) and the demo there; exit code 130 / 143.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from stvo.errors import InputError

DEMO_FRAMES = 120  # frames of the demo video (4 s at 30 fps)
DEMO_SIZE = (320, 240)  # width, height: the working resolution of DROID's TUM setup
DEMO_SEED = 0
DEMO_FPS = 30.0

EPILOG = """examples:
  stvo-map demo
  stvo-map demo --out outputs/demo_short --frames 60 --no-video
  stvo-map demo --out outputs/demo_stvo --matcher stvo --weights checkpoints/stvo.pth
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="run the whole pipeline on a built-in synthetic scene",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", default="outputs/demo", help="output folder (default outputs/demo)")
    p.add_argument("--frames", type=int, default=DEMO_FRAMES, help=f"frames to render (default {DEMO_FRAMES})")
    p.add_argument("--matcher", choices=["dis", "stvo", "auto"], default="dis",
                   help="matcher for the VO (default dis: needs no weights)")
    p.add_argument("--weights", default=None, help="checkpoint for --matcher stvo")
    p.add_argument("--device", default="auto", help="cpu, cuda or auto")
    p.add_argument("--seed", type=int, default=DEMO_SEED, help="scene / trajectory seed")
    p.add_argument("--size", default=f"{DEMO_SIZE[0]}x{DEMO_SIZE[1]}", metavar="WxH",
                   help=f"video size (default {DEMO_SIZE[0]}x{DEMO_SIZE[1]})")
    p.add_argument("--fps", type=float, default=DEMO_FPS,
                   help=f"frame rate of the synthetic video (default {DEMO_FPS:g}; lower: more motion per frame)")
    p.add_argument("--no-video", action="store_true", help="skip the fly-through video")
    p.add_argument("--rerun", metavar="FILE.rrd", default=None, help="also write a Rerun recording (needs rerun-sdk)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


class _Stopped(Exception):
    """A step was stopped by Ctrl-C / SIGTERM (its exit code in ``rc``)."""

    def __init__(self, name: str, rc: int):
        super().__init__(name)
        self.name, self.rc = name, rc


def _step(name: str, argv: list[str]) -> float:
    from stvo.utils.interrupt import is_stop_code
    from stvo_map.cli import main

    print(f"[demo] {name}: stvo-map {' '.join(argv)}", flush=True)
    t = time.perf_counter()
    rc = main(argv)
    if is_stop_code(rc):
        raise _Stopped(name, rc)
    if rc != 0:
        raise InputError(f"demo step '{name}' failed with exit code {rc}")
    return time.perf_counter() - t


def _path_length(T_wc) -> float:
    import numpy as np

    return float(np.linalg.norm(np.diff(T_wc[:, :3, 3], axis=0), axis=1).sum())


def run(args: argparse.Namespace) -> int:
    from stvo_map.commands.args import parse_resize

    out = Path(args.out)
    scene_dir, run_dir = out / "scene", out / "run"
    w, h = parse_resize(args.size)
    if args.frames < 2:
        raise InputError(f"--frames must be at least 2, got {args.frames}")
    quiet = ["--quiet"] if args.quiet else []
    timings = {}
    from stvo.utils.interrupt import current as current_stop

    current_stop().enter("step")  # Ctrl-C / SIGTERM: the running step stops at its next unit
    try:
        return _run(args, out, scene_dir, run_dir, w, h, quiet, timings)
    except _Stopped as e:
        print(f"[demo] stopped in {e.name}: what it completed is in {out}", flush=True)
        return e.rc


def _run(args, out: Path, scene_dir: Path, run_dir: Path, w: int, h: int, quiet: list[str], timings: dict) -> int:
    from stvo.data.trajectory_io import read_tum
    from stvo.eval.ate import ate

    timings["synth"] = _step("synth", [
        "synth", "--out", str(scene_dir), "--scene", "room", "--trajectory", "handheld",
        "--frames", str(args.frames), "--seed", str(args.seed), "--width", str(w), "--height", str(h),
        "--fps", str(args.fps), "--video",
    ])
    video = next(iter(sorted(scene_dir.glob("*.mkv"))), None)
    if video is None:
        raise InputError(f"synth wrote no video into {scene_dir}")
    all_argv = ["all", str(video), "--out", str(run_dir), "--calib", str(scene_dir / "calib.txt"),
                "--gt", str(scene_dir / "groundtruth.txt"), "--matcher", args.matcher,
                "--preset", "demo", "--device", args.device, "--exports", "colmap"] + quiet
    if args.weights:
        all_argv += ["--weights", args.weights]
    if not args.no_video:
        all_argv.append("--video")
    if args.rerun:
        all_argv += ["--rerun", args.rerun]
    timings["all"] = _step("all", all_argv)

    from stvo.io.run_dir import RunDir

    t_est, T_est = RunDir(run_dir).read_trajectory()
    t_gt, T_gt = read_tum(scene_dir / "groundtruth.txt")
    res = ate(t_est, T_est, t_gt, T_gt, align="sim3")

    print("\n[demo] outputs:")
    for path in sorted(p for p in out.rglob("*") if p.is_file() and not p.name.startswith(".")):
        if path.parent.name in ("image_left", "depth_left") or path.parent.parent.name == "colmap":
            continue
        print(f"  {path}")
    print(f"[demo] ATE (Sim3) RMSE {res.rmse:.4f} scene units = {100 * res.rmse / max(_path_length(T_gt), 1e-12):.2f}% "
          f"of the {_path_length(T_gt):.2f}-unit path, over {res.n_matched} poses; "
          f"times: " + ", ".join(f"{k} {v:.1f}s" for k, v in timings.items()))
    summary = {"ate_rmse": res.rmse, "ate_relative_to_path": res.rmse / max(_path_length(T_gt), 1e-12),
               "poses": int(len(T_est)), "seconds": timings}
    from stvo.utils.atomic import write_text_atomic

    write_text_atomic(out / "demo_summary.json", json.dumps(summary, indent=2))
    print(f"[demo] open the report: {RunDir(run_dir).report.resolve()}")
    return 0
