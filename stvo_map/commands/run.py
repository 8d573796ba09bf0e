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
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from stvo.errors import InputError, STVOError, TrackingError
from stvo.io.run_dir import ATE_JSON, CALIB_ESTIMATED_FILE, KEYFRAMES_FILE, RUN_JSON, TRAJECTORY_FILE, TRAJECTORY_VO_FILE, RunDir
from stvo.net.checkpoint_record import auto_verdict, read_checkpoint_record
from stvo.utils.atomic import write_json_atomic, write_text_atomic
from stvo.utils.interrupt import current as current_stop
from stvo_map.commands.args import CALIB_AUTO, CALIB_GUESS, add_input_arg, add_rerun_arg, add_vo_args, parse_intrinsics, parse_resize
from stvo_map.commands.depth_args import add_depth_prior_args, depth_prior_info, load_depth_prior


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


# ----------------------------------------------------------------------------------------------
def _abspath(path: str | None) -> str | None:
    return None if path is None else os.path.abspath(path)


def _self_calibrate(args, end: int | None) -> dict:
    """``--calib auto`` (or the default for an unknown camera): COLMAP self-calibration on the
    input's tracked keyframes (:func:`stvo_map.calib.self_calib.calibrate_input`); InputError when the
    estimate cannot be trusted."""
    from stvo_map.calib.self_calib import CALIB_MODELS, SelfCalibConfig, calibrate_input

    return calibrate_input(args.input, stride=args.stride, end=end, resize=parse_resize(args.resize),
                           config=SelfCalibConfig(camera_model=CALIB_MODELS[args.calib_model]),
                           progress=not args.quiet)


def intrinsics_source(src, calib, intrinsics, calib_auto: dict | None) -> tuple[str, str, list[str]]:
    """Where the camera came from: ``(source, line, warnings)``; source is one of ``calib file``,
    ``--intrinsics``, ``dataset``, ``calib auto``, ``exif``, ``guess`` (a guess is a warning)."""
    if calib_auto is not None:
        und = calib_auto.get("undistort") or {}
        model = {"SIMPLE_RADIAL": "radial"}.get(calib_auto.get("camera_model"), "pinhole")
        line = (f"intrinsics: calib auto ({model}, confidence {calib_auto.get('confidence')}) -> fx "
                f"{calib_auto['native_intrinsics'][0]:.0f} px" +
                (f"; frames undistorted (k1 {calib_auto['calib'][4]:.4f} moves the corner "
                 f"{und['corner_displacement_px']:.1f} px)" if und.get("applied") else ""))
        return "calib auto", line, list(calib_auto.get("warnings") or [])
    if intrinsics is not None:
        return "--intrinsics", f"intrinsics: --intrinsics -> fx {src.native_intrinsics[0]:.0f} px", []
    if calib is not None:
        return "calib file", f"intrinsics: calib file {calib} -> fx {src.native_intrinsics[0]:.0f} px", []
    source = getattr(src, "intrinsics_source", "dataset")
    line = getattr(src, "intrinsics_note", None) or f"intrinsics: the {src.name} dataset's -> fx {src.native_intrinsics[0]:.0f} px"
    return source, line, [line] if source == "guess" else []




def _choose_matcher(name: str, cfg, weights: str | None) -> tuple[str, str]:
    """Resolve ``--matcher auto`` (module docstring): ``(matcher, why)``."""
    if name != "auto":
        return name, "requested"
    path = weights or cfg.stvo.weights
    if not (path and os.path.isfile(path)):
        return "dis", f"no STVO weights at {path}: using the classical dis matcher"
    if weights:  # a checkpoint the user chose
        return "stvo", f"weights given: {path}"
    record = read_checkpoint_record(path)
    verdict = auto_verdict(record)
    if verdict is None:
        return "stvo", f"weights found at {path}"
    pick, why = verdict
    return ("stvo" if pick else "dis"), why


def resolve_frontend(cfg, frontend: str, matcher: str, weights: str | None):
    """``(config, matcher, why)`` for ``--frontend`` / ``--matcher`` / ``--weights`` (module docstring):
    a matcher or weights asked for with a sparse preset run the dense frontend; with an explicit
    ``--frontend sparse`` they are an :class:`InputError`."""
    if frontend != "preset":
        cfg = cfg.override(frontend=frontend)
    if cfg.frontend == "sparse" and (matcher != "auto" or weights):
        asked = f"--matcher {matcher}" if matcher != "auto" else "--weights"
        if frontend == "sparse":
            raise InputError(f"{asked} is for a matcher of the dense frontend; the sparse frontend tracks its own "
                             "corners: leave it out, or pass --frontend dense")
        cfg = cfg.override(frontend="dense")  # a matcher asked for: the preset's values, the dense frontend
    if cfg.frontend == "sparse":
        return cfg, "klt", "the sparse frontend tracks KLT corners itself"
    return (cfg, *_choose_matcher(matcher, cfg, weights))


def run(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from stvo import __version__
    from stvo.data import open_input, read_trajectory, write_tum
    from stvo.utils.device import pick_device
    from stvo.utils.memory import peak_memory_mb
    from stvo.vo.config import load_preset
    from stvo.vo.matchers import build_matcher
    from stvo.vo.factory import make_odometry

    t_start = time.perf_counter()
    if not os.path.exists(args.input):
        raise InputError(f"input not found: {args.input}")
    if args.stride < 1:
        raise InputError(f"--stride must be >= 1, got {args.stride}")
    if args.max_frames is not None and args.max_frames < 1:
        raise InputError(f"--max-frames must be >= 1, got {args.max_frames}")
    out = Path(args.out)
    rd = RunDir(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder")
    if args.gt is not None and not os.path.isfile(args.gt):
        raise InputError(f"ground-truth file not found: {args.gt}")
    cfg = load_preset(args.preset, args.set)
    device = pick_device(None if args.device == "auto" else args.device)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True, warn_only=True)

    t = time.perf_counter()
    end = None if args.max_frames is None else args.max_frames * args.stride
    calib, intrinsics, calib_auto = args.calib, parse_intrinsics(args.intrinsics), None
    if calib == CALIB_GUESS:
        calib = None
    if calib == CALIB_AUTO:  # self-calibration (stvo_map.calib.self_calib); untrusted -> InputError, exit 2
        calib_auto = _self_calibrate(args, end)
        calib, intrinsics = None, calib_auto["calib"]
    src = open_input(args.input, calib=calib, intrinsics=intrinsics,
                     stride=args.stride, end=end, resize=parse_resize(args.resize))
    fallback = []
    if args.calib is None and intrinsics is None and getattr(src, "intrinsics_source", None) == "guess":
        # no calibration, no EXIF focal length: self-calibrate by default; a guess only when that fails
        if not args.quiet:
            print("stvo-map run: no calibration and no EXIF focal length: self-calibrating the camera "
                  "(--calib guess skips this)", file=sys.stderr)
        try:
            calib_auto = _self_calibrate(args, end)
        except InputError as e:
            fallback = [f"self-calibration could not be trusted ({e}); the camera is guessed"]
        else:
            intrinsics = calib_auto["calib"]
            src = open_input(args.input, calib=None, intrinsics=intrinsics,
                             stride=args.stride, end=end, resize=parse_resize(args.resize))
    intr_source, intr_line, intr_warnings = intrinsics_source(src, calib, intrinsics, calib_auto)
    intr_warnings = fallback + intr_warnings
    n_total = len(src)
    if n_total == 0:
        raise InputError(f"{args.input}: no frames selected")
    if n_total < cfg.warmup:
        raise InputError(f"{args.input}: only {n_total} frames; the VO needs at least {cfg.warmup} "
                         f"(preset '{args.preset}' warmup) to initialise")
    open_s = time.perf_counter() - t
    from viewers.rerun_log import rerun_for

    rlog, rlog_owned = rerun_for(args)  # before the long part: a missing rerun-sdk fails at once
    cfg, matcher_name, matcher_why = resolve_frontend(cfg, args.frontend, args.matcher, args.weights)
    if args.depth_prior != "none" and matcher_name != "stvo":
        raise InputError(f"--depth-prior is the SAM's depth of the stvo matcher; the matcher is {matcher_name} "
                         f"({matcher_why}): pass --frontend dense --matcher stvo --weights PATH")
    depth_prior = load_depth_prior(args, device)
    matcher = None if cfg.frontend == "sparse" else build_matcher(matcher_name, cfg, device=device,
                                                                  weights=args.weights, depth_prior=depth_prior)
    vo = make_odometry(cfg, matcher, device, intrinsics=src.intrinsics)

    W, H = src.image_size
    from stvo.data.preprocess import describe_resize

    info = {
        "version": __version__,
        "command": "stvo-map run",
        "inputs": {
            # absolute paths, so that later commands (colmap-check, render) work from any folder
            "input": _abspath(args.input), "format": src.name, "frames_selected": n_total, "stride": args.stride,
            "max_frames": args.max_frames, "working_size": [W, H], "native_size": list(src.native_size),
            "resize": describe_resize(parse_resize(args.resize), src.native_size, (W, H)),  # parse_resize reads it back
            "intrinsics": [float(v) for v in src.intrinsics], "calib": _abspath(calib), "gt": _abspath(args.gt),
            "intrinsics_arg": intrinsics,  # raw --intrinsics (with distortion), or the --calib auto estimate
            "native_intrinsics": [float(v) for v in src.native_intrinsics],
            "distortion": [float(v) for v in src.distortion],
            "intrinsics_source": intr_source, "intrinsics_note": intr_line, "undistorted": src.undistorts,
        },
        "matcher": {"name": matcher_name, "why": matcher_why, "requested": args.matcher,
                    "weights": getattr(matcher, "weights_path", None)},
        "depth_prior": depth_prior_info(depth_prior),
        "preset": args.preset,
        "config": cfg.to_dict(),
        "device": str(device),
    }
    if calib_auto is not None:
        info["calib_auto"] = calib_auto
    # a guessed camera or a disagreement with EXIF is a warning (printed even with --quiet); the
    # camera and its source are the summary's "camera" line
    for w in intr_warnings:
        print(f"stvo-map run: warning: {w}", file=sys.stderr)
    from stvo.vo.quality import TrackingQuality
    from stvo_map.summary import breaks_text, print_lines, run_end_lines, start_lines

    if not args.quiet:
        print_lines(start_lines(info))
    quality, quality_s = TrackingQuality(), 0.0  # ok / weak / lost per frame (watches; the poses do not change)
    n_done = 0
    t_track = time.perf_counter()
    status, error = "ok", None
    stop, crash = current_stop(), None  # the command line's interrupt policy (stvo.utils.interrupt)
    with stop.unit("frame"):
        bar = tqdm(total=n_total, unit="frame", desc="stvo-map run", disable=args.quiet, dynamic_ncols=True,
                   file=sys.stderr)
        try:
            for frame in src:
                if stop.requested:  # also a stop during the start-up: no frame tracked
                    break
                vo.track(frame)
                t_q = time.perf_counter()
                quality.push(frame.image)
                quality_s += time.perf_counter() - t_q
                n_done += 1
                bar.update(1)
                if rlog is not None:
                    rlog.log_frame(n_done - 1, frame.image)
                if n_done % 10 == 0:
                    bar.set_postfix(keyframes=vo.n_keyframes)
                if stop.requested:
                    break
        except Exception as e:  # noqa: BLE001 - a bug: keep what the VO has, then the one-line message
            crash = e
        finally:
            bar.close()
        partial = (stop.requested and n_done < n_total) or crash is not None
    track_s = time.perf_counter() - t_track
    # from here on a stop waits for the VO's final optimisation (it poses every frame tracked) and the
    # outputs: run.json records what there is
    stop.enter("stage (the poses of the frames tracked so far)")

    result, failure = None, None
    if not args.quiet:  # no bar inside (one call): say what the wait is for
        print(f"stvo-map run: {n_done} frames tracked in {track_s:.0f} s; final bundle adjustment, poses of the "
              "ordinary frames" + (" and track refinement" if cfg.refine.enabled else "") + " ...",
              file=sys.stderr, flush=True)
    try:
        result = vo.terminate(partial=partial)
        partial = partial or bool(result.partial)  # a stop while finishing: the VO left its refinement out
    except (TrackingError, InputError) as e:
        status, error, failure = ("stopped" if stop.requested else "failed"), str(e), e
    except Exception as e:  # noqa: BLE001 - a bug at the end: run.json still records the run
        crash = crash or e
    if crash is not None:
        status, error, failure = "error", f"{type(crash).__name__}: {crash}", crash
    total_s = time.perf_counter() - t_start
    min_inliers = cfg.sparse.min_pnp_inliers
    for k, n in getattr(vo, "pnp_inliers", {}).items():  # the sparse frontend's own evidence
        if n < min_inliers:
            quality.mark(k, "weak", f"{n} PnP inliers (< {min_inliers})")
    tracking = quality.summary(getattr(vo, "source_index", None))
    global_opt, vo_T_wc = None, None
    if result is not None and not partial and crash is None and not args.no_global_opt:
        try:  # loop closure, relocalization across lost frames, pose graph, global BA (stvo.globalopt)
            global_opt, vo_T_wc, result = _global_opt(result, tracking, args.quiet)
        except Exception as e:  # noqa: BLE001 - a bug in the stage: the VO's outputs are still written
            crash = e
            status, error, failure = "error", f"{type(e).__name__}: {e}", e
        total_s = time.perf_counter() - t_start
    info.update({
        "status": status,
        "error": error,
        "partial": partial,
        "frames": n_done,
        "keyframes": 0 if result is None else len(result.keyframes),
        "seconds": {"open": open_s, "tracking": track_s, "quality": round(quality_s, 4), "total": total_s,
                    **({} if global_opt is None else {"global_opt": global_opt["seconds"]["total"]}),
                    **({} if result is None else {k: round(v, 4) for k, v in result.stats["seconds"].items()})},
        "frames_per_second": n_done / track_s if track_s > 0 else None,
        "peak_memory_mb": peak_memory_mb(),
        "peak_gpu_memory_mb": (torch.cuda.max_memory_allocated() / 2**20) if device.type == "cuda" else None,
        "sam_depth_keyframes": getattr(matcher, "n_prior_keyframes", None) if depth_prior is not None else None,
        "warnings": intr_warnings + ([] if result is None else result.warnings) + (
            [] if global_opt is None else global_opt.pop("warnings")) + (
            [f"tracking broke or was weak at {breaks_text(tracking['breaks'])}: poses there (and the scale after a "
             f"lost span) are not to be trusted ({RUN_JSON} tracking_breaks)"] if tracking["breaks"] else []),
        "tracking_quality": tracking,
        "tracking_breaks": tracking["breaks"],
        "global_opt": global_opt,  # None when it did not run (--no-global-opt, a partial run)
        "stats": None if result is None else {k: v for k, v in result.stats.items() if k != "seconds"},
        "outputs": [],
    })
    if result is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_tum(rd.trajectory, result.timestamps, result.T_wc)
        if vo_T_wc is not None:  # the VO's own poses, before the global optimization
            write_tum(rd.trajectory_vo, result.timestamps, vo_T_wc)
            info["outputs"].append(TRAJECTORY_VO_FILE)
        result.keyframes.save(rd.keyframes)
        info["outputs"] += [TRAJECTORY_FILE, KEYFRAMES_FILE]
        if rlog is not None:
            rlog.log_trajectory(result.T_wc, src.intrinsics, (H, W))
            rlog.log_keyframes(result.keyframes)
        gt = None
        if args.gt is not None:
            gt = read_trajectory(args.gt)
        elif src.has_ground_truth:
            gt = src.ground_truth()
        if gt is not None and gt[0] is not None:
            info["ate"] = _write_ate(rd.ate, result, gt, partial)
            if vo_T_wc is not None and info["ate"] is not None and "rmse" in info["ate"]:
                from dataclasses import replace

                vo_ate = _write_ate(None, replace(result, T_wc=vo_T_wc), gt, partial)
                info["global_opt"]["ate_rmse_vo"] = vo_ate.get("rmse")
            if info["ate"] is not None:
                info["outputs"].append(ATE_JSON)
    if rlog is not None and rlog_owned:
        rlog.close()
    out.mkdir(parents=True, exist_ok=True)
    if calib_auto is not None:
        from stvo.data.calib import write_calib

        write_calib(rd.calib_estimated, calib_auto["native_intrinsics"], calib_auto["calib"][4:])
        info["outputs"].append(CALIB_ESTIMATED_FILE)
    write_json_atomic(rd.info, info)
    if status == "stopped":  # stopped before the VO could initialise: run.json says so
        print(f"stvo-map run: stopped after {n_done} frames, before tracking could start ({error}); "
              f"nothing but {rd.info.name} written", file=sys.stderr)
        return stop.exit_code
    if failure is not None:
        raise failure  # after run.json recorded it (a bug's traceback: the command line's error.log)
    if not args.quiet:
        print_lines(run_end_lines(info, out))
    return stop.exit_code if partial else 0


def _global_opt(result, tracking: dict, quiet: bool):
    """The global-optimization stage on the VO's result (:func:`stvo.globalopt.global_optimize`, cuts
    at the lost frames of ``tracking``): ``(run.json record with its warnings, the VO's T_wc, the
    corrected result)``."""
    from dataclasses import replace

    from stvo.globalopt import GlobalOptConfig, global_optimize
    from stvo.globalopt.segments import cut_frames

    if not quiet:
        print(f"stvo-map run: global optimization of {len(result.keyframes)} keyframes (loop closure, "
              "relocalization, pose graph, bundle adjustment) ...", file=sys.stderr, flush=True)
    cfg = GlobalOptConfig()
    go = global_optimize(result.keyframes, result.T_wc, cut_frames(tracking), cfg)
    record = {"config": cfg.to_dict(), **go.record, "warnings": go.warnings}
    if not quiet:
        print(f"stvo-map run: global optimization: {record['loops']} loops, {record['relocalizations']} "
              f"relocalizations, {record['segments']} segment(s) ({record['merged']} merged) in "
              f"{record['seconds']['total']:.1f} s", file=sys.stderr, flush=True)
    return record, result.T_wc, replace(result, T_wc=go.T_wc, keyframes=go.keyframes)


def _write_ate(path: Path | None, result, gt, partial: bool) -> dict | None:
    """Sim(3) ATE of the estimate against ``gt = (timestamps, T_wc)`` (written to ``path`` unless
    None); None when it cannot be computed."""
    from stvo.eval.ate import ate

    try:
        r = ate(result.timestamps, result.T_wc, gt[0], gt[1], align="sim3")
    except STVOError as e:
        return {"error": str(e)}
    pos = gt[1][:, :3, 3]
    d = {"rmse": r.rmse, "mean": r.mean, "median": r.median, "max": r.max, "n_matched": r.n_matched,
         "scale": r.scale, "alignment": np.asarray(r.alignment).tolist(), "align": "sim3",
         "gt_path_length": float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()), "partial": partial}
    if path is not None:
        write_text_atomic(path, json.dumps(d, indent=2) + "\n")
    return d

