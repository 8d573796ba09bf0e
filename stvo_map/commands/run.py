"""``stvo-map run``: monocular visual odometry on a video, image folder or dataset sequence.

Writes into ``--out`` (each file atomically, ``run.json`` last):

  trajectory_tum.txt   a camera-to-world pose for EVERY input frame, TUM order
                       ``t tx ty tz qx qy qz qw`` (monocular: arbitrary global scale)
  keyframes.npz        keyframe poses, inverse depths (1/8 and full resolution), confidences,
                       images, intrinsics (keys: see stvo.vo.keyframe_set)
  run.json             inputs, configuration, version, frame / keyframe counts, seconds per
                       stage, frames/s, peak memory, warnings, "partial" (stopped by Ctrl-C)
  calib_estimated.txt  only with --calib auto: the self-calibrated camera 'fx fy cx cy k1 k2 p1 p2'
                       (run.json "calib_auto": its checks and confidence)
  ate.json             only with ground truth (--gt, or a dataset that has it): Sim(3)-aligned
                       absolute trajectory error (evo)
  trajectory_vo_tum.txt, keyframes_vo.npz
                       the VO's own poses and keyframes, written before the global optimization
                       (loop closure, relocalization across lost frames, pose graph, global BA;
                       --no-global-opt: off), which reads them back and writes the two files above;
                       'stvo-map global-opt DIR' runs it again alone

Matchers: ``dis`` (classical DIS optical flow, no weights file, runs anywhere) and ``stvo`` (the
STVO network; --weights PATH, default the project checkpoint). ``auto`` picks ``stvo`` when
--weights is given, or when the project checkpoint exists and its record (``stvo.json`` beside
it) shows it more accurate than ``dis`` on its real evaluation sequence; otherwise ``dis``.
run.json "matcher" says which was used and why.

Frontends (``--frontend``): ``dense`` is DROID-VO's (BA over the matcher's 1/8-resolution flow);
``sparse`` tracks KLT corners at the working resolution, poses every frame by PnP and runs a
point BA per keyframe, with no matcher (run.json "matcher": ``klt``; several times faster on
CPU, for textured footage; docs/vo_sparse.md). The default takes the preset's: ``kitti`` and
``sparse`` are sparse, the others dense; ``--matcher dis|stvo`` or ``--weights`` with such a preset
runs the dense frontend with the preset's values.

SAM depth: the STVO network's Spatial Activation Module attends with the BA inverse depth, or with
``--depth-prior dav2 --depth-weights depth_anything_v2_vits.pth`` with Depth Anything V2 (the
paper's default), run once per keyframe (``--matcher stvo`` only).

Ctrl-C or SIGTERM stops after the current frame and still writes what was estimated so far (run.json
says "partial": true; exit code 130, or 143 for SIGTERM); a second Ctrl-C aborts at once
(stvo.utils.interrupt). An unexpected error still writes run.json ("status": "error") and the
trajectory when the VO can finish; its traceback goes to error.log in --out.
"""
from __future__ import annotations

import argparse

from stvo_map.commands.args import add_input_arg, add_rerun_arg, add_vo_args
from stvo_map.commands.depth_args import add_depth_prior_args


EPILOG = """examples:
  stvo-map run outputs/scene/video.mkv --out outputs/run --calib outputs/scene/calib.txt \
      --gt outputs/scene/groundtruth.txt
  stvo-map run video.mp4 --out out/ --intrinsics 525,525,319.5,239.5
  stvo-map run datasets/kitti/sequences/07 --out out/kitti07 --preset kitti --resize 613x185
  stvo-map run frames/ --out out/ --calib calib.txt --matcher stvo --weights stvo.pth --device cuda
  stvo-map run video.mp4 --out out/ --set frontend_window=16 --set dis.preset=fast
  stvo-map run phone_clip.mp4 --out out/ --calib auto
  stvo-map run video.mp4 --out out/ --matcher stvo --weights stvo.pth --depth-prior dav2 \
      --depth-weights depth_anything_v2_vits.pth
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "run",
        help="visual odometry: video / images / dataset -> trajectory + keyframes",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_input_arg(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if needed)")
    add_vo_args(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_rerun_arg(p, "frames, keyframe cameras and depths, the trajectory")
    add_depth_prior_args(p, "the SAM's depth for --matcher stvo, once per keyframe (default: the BA depth)")
    p.set_defaults(func=run)


def run_options(args: argparse.Namespace, rerun: str | None = None, rerun_log=None):
    """``(FramesOptions, CameraOptions, OdometryOptions)`` (:mod:`stvo_map.pipeline`) of the values
    :func:`~stvo_map.commands.args.add_vo_args` parsed into ``args`` (``run`` and ``all``); the SAM's
    depth prior where the command has its options (``run``; ``all`` sets its ``only_stvo`` and ``model``:
    :class:`~stvo_map.pipeline.DepthPriorOptions`)."""
    from stvo_map.pipeline import CameraOptions, DepthPriorOptions, FramesOptions, OdometryOptions

    prior = DepthPriorOptions(args.depth_prior, args.depth_weights, args.depth_encoder, args.depth_input_size) \
        if hasattr(args, "depth_prior") else DepthPriorOptions()
    return (FramesOptions(args.input, args.stride, args.max_frames, args.resize, order=args.order, quiet=args.quiet),
            CameraOptions(args.calib, args.intrinsics, args.calib_model, args.quiet),
            OdometryOptions(args.out, preset=args.preset, overrides=list(args.set), frontend=args.frontend,
                            matcher=args.matcher, weights=args.weights, device=args.device, gt=args.gt,
                            global_opt=not args.no_global_opt, depth_prior=prior, rerun=rerun,
                            rerun_log=rerun_log, quiet=args.quiet))


def run(args: argparse.Namespace) -> int:
    from stvo_map.pipeline import run_vo

    fr, cam, vo = run_options(args, rerun=args.rerun, rerun_log=getattr(args, "rerun_log", None))
    return run_vo(fr, cam, vo).exit_code
