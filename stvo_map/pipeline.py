"""The stvo-map pipeline, one function per stage, in the order the data flows:

    frames -> calibration -> odometry -> global optimization -> keyframe depth -> fusion -> exports
           -> checks -> report

Each stage takes an options dataclass (built by the commands from their arguments,
:mod:`stvo_map.commands`) and the previous stage's typed result, and returns its own. From the
odometry on, a stage writes its files into the run folder and the next one reads them from there,
through :mod:`stvo.io.run_dir` (``RunDir``, ``MapDir``, ``RenderDir``), so each reruns alone on an
existing run folder (the global optimization reads the VO's result back even in the chain; the map
stages, given no previous result, read it from the folder).

    stage              reads                              writes
    frames             INPUT                              -
    calibration        INPUT                              (calib_estimated.txt, with run.json)
    odometry           the frames                         trajectory_vo_tum.txt, keyframes_vo.npz,
                                                          ate.json, run.json
    global optim.      trajectory_vo_tum.txt,             trajectory_tum.txt, keyframes.npz,
                       keyframes_vo.npz, run.json         ate.json, run.json (global_opt)
    keyframe depth     keyframes.npz, run.json            map/depths.npz (--depth mvs)
    fusion             keyframes.npz, map/depths.npz      map/mesh.*, map/points.ply, map/cameras.glb
    exports            the fusion (alone: fused again     map/colmap/, map/nerfstudio/, map/map.json
                       from map/depths.npz)
    checks             run.json, trajectory_tum.txt       colmap_check.json, colmap_sfm/, colmap_trajectory_tum.txt
    report             the run folder                     render/*.png, render/render.json, report.html

The checks run before the report so that the report shows them. The commands chain the stages
(:func:`run_vo` and :func:`fuse_map` at the end of this module; ``stvo_map.commands``): ``run`` =
frames .. global optimization; ``global-opt`` = the global optimization again on a run folder;
``fuse`` = keyframe depth, fusion, exports; ``colmap-check`` = checks; ``render`` = report; ``all`` =
all of them in order; ``bench`` runs ``run`` per sequence, ``batch`` each command as a Ray task.

Interrupts (:mod:`stvo.utils.interrupt`): every stage looks at the stop policy once per unit of
work; a stopped stage writes what is complete with ``"partial": true`` and its chain returns
``stop.exit_code`` (130 / 143); ``all`` starts no later stage after a stop.
"""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stvo.data.preprocess import AUTO_RESIZE
from stvo.errors import InputError, STVOError, TrackingError
from stvo.io.run_dir import (ATE_JSON, CALIB_ESTIMATED_FILE, CAMERAS_FILE, COLMAP_DIR, DEPTHS_FILE, KEYFRAMES_FILE,
                             KEYFRAMES_VO_FILE, MAP_JSON, NERFSTUDIO_DIR, POINTS_FILE, RUN_JSON, TRAJECTORY_FILE,
                             TRAJECTORY_VO_FILE,
                             MapDir, RunDir, mesh_file)
from stvo.utils.atomic import write_json_atomic, write_text_atomic
from stvo.utils.interrupt import StopRequested, current as current_stop, stop_requested
from stvo_map.commands.args import CALIB_AUTO, CALIB_GUESS, parse_intrinsics, parse_resize
from stvo_map.export.mesh import MESH_FORMATS


# ==============================================================================================
# 1. frames: which frames of which input
# ``--order``: the frames in the input's order (file names for image folders), or an image folder
# ordered by retrieval and verified matches (stvo.globalopt.ordering).
ORDER_NAME, ORDER_RETRIEVAL = "name", "retrieval"
ORDERS = (ORDER_NAME, ORDER_RETRIEVAL)


@dataclass
class FramesOptions:
    """``INPUT``, ``--stride``, ``--max-frames``, ``--resize``, ``--order`` of ``run`` / ``all``."""

    input: str
    stride: int = 1
    max_frames: int | None = None
    resize: str | None = AUTO_RESIZE
    order: str = ORDER_NAME
    quiet: bool = False


@dataclass
class Frames:
    """The frame selection: every ``stride``-th raw frame before ``end``, at the working size ``resize``
    (parsed: :func:`stvo_map.commands.args.parse_resize`); ``order``: with ``--order retrieval``, the
    :class:`~stvo.globalopt.ordering.FrameOrder` the frames are tracked in (None: the input's order)."""

    input: str
    stride: int
    max_frames: int | None
    end: int | None
    resize: object
    order: object = None
    order_record: dict | None = None


def frames(opts: FramesOptions) -> Frames:
    """Check the input and the frame selection (InputError: a missing input, a bad stride or count)."""
    if not os.path.exists(opts.input):
        raise InputError(f"input not found: {opts.input}")
    if opts.stride < 1:
        raise InputError(f"--stride must be >= 1, got {opts.stride}")
    if opts.max_frames is not None and opts.max_frames < 1:
        raise InputError(f"--max-frames must be >= 1, got {opts.max_frames}")
    if opts.order not in ORDERS:
        raise InputError(f"--order must be one of {', '.join(ORDERS)}, got {opts.order}")
    end = None if opts.max_frames is None else opts.max_frames * opts.stride
    fr = Frames(opts.input, opts.stride, opts.max_frames, end, opts.resize)
    if opts.order == ORDER_RETRIEVAL:
        fr.order, fr.order_record = _retrieval_order(fr, opts.quiet)
    return fr


def _retrieval_order(fr: Frames, quiet: bool):
    """The order of an image folder's selected frames by retrieval and verified matches
    (:func:`stvo.globalopt.ordering.order_frames`, on the frames at the working size): ``(FrameOrder,
    run.json frame_order)``; InputError for an input that is not an image folder."""
    from stvo.data import open_input
    from stvo.globalopt.ordering import OrderConfig, order_frames

    src = open_input(fr.input, intrinsics=[1.0, 1.0, 0.0, 0.0], stride=fr.stride, end=fr.end,
                     resize=parse_resize(fr.resize))  # any distortion-free camera: the same pixels
    if src.name != "images":
        raise InputError(f"--order {ORDER_RETRIEVAL} is for image folders; {fr.input} is a {src.name} input, "
                         "whose frames come in capture order")
    if not quiet:
        print(f"stvo-map run: ordering {len(src)} images by retrieval and verified matches (--order "
              f"{ORDER_RETRIEVAL}) ...", file=sys.stderr, flush=True)
    cfg = OrderConfig()
    fo = order_frames((f.image for f in src), cfg)
    names = [src.files[int(r)].name for r in src.source_indices]
    record = {**fo.record(names), "source_index": src.source_indices[fo.order].tolist(), "config": cfg.to_dict()}
    if not quiet:
        print(f"stvo-map run: order: {len(fo.components)} component(s) ({', '.join(map(str, record['components']))} "
              f"images), {len(record['breaks'])} step(s) without a verified match, in "
              f"{fo.seconds['total']:.1f} s", file=sys.stderr, flush=True)
    return fo, record


def _open(fr: Frames, **kwargs):
    """The input opened (:func:`stvo.data.open_input`) with the frame selection, in the frames' order."""
    from stvo.data import open_input

    src = open_input(fr.input, stride=fr.stride, end=fr.end, resize=parse_resize(fr.resize), **kwargs)
    if fr.order is not None:
        src.reorder(fr.order.order)
    return src


# ==============================================================================================
# 2. calibration: the camera (a file, --intrinsics, the dataset's, EXIF, self-calibration, a guess)
@dataclass
class CameraOptions:
    """``--calib FILE|auto|guess``, ``--intrinsics``, ``--calib-model``."""

    calib: str | None = None
    intrinsics: str | None = None
    calib_model: str = "auto"
    quiet: bool = False


@dataclass
class Camera:
    """The input opened with its camera.

    Attributes:
        source: the frame source (:func:`stvo.data.open_input`) with these intrinsics.
        calib: the calibration file used (None: none).
        intrinsics: the raw ``--intrinsics`` values or the self-calibration's estimate (None: none).
        calib_auto: the self-calibration's record (run.json ``calib_auto``), None when it did not run.
        source_name / line / warnings: where the camera came from (:func:`intrinsics_source`).
    """

    source: object
    calib: str | None
    intrinsics: list[float] | None
    calib_auto: dict | None
    source_name: str
    line: str
    warnings: list[str]


def calibration(fr: Frames, opts: CameraOptions) -> Camera:
    """The camera of the frames: ``--calib auto`` self-calibrates (:mod:`stvo_map.calib.self_calib`;
    untrusted -> InputError, exit 2); an input with no calibration, no ``--intrinsics`` and no EXIF
    focal length is self-calibrated too, and guessed (a warning) when that cannot be trusted."""
    from stvo.data import open_input

    calib, intrinsics, calib_auto, calib_src = opts.calib, parse_intrinsics(opts.intrinsics), None, None
    if calib == CALIB_GUESS:
        calib = None
    if calib == CALIB_AUTO:
        calib_auto, calib_src = _self_calibrate(fr, opts)
        calib, intrinsics = None, calib_auto["calib"]
    src = _open(fr, calib=calib, intrinsics=intrinsics)
    if calib_src is not None:
        src.reuse_images(calib_src)  # the frames self-calibration decoded are not decoded again
    fallback = []
    if opts.calib is None and intrinsics is None and getattr(src, "intrinsics_source", None) == "guess":
        # no calibration, no EXIF focal length: self-calibrate by default; a guess only when that fails
        if not opts.quiet:
            print("stvo-map run: no calibration and no EXIF focal length: self-calibrating the camera "
                  "(--calib guess skips this)", file=sys.stderr)
        try:
            calib_auto, calib_src = _self_calibrate(fr, opts, source=src)  # the guessed camera's reader
        except InputError as e:
            fallback = [f"self-calibration could not be trusted ({e}); the camera is guessed"]
        else:
            intrinsics = calib_auto["calib"]
            src = _open(fr, calib=None, intrinsics=intrinsics)
            src.reuse_images(calib_src)  # the frames self-calibration decoded are not decoded again
    name, line, warnings = intrinsics_source(src, calib, intrinsics, calib_auto)
    return Camera(src, calib, intrinsics, calib_auto, name, line, fallback + warnings)


def _self_calibrate(fr: Frames, opts: CameraOptions, source=None) -> tuple[dict, object]:
    """COLMAP self-calibration on the input's tracked keyframes
    (:func:`stvo_map.calib.self_calib.calibrate_input`); InputError when it cannot be trusted.

    ``source``: the input already opened with a distortion-free camera (else it is opened here).
    Returns the estimate and that reader, which holds the frames it decoded for the VO's reader to
    take (:meth:`~stvo.data.frame.FrameSource.reuse_images`)."""
    from stvo.data import open_input
    from stvo_map.calib.self_calib import CALIB_MODELS, SelfCalibConfig, calibrate_input

    if source is None or source.undistorts:
        source = _open(fr, intrinsics=[1.0, 1.0, 0.0, 0.0])  # any distortion-free camera: the same pixels
    source.hold_images()
    try:
        est = calibrate_input(fr.input, stride=fr.stride, end=fr.end, resize=parse_resize(fr.resize),
                              config=SelfCalibConfig(camera_model=CALIB_MODELS[opts.calib_model]),
                              progress=not opts.quiet, source=source)
    except BaseException:
        source.release_images()
        raise
    return est, source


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


# ==============================================================================================
# 3. odometry: every frame tracked, the VO's final optimisation; the VO's result into the run folder
# ``run.json["command"]`` of the runs of the VO (whose keyframe depth is the VO's own estimate).
VO_RUN_COMMAND = "stvo-map run"


@dataclass
class DepthPriorOptions:
    """``--depth-prior``, ``--depth-weights``, ``--depth-encoder``, ``--depth-input-size``
    (:func:`stvo_map.commands.depth_args.load_depth_prior` reads these names).

    Attributes:
        only_stvo: the SAM takes the prior only when the matcher is ``stvo``, and the VO runs without
            it otherwise (``all``, whose prior is the map's too); False (``run``): another matcher
            with a prior is an :class:`InputError`.
        model: the model already loaded (``all``: the map's), used instead of loading the weights again.
    """

    depth_prior: str = "none"
    depth_weights: str | None = None
    depth_encoder: str = "vits"
    depth_input_size: int | None = None
    only_stvo: bool = False
    model: object = None


@dataclass
class OdometryOptions:
    """The VO options of ``run`` / ``all`` (:func:`stvo_map.commands.args.add_vo_args`) and the
    run folder.

    Attributes:
        out: the run folder. preset / overrides: ``--preset`` / ``--set``. frontend, matcher,
        weights, device, gt: as the options. global_opt: the global optimization after the VO
        (``--no-global-opt``: off). depth_prior: the SAM's depth (``--depth-prior``).
        rerun / rerun_log: a Rerun recording path, or a recording shared with the later stages.
    """

    out: str
    preset: str = "default"
    overrides: list[str] = field(default_factory=list)
    frontend: str = "preset"
    matcher: str = "auto"
    weights: str | None = None
    device: str = "auto"
    gt: str | None = None
    global_opt: bool = True
    depth_prior: DepthPriorOptions = field(default_factory=DepthPriorOptions)
    rerun: str | None = None
    rerun_log: object = None
    quiet: bool = False


@dataclass
class VOSetup:
    """The VO configuration resolved before the (slow) calibration: a bad preset fails first."""

    config: object
    device: object


def odometry_setup(opts: OdometryOptions) -> VOSetup:
    """Check the run folder and the ground truth, load the preset, pick the device, seed."""
    import torch

    from stvo.utils.device import pick_device
    from stvo.vo.config import load_preset

    out = Path(opts.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder")
    if opts.gt is not None and not os.path.isfile(opts.gt):
        raise InputError(f"ground-truth file not found: {opts.gt}")
    cfg = load_preset(opts.preset, opts.overrides)
    device = pick_device(None if opts.device == "auto" else opts.device)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True, warn_only=True)
    return VOSetup(cfg, device)


@dataclass
class Odometry:
    """The VO's result and the run record, as the odometry stage wrote them to the run folder.

    Attributes:
        result: the :class:`~stvo.vo.result.VOResult` (None: the VO could not finish).
        info: run.json as written (inputs, matcher, config, tracking, seconds, warnings);
            tracking: the tracking quality summary.
        status / error / failure: ``ok``, ``stopped``, ``failed`` or ``error``, its message and the
            exception raised after the run's files are written (None: none).
        partial: stopped before the last frame, or the VO left its refinement out.
        frames_done: frames tracked. seconds: open, tracking, quality; total_s: since the command began.
        gt: the ground truth ``(timestamps, T_wc)`` the VO was scored against (None: none).
        exit_code: the command's (0, or the stop's 130 / 143 after a partial run; set by :func:`run_vo`).
    """

    result: object
    info: dict
    tracking: dict
    status: str
    error: str | None
    failure: BaseException | None
    partial: bool
    frames_done: int
    seconds: dict
    total_s: float
    handles: dict = field(default_factory=dict)
    gt: object = None
    exit_code: int = 0


def odometry(fr: Frames, cam: Camera, opts: OdometryOptions, setup: VOSetup, t_start: float,
             open_s: float) -> Odometry:
    """Track every frame and run the VO's final optimisation (:func:`stvo.vo.factory.make_odometry`),
    then write the VO's result into the run folder ``opts.out`` (:func:`_save_vo`:
    ``trajectory_vo_tum.txt``, ``keyframes_vo.npz``, ``ate.json``, ``calib_estimated.txt``, run.json).

    A stop (Ctrl-C) ends the tracking after the current frame; the frames tracked are posed,
    ``partial`` says so. A tracking failure or a bug is recorded (``status``, ``failure``): the
    files are still written, and :func:`run_vo` raises it after the global optimization stage.
    """
    from tqdm import tqdm

    from stvo import __version__
    from stvo.data.preprocess import describe_resize
    from stvo.vo.matchers import build_matcher
    from stvo.vo.factory import make_odometry
    from stvo.vo.quality import TrackingQuality
    from stvo_map.commands.depth_args import depth_prior_info, load_depth_prior
    from stvo_map.summary import print_lines, start_lines
    from viewers.rerun_log import rerun_for

    cfg, device, src = setup.config, setup.device, cam.source
    n_total = len(src)
    if n_total == 0:
        raise InputError(f"{fr.input}: no frames selected")
    if n_total < cfg.warmup:
        raise InputError(f"{fr.input}: only {n_total} frames; the VO needs at least {cfg.warmup} "
                         f"(preset '{opts.preset}' warmup) to initialise")
    rlog, rlog_owned = rerun_for(opts)  # before the long part: a missing rerun-sdk fails at once
    cfg, matcher_name, matcher_why = resolve_frontend(cfg, opts.frontend, opts.matcher, opts.weights)
    prior = opts.depth_prior
    if prior.depth_prior != "none" and matcher_name != "stvo":
        if not prior.only_stvo:
            raise InputError(f"--depth-prior is the SAM's depth of the stvo matcher; the matcher is {matcher_name} "
                             f"({matcher_why}): pass --frontend dense --matcher stvo --weights PATH")
        prior = DepthPriorOptions()  # `all`: the prior is the map's only
    depth_prior = prior.model if prior.depth_prior != "none" and prior.model is not None else \
        load_depth_prior(prior, device)
    matcher = None if cfg.frontend == "sparse" else build_matcher(matcher_name, cfg, device=device,
                                                                  weights=opts.weights, depth_prior=depth_prior)
    vo = make_odometry(cfg, matcher, device, intrinsics=src.intrinsics)

    W, H = src.image_size
    info = {
        "version": __version__,
        "command": VO_RUN_COMMAND,
        "inputs": {
            # absolute paths, so that later commands (colmap-check, render) work from any folder
            "input": _abspath(fr.input), "format": src.name, "frames_selected": n_total, "stride": fr.stride,
            "max_frames": fr.max_frames, "working_size": [W, H], "native_size": list(src.native_size),
            "resize": describe_resize(parse_resize(fr.resize), src.native_size, (W, H)),  # parse_resize reads it back
            "intrinsics": [float(v) for v in src.intrinsics], "calib": _abspath(cam.calib), "gt": _abspath(opts.gt),
            "intrinsics_arg": cam.intrinsics,  # raw --intrinsics (with distortion), or the --calib auto estimate
            "native_intrinsics": [float(v) for v in src.native_intrinsics],
            "distortion": [float(v) for v in src.distortion],
            "intrinsics_source": cam.source_name, "intrinsics_note": cam.line, "undistorted": src.undistorts,
        },
        "matcher": {"name": matcher_name, "why": matcher_why, "requested": opts.matcher,
                    "weights": getattr(matcher, "weights_path", None)},
        "depth_prior": depth_prior_info(depth_prior),
        "preset": opts.preset,
        "config": cfg.to_dict(),
        "device": str(device),
    }
    if cam.calib_auto is not None:
        info["calib_auto"] = cam.calib_auto
    # a guessed camera or a disagreement with EXIF is a warning (printed even with --quiet); the
    # camera and its source are the summary's "camera" line
    for w in cam.warnings:
        print(f"stvo-map run: warning: {w}", file=sys.stderr)
    if not opts.quiet:
        print_lines(start_lines(info))
    quality, quality_s = TrackingQuality(), 0.0  # ok / weak / lost per frame (watches; the poses do not change)
    n_done = 0
    t_track = time.perf_counter()
    status, error = "ok", None
    stop, crash = current_stop(), None  # the command line's interrupt policy (stvo.utils.interrupt)
    with stop.unit("frame"):
        bar = tqdm(total=n_total, unit="frame", desc="stvo-map run", disable=opts.quiet, dynamic_ncols=True,
                   file=sys.stderr)
        try:
            for frame in src:
                if stop.requested:  # also a stop during the start-up: no frame tracked
                    break
                t_q = time.perf_counter()
                lost = quality.push(frame.image) == "lost"  # before the VO: a lost frame is relocalized
                quality_s += time.perf_counter() - t_q
                if lost:  # the frontend looks it up among its keyframes (stvo.vo.reloc)
                    vo.track(frame, lost=True)
                    for rec in getattr(vo, "relocalizations", [])[len(quality.relocalized):]:
                        quality.relocalized_online(rec)
                else:
                    vo.track(frame)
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
    if not opts.quiet:  # no bar inside (one call): say what the wait is for
        print(f"stvo-map run: {n_done} frames tracked in {track_s:.0f} s; final bundle adjustment, poses of the "
              "ordinary frames" + (" and track refinement" if cfg.refine.enabled else "") + " ...",
              file=sys.stderr, flush=True)
    try:
        result = vo.finish(partial=partial)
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
    if fr.order is not None:  # tracked in another order (--order retrieval): the files in the frames' own
        from stvo.globalopt.ordering import in_own_order

        info["frame_order"] = fr.order_record  # the tracked stream's order (tracking_quality indexes it)
        if result is not None:
            result, _ = in_own_order(result, src.timestamps)
    odo = Odometry(result, info, tracking, status, error, failure, partial, n_done,
                   {"open": open_s, "tracking": track_s, "quality": round(quality_s, 4)}, total_s,
                   handles={"source": src, "rlog": rlog, "rlog_owned": rlog_owned, "matcher": matcher,
                            "depth_prior": depth_prior, "device": device, "camera": cam, "size": (W, H)})
    _save_vo(RunDir(opts.out), odo, opts)
    return odo


def _abspath(path: str | None) -> str | None:
    return None if path is None else os.path.abspath(path)


def choose_matcher(name: str, cfg, weights: str | None) -> tuple[str, str]:
    """Resolve ``--matcher auto``: ``(matcher, why)``. ``auto`` picks ``stvo`` when ``weights`` is
    given, or when the project checkpoint exists and its record (``stvo.json`` beside it) shows it
    more accurate than ``dis`` on its real evaluation sequence; otherwise ``dis``."""
    from stvo.net.checkpoint_record import auto_verdict, read_checkpoint_record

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
    """``(config, matcher, why)`` for ``--frontend`` / ``--matcher`` / ``--weights``: a matcher or
    weights asked for with a sparse preset run the dense frontend; with an explicit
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
    return (cfg, *choose_matcher(matcher, cfg, weights))


def write_ate(path: Path | None, timestamps, T_wc, gt, partial: bool) -> dict | None:
    """Sim(3) ATE of the estimate ``(timestamps (N,), T_wc (N, 4, 4))`` against ``gt = (timestamps,
    T_wc)`` (written to ``path`` unless None); ``{"error": ...}`` when it cannot be computed."""
    from stvo.eval.ate import ate

    try:
        r = ate(timestamps, T_wc, gt[0], gt[1], align="sim3")
    except STVOError as e:
        return {"error": str(e)}
    pos = gt[1][:, :3, 3]
    d = {"rmse": r.rmse, "mean": r.mean, "median": r.median, "max": r.max, "n_matched": r.n_matched,
         "scale": r.scale, "alignment": np.asarray(r.alignment).tolist(), "align": "sim3",
         "gt_path_length": float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()), "partial": partial}
    if path is not None:
        write_text_atomic(path, json.dumps(d, indent=2) + "\n")
    return d


def _save_vo(run: RunDir, odo: Odometry, opts: OdometryOptions) -> None:
    """Write the odometry stage's files, each atomically, run.json last: ``trajectory_vo_tum.txt``
    and ``keyframes_vo.npz`` (the VO's poses and keyframes: the global optimization's input),
    ``ate.json`` (with ground truth: the VO's), ``calib_estimated.txt`` (self-calibrated),
    ``run.json`` (the VO's record; the global optimization stage completes it)."""
    import torch

    from stvo.data import read_trajectory, write_tum
    from stvo.utils.memory import peak_memory_mb
    from stvo_map.summary import breaks_text

    h, info, result, tracking = odo.handles, odo.info, odo.result, odo.tracking
    src, device, cam = h["source"], h["device"], h["camera"]
    info.update({
        "status": odo.status,
        "error": odo.error,
        "partial": odo.partial,
        "frames": odo.frames_done,
        "keyframes": 0 if result is None else len(result.keyframes),
        "seconds": {**odo.seconds, "total": odo.total_s,
                    **({} if result is None else {k: round(v, 4) for k, v in result.stats["seconds"].items()})},
        "frames_per_second": odo.frames_done / odo.seconds["tracking"] if odo.seconds["tracking"] > 0 else None,
        "peak_memory_mb": peak_memory_mb(),
        "peak_gpu_memory_mb": (torch.cuda.max_memory_allocated() / 2**20) if device.type == "cuda" else None,
        "sam_depth_keyframes": (getattr(h["matcher"], "n_prior_keyframes", None) if h["depth_prior"] is not None
                                else None),
        "warnings": cam.warnings + ([] if result is None else result.warnings) + (
            [f"tracking broke or was weak at {breaks_text(tracking['breaks'])}: poses there (and the scale after a "
             f"lost span) are not to be trusted ({RUN_JSON} tracking_breaks)"] if tracking["breaks"] else []),
        "tracking_quality": tracking,
        "tracking_breaks": tracking["breaks"],
        # lost frames the VO posed online against an earlier keyframe (stvo.vo.reloc); the global
        # optimization's relocalizations across cuts are global_opt.relocalizations
        "online_relocalizations": tracking.get("online_relocalizations", []),
        "global_opt": None,  # the global optimization stage's record (None: it did not run)
        "stats": None if result is None else {k: v for k, v in result.stats.items() if k != "seconds"},
        "outputs": [],
    })
    run.path.mkdir(parents=True, exist_ok=True)
    if result is not None:
        write_tum(run.trajectory_vo, result.timestamps, result.T_wc)
        result.keyframes.save(run.keyframes_vo)
        info["outputs"] += [TRAJECTORY_VO_FILE, KEYFRAMES_VO_FILE]
        gt = read_trajectory(opts.gt) if opts.gt is not None else (src.ground_truth() if src.has_ground_truth else None)
        if gt is not None and gt[0] is not None:
            odo.gt = gt
            info["ate"] = write_ate(run.ate, result.timestamps, result.T_wc, gt, odo.partial)
            info["outputs"].append(ATE_JSON)
    if cam.calib_auto is not None:
        from stvo.data.calib import write_calib

        write_calib(run.calib_estimated, cam.calib_auto["native_intrinsics"], cam.calib_auto["calib"][4:])
        info["outputs"].append(CALIB_ESTIMATED_FILE)
    write_json_atomic(run.info, info)


# ==============================================================================================
# 4. global optimization: loop closure, relocalization across lost frames, Sim(3) pose graph,
#    global BA (stvo.globalopt), on the VO's result as the odometry stage wrote it
@dataclass
class GlobalOptOptions:
    """``run`` / ``all`` (on unless ``--no-global-opt``) and ``global-opt RUN_DIR``.

    Attributes:
        enabled: run the global optimization (False: the VO's result is the run's).
        strict: a run it cannot optimise (partial, failed) is an :class:`InputError` (``global-opt``)
            instead of the VO's result kept as the run's (``run``).
        quiet: no progress lines.
    """

    enabled: bool = True
    strict: bool = False
    quiet: bool = False


@dataclass
class GlobalOpt:
    """What the global optimization stage wrote: the run's trajectory and keyframes.

    Attributes:
        timestamps: (N,); T_wc: (N, 4, 4) camera-to-world of every frame; keyframes: the
            :class:`~stvo.vo.keyframe_set.KeyframeSet`.
        record: run.json ``global_opt`` (None: the optimization did not run); info: run.json as written.
        failure: a bug in the optimization (raised by the chain after the files are written), or None.
    """

    timestamps: np.ndarray
    T_wc: np.ndarray
    keyframes: object
    record: dict | None
    info: dict
    failure: BaseException | None = None


def global_optimization(run: RunDir, opts: GlobalOptOptions, odo: Odometry | None = None) -> GlobalOpt:
    """The global optimization (:func:`stvo.globalopt.global_optimize`, cut at the lost frames of
    run.json ``tracking_quality``) on the VO's result as the odometry stage wrote it
    (``trajectory_vo_tum.txt``, ``keyframes_vo.npz``: read back in the chain too, so that a rerun
    alone on the run folder writes the same files). Writes ``trajectory_tum.txt``, ``keyframes.npz``
    (the VO's files copied when the optimization is off, the run partial or failed, or nothing was
    verified), ``ate.json`` with ground truth, and run.json (``global_opt``, ``seconds``,
    ``warnings``, ``outputs``, ``ate``; a rerun replaces the earlier optimization's entries).

    ``odo``: the odometry stage's result in this process (its ground truth is taken from it);
    None: the ground truth is found as the report finds it (``--gt`` file or the dataset's).
    A bug in the optimization is recorded (run.json ``status`` ``error`` and ``global_opt_error``,
    ``GlobalOpt.failure``) and the VO's result kept.
    """
    from stvo.data import write_tum

    info = run.read_info()
    if info is None:
        raise InputError(f"{run.path}: no {RUN_JSON} (not a run folder of '{VO_RUN_COMMAND}')")
    before = info.get("global_opt") or {}  # an earlier optimization's record (a rerun replaces it)
    vo_status = "ok" if info.get("global_opt_error") else info.get("status")  # a bug of an earlier one: the VO's ok
    skip = _skip_reason(info, vo_status, opts)
    if skip is not None and opts.strict:
        raise InputError(f"{run.path}: {skip}: no global optimization")
    t, T_vo = run.read_trajectory(vo=True)
    kfs = run.load_keyframes(vo=True)
    record, failure, T_wc, kf_out = None, None, T_vo, kfs
    if skip is None:
        try:  # loop closure, relocalization across lost frames, pose graph, global BA (stvo.globalopt)
            record, T_wc, kf_out = _global_opt(kfs, T_vo, info.get("tracking_quality"), opts.quiet, odo is None,
                                               frame_order=info.get("frame_order"), inputs=info.get("inputs"))
        except Exception as e:  # noqa: BLE001 - a bug in the stage: the VO's result is the run's
            failure, T_wc, kf_out = e, T_vo, kfs
    if np.array_equal(T_wc, T_vo):  # nothing moved: the VO's file as written (no quaternion round trip)
        _copy_output(run.trajectory_vo, run.trajectory)
    else:
        write_tum(run.trajectory, t, T_wc)
    if kf_out is kfs or _same_keyframes(kf_out, kfs):
        _copy_output(run.keyframes_vo, run.keyframes, link=True)
    else:
        kf_out.save(run.keyframes)
    _record_global_opt(run, info, before, vo_status, record, failure, t, T_vo, T_wc, odo)
    return GlobalOpt(t, T_wc, kf_out, record, info, failure)


def _skip_reason(info: dict, vo_status: str | None, opts: GlobalOptOptions) -> str | None:
    """Why the global optimization does not run on this run (None: it runs)."""
    if not opts.enabled:
        return "switched off (--no-global-opt)"
    if vo_status != "ok":
        return f"the VO's status is {vo_status!r} ({info.get('error')})"
    if info.get("partial"):
        return f"the run is partial ({info.get('frames')} frames tracked before a stop)"
    return None


def _global_opt(keyframes, T_wc: np.ndarray, tracking: dict | None, quiet: bool, rerun: bool = False,
                frame_order: dict | None = None, inputs: dict | None = None):
    """The global optimization on the VO's keyframes and poses (:func:`stvo.globalopt.global_optimize`,
    cuts at the lost frames of ``tracking``): ``(run.json record with its warnings, corrected T_wc,
    corrected keyframes)``. ``frame_order``: run.json ``frame_order`` of a folder tracked in another
    order (``--order retrieval``): the optimization runs in the tracked order, its verified pairs
    are extra candidates, and the result comes back in the frames' own order."""
    from stvo.globalopt import GlobalOptConfig, global_optimize
    from stvo.globalopt.segments import cut_frames

    prog = "stvo-map global-opt" if rerun else "stvo-map run"
    if not quiet:
        print(f"{prog}: global optimization of {len(keyframes)} keyframes (loop closure, "
              "relocalization, pose graph, bundle adjustment) ...", file=sys.stderr, flush=True)
    cfg = GlobalOptConfig()
    rows, extra = None, None
    if frame_order is not None:  # the VO's stream order (stvo.globalopt.ordering)
        from stvo.globalopt.ordering import stream_pairs, stream_rows, to_stream

        rows = stream_rows(frame_order["order"], len(T_wc))
        keyframes, T_wc = to_stream(keyframes, T_wc, rows)
        extra = stream_pairs(frame_order["pairs"], frame_order["order"], len(T_wc))
    frames, refine_focal = _ba_frames(inputs, cfg.ba_pixels)
    go = global_optimize(keyframes, T_wc, cut_frames(tracking), cfg, extra_pairs=extra, frames=frames,
                         refine_focal=refine_focal)
    if rows is not None:
        from dataclasses import replace

        from stvo.globalopt.ordering import to_own

        kf_own, T_own = to_own(go.keyframes, go.T_wc, rows)
        go = replace(go, keyframes=kf_own, T_wc=T_own)
    record = {"config": cfg.to_dict(), **go.record, "warnings": go.warnings}
    if not quiet:
        print(f"{prog}: global optimization: {record['loops']} loops, {record['relocalizations']} "
              f"relocalizations, {record['segments']} segment(s) ({record['merged']} merged) in "
              f"{record['seconds']['total']:.1f} s", file=sys.stderr, flush=True)
    return record, go.T_wc, go.keyframes


def _ba_frames(inputs: dict | None, pixels: int):
    """The global BA's frames from run.json ``inputs`` (:func:`stvo.globalopt.bundle.frames_from_input`:
    the run's input decoded again at ``pixels``, undistorted as the run's frames were) and whether it
    refines the focal length (an estimated camera: ``ESTIMATED_CAMERAS``). No frames (None) when the
    input is not found from here (a run folder moved): the BA measures on the keyframes' images.
    Returns ``(frames or None, refine_focal)``."""
    from stvo.globalopt.bundle import ESTIMATED_CAMERAS, frames_from_input

    refine = bool(inputs) and inputs.get("intrinsics_source") in ESTIMATED_CAMERAS
    if not inputs or not inputs.get("input") or not os.path.exists(inputs["input"]):
        return None, refine
    try:
        working = inputs.get("working_size") or [0, 0]
        frames = frames_from_input(inputs["input"], calib=inputs.get("calib"), intrinsics=inputs.get("intrinsics_arg"),
                                   pixels=max(int(pixels), int(working[0]) * int(working[1])))  # never below the VO's
    except InputError:
        return None, refine
    return frames, refine


def _same_keyframes(a, b) -> bool:
    """Every array of two keyframe sets equal (the optimization left the VO's keyframes as they were)."""
    from dataclasses import fields

    return all(np.array_equal(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))


def _copy_output(src: Path, dst: Path, link: bool = False) -> None:
    """``dst`` atomically replaced by the bytes of ``src``; ``link``: a hard link to it where the file
    system allows (the VO's keyframes stored once when the optimization kept them)."""
    import shutil

    from stvo.utils.atomic import atomic_path

    if dst.exists() and os.path.samefile(src, dst):  # a rerun that kept them again: the link is there
        return
    with atomic_path(dst) as tmp:
        if link:
            tmp.unlink()
            try:
                os.link(src, tmp)
                return
            except OSError:  # no hard links here (another file system, a FAT volume): a copy
                pass
        shutil.copyfile(src, tmp)


def _record_global_opt(run: RunDir, info: dict, before: dict, vo_status: str | None, record: dict | None,
                       failure, t, T_vo, T_wc, odo: Odometry | None) -> None:
    """Complete run.json after the global optimization (replacing an earlier one's entries) and write
    ``ate.json`` for the run's trajectory; run.json last."""
    from stvo.utils.memory import peak_memory_mb

    old_warnings = set(before.get("warnings") or [])
    info["warnings"] = [w for w in info.get("warnings", []) if w not in old_warnings] + (
        list(record.get("warnings", [])) if record else [])
    info["status"] = "error" if failure is not None else vo_status
    info["error"] = f"{type(failure).__name__}: {failure}" if failure is not None else (
        info.get("error") if vo_status != "ok" else None)
    if failure is not None:  # run.json global_opt_error: the stage's bug (global_opt stays None)
        info["global_opt_error"] = info["error"]
    else:
        info.pop("global_opt_error", None)
    seconds = info.setdefault("seconds", {})
    vo_total = seconds.get("total", 0.0) - seconds.pop("global_opt", 0.0)  # the odometry stage's part
    if record is not None and "seconds" in record:
        seconds["global_opt"] = record["seconds"]["total"]
    seconds["total"] = vo_total + seconds.get("global_opt", 0.0)
    info["peak_memory_mb"] = max(info.get("peak_memory_mb") or 0.0, peak_memory_mb())
    gt = odo.gt if odo is not None else _ground_truth(run, info)
    if gt is not None and gt[0] is not None:
        info["ate"] = write_ate(run.ate, t, T_wc, gt, bool(info.get("partial")))
        if record is not None and failure is None and info["ate"] is not None and "rmse" in info["ate"]:
            record["ate_rmse_vo"] = write_ate(None, t, T_vo, gt, bool(info.get("partial"))).get("rmse")
    info["global_opt"] = record  # None when it did not run (--no-global-opt, a partial run)
    info["outputs"] = [TRAJECTORY_FILE, KEYFRAMES_FILE] + [n for n in info.get("outputs", [])
                                                           if n not in (TRAJECTORY_FILE, KEYFRAMES_FILE)]
    write_json_atomic(run.info, info)


def _ground_truth(run: RunDir, info: dict):
    """The run's ground truth ``(timestamps, T_wc)`` read again (``--gt`` file, or the dataset's when
    the odometry stage scored against it: :func:`viewers.run_trajectories.ground_truth_of`), or None."""
    from viewers.run_trajectories import ground_truth_of

    warnings: list[str] = []
    gt = ground_truth_of(run.path, info, warnings)
    for w in warnings:
        print(f"stvo-map global-opt: warning: {w}", file=sys.stderr)
    return gt


# ==============================================================================================
# 5. keyframe depth: the depth that is fused (the VO's BA depth, or multi-view stereo)
# ``fuse --depth auto`` (the default): multi-view stereo for the keyframes of ``stvo-map run``,
# whose depth is the VO's 1/8-resolution BA estimate; the keyframe depth as given otherwise.
DEPTH_AUTO = "auto"


@dataclass
class MapOptions:
    """The options of the map stages (``fuse``; ``all`` shares them: :func:`stvo_map.commands.args.add_map_args`).

    Attributes:
        out: the map folder (None: ``RUN_DIR/map``).
        depth: ``auto``, ``ba`` or ``mvs`` (:func:`resolve_depth`); mvs_views / mvs_planes /
            mvs_size: the stereo's source views, depth planes and pixel budget (``--mvs-size``,
            parsed: :func:`stvo_map.fusion.map_size.parse_mvs_size`); device: the stereo's.
        scale / scale_from: multiply depths and positions, or take the scale from a reference.
        voxel, depth_max, filter, filter_tol, filter_sigmas, min_views: the fusion's settings
            (None: :class:`stvo_map.fusion.tsdf.FusionConfig`'s defaults).
        formats: mesh formats; reference / reference_threshold / reference_frames: map metrics
            against a dataset's ground truth.
        colmap / nerfstudio: the exports. depth_prior: a monocular depth model (or None).
        progress: progress bars.
    """

    out: str | None = None
    depth: str = DEPTH_AUTO
    mvs_views: int | None = None
    mvs_planes: int | None = None
    mvs_size: int | None = None
    device: str = "auto"
    scale: float = 1.0
    scale_from: str | None = None
    voxel: float | None = None
    depth_max: float | None = None
    filter: bool = True
    filter_tol: float | None = None
    filter_sigmas: float | None = None
    min_views: int | None = None
    formats: tuple[str, ...] | list[str] = MESH_FORMATS
    reference: str | None = None
    reference_threshold: float | None = None
    reference_frames: int | None = None
    colmap: bool = False
    nerfstudio: bool = False
    depth_prior: object = None
    progress: bool = True

    def check(self) -> None:
        """InputError for a bad value (before any stage runs)."""
        bad = [f for f in self.formats if f not in MESH_FORMATS]
        if bad:
            raise InputError(f"unknown mesh format(s) {bad}; choose from {', '.join(MESH_FORMATS)}")
        if self.filter_sigmas is not None and self.filter_sigmas < 0:
            raise InputError(f"--filter-sigmas must be >= 0, got {self.filter_sigmas}")
        if self.min_views is not None and self.min_views < 1:
            raise InputError(f"--min-views must be at least 1, got {self.min_views}")
        if self.reference is None and (self.reference_threshold is not None or self.reference_frames is not None):
            raise InputError("--reference-threshold / --reference-frames need --reference INPUT")
        if self.reference_frames is not None and self.reference_frames < 1:
            raise InputError(f"--reference-frames must be at least 1, got {self.reference_frames}")
        if self.mvs_views is not None and self.mvs_views < 1:
            raise InputError(f"--mvs-views must be at least 1, got {self.mvs_views}")
        if self.mvs_planes is not None and self.mvs_planes < 3:
            raise InputError(f"--mvs-planes must be at least 3, got {self.mvs_planes}")

    def fusion_config(self, method: str):
        """The :class:`~stvo_map.fusion.tsdf.FusionConfig` for keyframe depth ``method``."""
        from stvo_map.fusion.tsdf import FusionConfig
        from stvo_map.mvs.config import FUSION_MIN_CONSISTENT

        cfg = FusionConfig(voxel_size=self.voxel, depth_max=self.depth_max, filter=self.filter,
                           progress=self.progress)
        if self.filter_tol is not None:
            cfg.rel_depth_tol = self.filter_tol
        if self.filter_sigmas is not None:
            cfg.sigma_tol = self.filter_sigmas
        if self.min_views is not None:
            cfg.min_consistent = self.min_views
        elif method == "mvs":
            cfg.min_consistent = FUSION_MIN_CONSISTENT  # MVS depth is cross-checked already
        return cfg

    def mvs_config(self):
        """The :class:`~stvo_map.mvs.MVSConfig` of ``--depth mvs``."""
        from stvo_map.mvs import MVSConfig

        mvs = MVSConfig(device=self.device, progress=self.progress)
        if self.mvs_views is not None:
            mvs.num_views = self.mvs_views
        if self.mvs_planes is not None:
            mvs.num_planes = self.mvs_planes
        return mvs


def resolve_depth(run_dir: str | os.PathLike, depth: str) -> tuple[str, str]:
    """The keyframe depth that ``fuse`` uses for ``depth``, with ``"auto"`` resolved, and why.

    ``auto`` picks ``mvs`` when ``RUN_DIR/run.json`` says the keyframes were written by
    ``stvo-map run``: their depth is the VO's 1/8-resolution BA depth, which the multi-view stereo
    depth beats on every VO run measured (map F-score of the point cloud: synthetic handheld room
    0.540 -> 0.823, TartanAir P000 0.043 -> 0.300 with the VO's poses and 0.201 -> 0.963 with
    ground-truth poses; docs/experiments.md). Otherwise (``keyframes.npz`` written by another tool, no
    ``run.json``) it keeps ``ba``, the depth as stored: such keyframes may carry measured depth (a
    depth sensor, a dataset's ground truth), which stereo depth would only make worse
    (docs/mvs.md, "Known limits").

    Returns:
        ``(method, why)``: ``method`` in :data:`stvo_map.mvs.DEPTH_METHODS`.

    Raises:
        InputError: unknown ``depth``, unreadable ``run.json``.
    """
    from stvo_map.mvs import DEPTH_METHODS

    if depth in DEPTH_METHODS:
        return depth, "requested"
    if depth != DEPTH_AUTO:
        raise InputError(f"unknown depth {depth!r}; choose from {', '.join((DEPTH_AUTO,) + tuple(DEPTH_METHODS))}")
    info = RunDir(run_dir).read_info()
    if info is not None and info.get("command") == VO_RUN_COMMAND:
        return "mvs", f"auto: the keyframes' depth is the VO's BA depth ({VO_RUN_COMMAND})"
    return "ba", "auto: keyframes not written by stvo-map run, their depth is fused as stored"


@dataclass
class KeyframeDepth:
    """The keyframes as the fusion takes them.

    Attributes:
        keyframes: at the map's size (``mvs_size``), scaled (``scale``); keyframes_full: scaled, at
            their own size (the nerfstudio export's images).
        fuse_input: ``keyframes`` with the stereo's depth and confidence applied (``method == "mvs"``).
        depths: the stereo's :class:`~stvo_map.mvs.KeyframeDepths` (None for ``ba``).
        method / requested / why: the depth fused, the one asked for, and why (:func:`resolve_depth`).
        scale: the scale applied. fuse_size: the map's ``(W, H)``, None when the keyframes kept theirs.
        partial: after a stop in the stereo, the partial map.json written (the chain returns it).
        t0: when the map stages started (map.json ``seconds``).
    """

    keyframes: object
    keyframes_full: object
    fuse_input: object
    depths: object
    method: str
    requested: str
    why: str
    scale: float
    fuse_size: tuple[int, int] | None
    partial: dict | None = None
    t0: float = 0.0


def _map_keyframes(run: RunDir, opts: MapOptions):
    """The run's keyframes scaled (``--scale`` / ``--scale-from``) and at the map's size:
    ``(keyframes, keyframes_full, scale, fuse_size)``."""
    from stvo_map.fusion.map_size import map_size, resize_keyframes
    from stvo_map.fusion.tsdf import scale_keyframes

    if not run.path.is_dir():
        raise InputError(f"run folder not found: {run.path}")
    kfs = run.load_keyframes()
    scale = opts.scale
    if opts.scale_from is not None:
        from stvo_map.quality.metric_scale import scale_from_reference

        scale = scale_from_reference(kfs, opts.scale_from)
    if scale != 1.0:
        kfs = scale_keyframes(kfs, scale)
    kfs_full, fuse_size = kfs, map_size(kfs.image_size, opts.mvs_size)
    if fuse_size is not None:  # MVS, filter, TSDF and the COLMAP model at the map's size; nerfstudio: the full one
        kfs = resize_keyframes(kfs, fuse_size)
    return kfs, kfs_full, scale, fuse_size


def keyframe_depth(run: RunDir, opts: MapOptions, t0: float | None = None) -> KeyframeDepth:
    """Multi-view stereo depth for the keyframes (``method == "mvs"``, written to ``map/depths.npz``:
    :func:`stvo_map.mvs.refine_keyframe_depths`), or their depth as stored (``ba``).

    A stop in the stereo keeps its finished keyframes (``depths.npz``, the others with their BA
    depth) and writes a partial ``map.json`` (``KeyframeDepth.partial``); no map is made.
    """
    from stvo_map.mvs import apply_depths, refine_keyframe_depths

    t0 = time.perf_counter() if t0 is None else t0
    kfs, kfs_full, scale, fuse_size = _map_keyframes(run, opts)
    method, why = resolve_depth(run.path, opts.depth)
    if why != "requested":
        print(f"keyframe depth: {method} ({why})")
    md = run.map_dir(opts.out)
    kd, kfs_fuse = None, kfs
    if method == "mvs":
        kd = refine_keyframe_depths(kfs, opts.mvs_config())  # kd.depth / kd.confidence: (K, H, W)
        kfs_fuse = apply_depths(kfs, kd)  # a copy: poses and images as in keyframes.npz
    kdepth = KeyframeDepth(kfs, kfs_full, kfs_fuse, kd, method, opts.depth, why, scale, fuse_size, t0=t0)
    if stop_requested():  # Ctrl-C in the stereo: its finished keyframes are kept (depths.npz), no map
        kdepth.partial = _write_partial(md, kd, "mvs", len(kfs), t0)
        return kdepth
    if kd is not None:
        kd.save(md.depths)
    return kdepth


def read_keyframe_depth(run: RunDir, opts: MapOptions) -> KeyframeDepth:
    """The keyframe depth stage's result from the run folder (``map/depths.npz`` for ``mvs``), for
    a fusion rerun alone."""
    from stvo_map.mvs import KeyframeDepths, apply_depths

    t0 = time.perf_counter()
    kfs, kfs_full, scale, fuse_size = _map_keyframes(run, opts)
    method, why = resolve_depth(run.path, opts.depth)
    md = run.map_dir(opts.out)
    kd, kfs_fuse = None, kfs
    if method == "mvs":
        if not md.depths.is_file():
            raise InputError(f"{md.depths} not found: run the keyframe depth stage first (stvo-map fuse)")
        z = md.read_depths()
        views = [[int(v) for v in row if v >= 0] for row in z.get("views", np.zeros((len(z["depth"]), 0), int))]
        kd = KeyframeDepths(depth=z["depth"], confidence=z["confidence"], method=z["method"],
                            inv_sigma=z.get("inv_sigma"), views=views, source_index=z.get("source_index"))
        kfs_fuse = apply_depths(kfs, kd)
    return KeyframeDepth(kfs, kfs_full, kfs_fuse, kd, method, opts.depth, why, scale, fuse_size, t0=t0)


def _write_partial(md: MapDir, kd, stopped_in: str, n_keyframes: int, t0: float) -> dict:
    """After a stop: ``depths.npz`` when the stereo ran (its finished keyframes; the others keep
    the BA depth, ``method`` says which) and a ``map.json`` with ``"partial": true``; the outputs of
    an earlier fuse are left as they are (and stay listed, for the next fuse's clean-up)."""
    previous = previous_outputs(md.path)
    written = []
    summary = {"partial": True, "stopped_in": stopped_in, "keyframes": n_keyframes}
    if kd is not None:
        kd.save(md.depths)
        written.append(md.depths)
        summary["depth"] = {"method": "mvs", "file": DEPTHS_FILE, "keyframes_mvs": int(np.sum(kd.method == "mvs")),
                            "warnings": kd.warnings}
    names = [DEPTHS_FILE] if kd is not None else []
    summary["outputs"] = names + [MAP_JSON] + [n for n in previous if n not in names and n != MAP_JSON]
    summary["seconds"] = round(time.perf_counter() - t0, 3)
    write_text_atomic(md.summary, json.dumps(summary, indent=2))
    written.append(md.summary)
    summary["files"] = [str(p) for p in written]
    summary["removed"] = []
    return summary


# ==============================================================================================
# 6. fusion: consistency filter, TSDF mesh and point cloud, the camera scene
@dataclass
class Fused:
    """The fusion's result (:class:`~stvo_map.fusion.tsdf.FusionResult`: mesh, points, per-keyframe
    masks of the fused pixels), its config, the map metrics (with a reference), the files written,
    and, after a stop in the filter or the TSDF, the partial map.json written."""

    result: object
    config: object
    metrics: dict | None
    written: list[Path]
    partial: dict | None = None


def fusion(run: RunDir, opts: MapOptions, depth: KeyframeDepth | None = None, reference=None) -> Fused:
    """Fuse the keyframes (:func:`stvo_map.fusion.tsdf.fuse_keyframes`) and write ``map/mesh.*``,
    ``map/points.ply``, ``map/cameras.glb``; with ``reference`` (an opened dataset,
    :func:`stvo_map.quality.map_reference.open_reference`) the map metrics against it. ``depth``
    None: read from the run folder (:func:`read_keyframe_depth`; no stereo is run again)."""
    from stvo_map.export.mesh import write_camera_scene, write_mesh, write_point_cloud
    from stvo_map.fusion.tsdf import fuse_keyframes

    depth = read_keyframe_depth(run, opts) if depth is None else depth
    md = run.map_dir(opts.out)
    cfg = opts.fusion_config(depth.method)
    kfs, kd = depth.keyframes, depth.depths
    prior = None
    if opts.depth_prior is not None:
        prior = opts.depth_prior.infer(kfs.images, progress=cfg.progress)  # once per keyframe
    inv_sigma = None if kd is None else kd.inv_sigma  # the stereo's uncertainty: the filter's tolerance
    try:
        result = fuse_keyframes(depth.fuse_input, cfg, prior_inv_depth=prior, inv_sigma=inv_sigma)  # raises before writing
    except StopRequested:  # Ctrl-C in the consistency filter or the TSDF: no map from a part of the keyframes
        return Fused(None, cfg, None, [], partial=_write_partial(md, kd, "fusion", len(kfs), depth.t0))
    metrics = None
    if reference is not None:
        from stvo_map.quality.map_metrics import DEFAULT_REFERENCE_FRAMES
        from stvo_map.quality.map_reference import evaluate_against_source

        metrics = evaluate_against_source(
            result, kfs, reference, threshold=opts.reference_threshold,
            max_frames=DEFAULT_REFERENCE_FRAMES if opts.reference_frames is None else opts.reference_frames,
            progress=cfg.progress,
        )
    written = [write_mesh(md.mesh(fmt), result.mesh) for fmt in opts.formats]
    written.append(write_point_cloud(md.points, result.points))
    written.append(
        write_camera_scene(md.cameras, kfs.T_wc, kfs.intrinsics, kfs.image_size, median_depth=result.stats["median_depth"])
    )
    if kd is not None:
        written.append(md.depths)  # written by the keyframe depth stage
    return Fused(result, cfg, metrics, written)


# ==============================================================================================
# 7. exports: COLMAP model, nerfstudio dataset; map.json closes the map folder
def exports(run: RunDir, opts: MapOptions, depth: KeyframeDepth | None = None, fused: Fused | None = None) -> dict:
    """Write ``map/colmap/`` and ``map/nerfstudio/`` (as ``opts`` asks), delete the outputs of an
    earlier fuse that this one did not write (:func:`remove_stale_outputs`) and write
    ``map/map.json``. The COLMAP model's points come from the fusion's masks, which are not stored:
    run alone (``fused`` None), the stage fuses again first (from ``map/depths.npz``, no stereo).

    Returns:
        the summary written to ``map/map.json`` plus ``"files"`` (paths written) and ``"removed"``
        (stale outputs deleted).
    """
    from stvo.geom.mesh_types import GLTF_FROM_WORLD
    from stvo.utils.memory import peak_memory_mb
    from stvo_map.export.colmap import write_colmap
    from stvo_map.export.nerfstudio import write_nerfstudio

    depth = read_keyframe_depth(run, opts) if depth is None else depth
    fused = fusion(run, opts, depth) if fused is None else fused
    md = run.map_dir(opts.out)
    out, kfs, kd, result, cfg = md.path, depth.keyframes, depth.depths, fused.result, fused.config
    previous = previous_outputs(out)  # before map.json is replaced
    written = list(fused.written)
    summary = {
        "keyframes": len(kfs),
        "voxel_size": result.voxel_size,
        "truncation": result.truncation,
        "depth_max": result.depth_max,
        "scale": depth.scale,
        "filter": cfg.filter,
        "stats": result.stats,
        "depth": {"method": depth.method, "requested": depth.requested, "why": depth.why},
        "map_size": {"budget": opts.mvs_size, "size": [kfs.image_size[1], kfs.image_size[0]],
                     "resized": depth.fuse_size is not None},
    }
    if kd is not None:
        summary["depth"].update({
            "file": DEPTHS_FILE,
            "keyframes_mvs": int(np.sum(kd.method == "mvs")),
            "confident_fraction": float(np.mean(kd.confidence > 0)),
            "seconds": kd.seconds,
            "seconds_per_keyframe": kd.seconds_per_keyframe,
            "slanted_keyframes": kd.slanted_keyframes,
            "warnings": kd.warnings,
        })
    if opts.depth_prior is not None:
        from stvo_map.fusion.depth_prior import depth_prior_info

        summary["depth_prior"] = depth_prior_info(opts.depth_prior)
    if fused.metrics is not None:
        summary["metrics"] = fused.metrics
    if opts.colmap:
        rec = write_colmap(md.colmap, depth.fuse_input, masks=result.masks)
        written.append(md.colmap)
        summary["colmap"] = {
            "images": rec.num_images(),
            "points3D": rec.num_points3D(),
            "mean_track_length": rec.compute_mean_track_length(),
            "mean_reprojection_error_px": rec.compute_mean_reprojection_error(),
        }
    if opts.nerfstudio:
        write_nerfstudio(md.nerfstudio, depth.keyframes_full, points=result.points)
        written.append(md.nerfstudio)
    names = fuse_outputs(opts.formats, opts.colmap, opts.nerfstudio, depths=kd is not None)
    removed = remove_stale_outputs(out, previous, names)
    summary["outputs"] = names
    # .glb files are y-up (glTF): x_gltf = matrix @ x_world (stvo_map.export.mesh)
    summary["gltf_transform"] = {"files": [n for n in names if n.endswith(".glb")],
                                 "matrix": GLTF_FROM_WORLD.tolist(),
                                 "from": "world (first camera's OpenCV axes: y down, z forward)",
                                 "to": "glTF (y up, -z forward)"}
    summary["seconds"] = round(time.perf_counter() - depth.t0, 3)
    summary["peak_memory_mb"] = peak_memory_mb()
    write_text_atomic(md.summary, json.dumps(summary, indent=2))
    written.append(md.summary)
    summary["files"] = [str(p) for p in written]
    summary["removed"] = [str(p) for p in removed]
    return summary


def fuse_outputs(formats=MESH_FORMATS, colmap: bool = True, nerfstudio: bool = True, depths: bool = True) -> list[str]:
    """Names (inside the output folder) that ``fuse`` writes with these options (``depths``: the
    refined keyframe depths of ``--depth mvs``)."""
    names = [mesh_file(fmt) for fmt in formats] + [POINTS_FILE, CAMERAS_FILE] + ([DEPTHS_FILE] if depths else [])
    names.append(MAP_JSON)
    return names + ([COLMAP_DIR] if colmap else []) + ([NERFSTUDIO_DIR] if nerfstudio else [])


def previous_outputs(out: Path) -> list[str]:
    """Names an earlier fuse wrote into ``out``, from its ``map.json`` (``outputs``; a map.json of
    an older version without that list: every name fuse can write); none without a map.json."""
    path = MapDir(out).summary
    if not path.is_file():
        return []
    try:
        names = json.loads(path.read_text()).get("outputs")
    except (OSError, ValueError, AttributeError):
        names = None
    if not isinstance(names, list):
        return fuse_outputs()
    known = set(fuse_outputs())
    return [n for n in names if n in known]  # never anything fuse does not write itself


def remove_stale_outputs(out: Path, previous: list[str], written: list[str]) -> list[Path]:
    """Delete the outputs of an earlier fuse (``previous``) that the current one did not write
    (e.g. ``mesh.obj`` after ``--formats ply``, ``colmap/`` without ``--colmap``), so that the folder
    holds one fuse's map only; other files are left alone. Returns the paths removed."""
    import shutil

    removed = []
    for name in previous:
        p = out / name
        if name in written or not (p.exists() or p.is_symlink()):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
        removed.append(p)
    return removed


# ==============================================================================================
# 8. checks: the trajectory against COLMAP structure-from-motion on the same frames
@dataclass
class CheckOptions:
    """The options of ``colmap-check`` on a run folder (:mod:`stvo_map.colmap.check`)."""

    out: str | None = None
    input: str | None = None
    calib: str | None = None
    intrinsics: str | None = None
    stride: int = 1
    max_frames: int | None = None
    overlap: int | None = None
    max_features: int | None = None
    threads: int = -1
    progress: bool = True

    def check(self) -> None:
        """InputError for a bad value."""
        if self.stride < 1:
            raise InputError(f"--stride must be >= 1, got {self.stride}")
        if self.max_frames is not None and self.max_frames < 1:
            raise InputError(f"--max-frames must be >= 1, got {self.max_frames}")
        if self.overlap is not None and self.overlap < 1:
            raise InputError(f"--overlap must be >= 1, got {self.overlap}")
        if self.max_features is not None and self.max_features < 64:
            raise InputError(f"--max-features must be >= 64, got {self.max_features}")

    def sfm_config(self):
        """The :class:`~stvo_map.colmap.sfm.ColmapSfmConfig` of these options."""
        from stvo_map.colmap.check import DEFAULT_MAX_FEATURES, DEFAULT_OVERLAP, ColmapSfmConfig

        return ColmapSfmConfig(overlap=DEFAULT_OVERLAP if self.overlap is None else self.overlap,
                               max_num_features=DEFAULT_MAX_FEATURES if self.max_features is None else self.max_features,
                               num_threads=self.threads)


def checks(run: RunDir, opts: CheckOptions) -> dict:
    """COLMAP on the run's frames, compared with its trajectory
    (:func:`stvo_map.colmap.check.colmap_check_run`): writes ``colmap_check.json`` (``"status"``:
    ``ok``, ``too_few_registered`` or, after a stop between COLMAP steps, ``stopped``), the COLMAP
    model and trajectory; returns the report."""
    from stvo_map.colmap.check import colmap_check_run

    opts.check()
    current_stop().enter("COLMAP step")  # Ctrl-C / SIGTERM: stop between features, matching and mapping
    return colmap_check_run(run.path, out_dir=opts.out, stride=opts.stride, max_frames=opts.max_frames,
                            input_path=opts.input, calib=opts.calib, intrinsics=parse_intrinsics(opts.intrinsics),
                            config=opts.sfm_config(), progress=opts.progress)


# ==============================================================================================
# 9. report: the figures (map, trajectory against the ground truth, depths, fly-through) and report.html
@dataclass
class ReportOptions:
    """``render``'s options: the images (:class:`viewers.run_render.RenderOptions`), the render
    folder (None: ``RUN_DIR/render``), runs drawn with this one (``--compare``), report.html or not."""

    render: object = None
    out: str | None = None
    compare: list[str] | None = None
    html: bool = True


@dataclass
class Report:
    """What the report stage wrote: images, render.json, report.html (None: not written)."""

    written: list[Path]
    warnings: list[str]
    record: Path
    html: Path | None
    partial: bool


def report(run: RunDir, opts: ReportOptions) -> Report:
    """Render the run's images into the render folder (:func:`viewers.run_render.render_run`),
    ``render.json`` (seconds, peak memory, warnings, ``"partial"`` after a stop) and
    ``report.html`` (:func:`viewers.report.write_report`)."""
    from stvo.io.run_dir import RenderDir
    from stvo.utils.memory import peak_memory_mb
    from viewers.run_render import RenderOptions, compare_runs, render_run

    t0 = time.perf_counter()
    if not run.path.is_dir():
        raise InputError(f"run folder not found: {run.path}")
    render = opts.render or RenderOptions()
    out = run.render_dir(opts.out).path
    warnings: list[str] = []
    stop = current_stop()
    stop.enter("image")  # Ctrl-C / SIGTERM: the images done are kept, render.json says partial
    written = render_run(run.path, out, render, warnings)
    if opts.compare and not stop.requested:
        written.append(compare_runs(RenderDir(out).compare, [str(run.path)] + list(opts.compare),
                                    render.figure_formats))
    for w in warnings:
        print(f"stvo-map render: warning: {w}")
    record = {"command": "stvo-map render", "seconds": round(time.perf_counter() - t0, 3),
              "peak_memory_mb": peak_memory_mb(), "warnings": warnings,
              "outputs": [p.name for p in written], "partial": stop.requested}
    write_json_atomic(RenderDir(out).record, record)
    html = None
    if opts.html:
        from viewers.report import write_report

        html = write_report(run.path, render_dir=out)
    return Report(written, warnings, RenderDir(out).record, html, stop.requested)


# ==============================================================================================
# The commands: chains of the stages above
def run_vo(fr_opts: FramesOptions, cam_opts: CameraOptions, vo_opts: OdometryOptions) -> Odometry:
    """``stvo-map run``: frames -> calibration -> odometry -> global optimization; then the Rerun
    recording, the recorded failure raised, or the summary printed. Sets ``exit_code``."""
    from stvo_map.summary import print_lines, run_end_lines

    t_start = time.perf_counter()
    fr = frames(fr_opts)
    setup = odometry_setup(vo_opts)  # a bad preset fails before the (slow) self-calibration
    t = time.perf_counter()
    cam = calibration(fr, cam_opts)
    open_s = time.perf_counter() - t
    odo = odometry(fr, cam, vo_opts, setup, t_start, open_s)
    run, h, stop = RunDir(vo_opts.out), odo.handles, current_stop()
    go = None
    if odo.result is not None:
        go = global_optimization(run, GlobalOptOptions(enabled=vo_opts.global_opt, quiet=vo_opts.quiet), odo)
        odo.info = go.info
        if h["rlog"] is not None:
            W, H = h["size"]
            h["rlog"].log_trajectory(go.T_wc, h["source"].intrinsics, (H, W))
            h["rlog"].log_keyframes(go.keyframes)
    if h["rlog"] is not None and h["rlog_owned"]:
        h["rlog"].close()
    if odo.status == "stopped":  # stopped before the VO could initialise: run.json says so
        print(f"stvo-map run: stopped after {odo.frames_done} frames, before tracking could start ({odo.error}); "
              f"nothing but {run.info.name} written", file=sys.stderr)
        odo.exit_code = stop.exit_code
        return odo
    failure = odo.failure or (go.failure if go is not None else None)
    if failure is not None:
        raise failure  # after run.json recorded it (a bug's traceback: the command line's error.log)
    if not vo_opts.quiet:
        print_lines(run_end_lines(odo.info, run.path))
    odo.exit_code = stop.exit_code if odo.partial else 0
    return odo


def fuse_map(run: RunDir, opts: MapOptions) -> dict:
    """``stvo-map fuse``: keyframe depth -> fusion -> exports. Returns map.json's summary (partial
    after a stop) with ``"files"`` and ``"removed"``.

    The output folder holds the outputs of the latest fuse only: every output is replaced
    atomically, and the fuse outputs these options do not produce (other mesh formats,
    ``colmap/``, ``nerfstudio/``) are deleted; other files there are kept.
    """
    t0 = time.perf_counter()
    opts.check()
    if not run.path.is_dir():
        raise InputError(f"run folder not found: {run.path}")
    if not run.keyframes.is_file():
        run.load_keyframes()  # InputError: says what is missing, before anything else
    reference = None
    if opts.reference is not None:
        from stvo_map.quality.map_reference import open_reference

        reference = open_reference(opts.reference)  # bad reference: fail before fusing
    depth = keyframe_depth(run, opts, t0)
    if depth.partial is not None:
        return depth.partial
    fused = fusion(run, opts, depth, reference)
    if fused.partial is not None:
        return fused.partial
    return exports(run, opts, depth, fused)


# The stages, in the order the data flows through them (scripts/render_architecture.py draws them).
STAGES = (frames, calibration, odometry, global_optimization, keyframe_depth, fusion, exports, checks, report)
