"""Cross-check a VO trajectory against COLMAP structure-from-motion (``stvo-map colmap-check``).

COLMAP (:func:`stvo_map.colmap.sfm.run_sfm`: known fixed camera, SIFT, sequential matching,
incremental mapping) runs on the same frames the VO saw (same input, frame selection and working
resolution, read from the run's ``run.json``; optionally every N-th one). The comparison
(:func:`compare_trajectories`) reports

* the fraction of frames COLMAP registered;
* the Sim(3) ATE of the VO trajectory against COLMAP's on the commonly registered frames
  (in COLMAP's arbitrary units, and relative to COLMAP's path length over those frames; in
  metres too when ground truth is known: COLMAP is first Sim(3)-aligned to it);
* with ground truth: the Sim(3) ATE of each of COLMAP and the VO against it, on the common
  frames (and of the VO on all its frames).

When COLMAP registers fewer than :data:`MIN_REGISTERED` images the report says so
(``status = "too_few_registered"``) instead of raising.

Example:
    >>> report = colmap_check_run("out/room", stride=2)
    >>> report["comparison"]["vo_vs_colmap"]["rmse_relative"]
    >>> sfm = run_sfm(open_input("datasets/tartanair/P000", end=60))
    >>> compare_trajectories(vo_t, vo_T_wc, *sfm.registered_trajectory(), gt=gt)
"""
from __future__ import annotations

import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from stvo.errors import InputError, STVOError
from stvo.data.poses import MAX_TIME_DIFF, nearest_indices
from stvo.data.preprocess import parse_resize
from stvo.eval.align import transform_poses_by
from stvo.io.run_dir import COLMAP_CHECK_JSON, COLMAP_SFM_DIR, COLMAP_TRAJECTORY_FILE, RUN_JSON, TRAJECTORY_FILE, RunDir
from stvo.utils.atomic import atomic_dir, write_json_atomic
from stvo.utils.interrupt import StopRequested
from stvo.utils.memory import peak_memory_mb
from stvo_map.colmap.sfm import (
    DEFAULT_MAX_FEATURES,
    DEFAULT_OVERLAP,
    MIN_FRAMES,
    MIN_REGISTERED,
    ColmapSfmConfig,
    SfmResult,
    run_sfm,
)

# Camera for opening an input that has none, when only the run's working intrinsics are known (any
# distortion-free value gives the same pixels; the working intrinsics replace it).
PLACEHOLDER_INTRINSICS = [1.0, 1.0, 0.0, 0.0]


# ----------------------------------------------------------------------------------------------
def path_length(T_wc: np.ndarray) -> float:
    """Length of the polyline through the camera centres of ``T_wc (N, 4, 4)``."""
    p = np.asarray(T_wc)[:, :3, 3]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def ate_summary(est_t, est_T, ref_t, ref_T, ref_name: str) -> dict:
    """Sim(3) ATE of an estimate against a reference (:func:`stvo.eval.ate.ate`), as a JSON-friendly dict.

    Args:
        est_t, est_T: (N,) timestamps and (N, 4, 4) camera-to-world poses of the estimate.
        ref_t, ref_T: (M,) and (M, 4, 4) of the reference.
        ref_name: recorded as ``reference``.

    Returns:
        :meth:`AteResult.as_dict` plus ``align``, ``reference``, ``reference_path_length`` (path of
        the reference over the matched poses) and ``rmse_relative`` (RMSE / that length); or
        ``{"error": message}`` when it cannot be computed (fewer than 3 matched poses, degenerate).
    """
    from stvo.eval.ate import ate

    try:
        r = ate(est_t, est_T, ref_t, ref_T, align="sim3", max_diff=MAX_TIME_DIFF)
    except STVOError as e:
        return {"error": str(e)}
    d = r.as_dict()
    matched = _select(ref_t, ref_T, r.timestamps)[1]
    length = path_length(matched)
    d.update(align="sim3", reference=ref_name, reference_path_length=length,
             rmse_relative=(r.rmse / length) if length > 0 else None)
    return d


def _nearest(t: np.ndarray, wanted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each of ``wanted`` (K,), the index of the nearest time in ``t`` (N,) and whether it is
    within :data:`MAX_TIME_DIFF`: ``(index (K,), ok (K,) bool)``."""
    return nearest_indices(wanted, t, MAX_TIME_DIFF)


def _select(t: np.ndarray, T: np.ndarray, wanted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``(t, T)`` nearest in time to each of ``wanted`` that lie within :data:`MAX_TIME_DIFF`."""
    idx, ok = _nearest(t, wanted)
    return np.asarray(t, np.float64)[idx[ok]], np.asarray(T)[idx[ok]]


def _common(a_t, a_T, b_t, b_T):
    """The poses of ``a`` and ``b`` at the timestamps both have: ``(t (K,), a_T (K,4,4), b_T (K,4,4))``."""
    a_t = np.asarray(a_t, np.float64).reshape(-1)
    idx, ok = _nearest(b_t, a_t)
    return a_t[ok], np.asarray(a_T)[ok], np.asarray(b_T)[idx[ok]]


def compare_trajectories(
    vo_timestamps: np.ndarray,
    vo_T_wc: np.ndarray,
    colmap_timestamps: np.ndarray,
    colmap_T_wc: np.ndarray,
    gt: tuple[np.ndarray, np.ndarray] | None = None,
    n_frames: int | None = None,
) -> dict:
    """Compare a VO trajectory with COLMAP's (and both with ground truth).

    Args:
        vo_timestamps: (N,) VO timestamps; vo_T_wc: (N, 4, 4) VO camera-to-world poses.
        colmap_timestamps: (M,) timestamps of the frames COLMAP registered; colmap_T_wc: (M, 4, 4).
        gt: optional ``(timestamps (G,), T_wc (G, 4, 4))`` ground truth.
        n_frames: frames given to COLMAP (for ``registered_fraction``); default ``len(vo_timestamps)``.

    Returns:
        dict with ``registered_fraction``, ``common_frames``, ``vo_vs_colmap`` (Sim(3) ATE, units of
        COLMAP, ``rmse_relative`` = RMSE / COLMAP path length over the matched frames), and with
        ``gt``: ``vo_vs_colmap_metric`` (VO against COLMAP after COLMAP is Sim(3)-aligned to the
        ground truth: metres), ``colmap_vs_gt``, ``vo_vs_gt_common`` (both on the common frames) and
        ``vo_vs_gt`` (all VO frames). An entry that cannot be computed is ``{"error": message}``.
    """
    vo_t = np.asarray(vo_timestamps, np.float64).reshape(-1)
    vo_T = np.asarray(vo_T_wc, np.float64)
    c_t = np.asarray(colmap_timestamps, np.float64).reshape(-1)
    c_T = np.asarray(colmap_T_wc, np.float64)
    n = len(vo_t) if n_frames is None else int(n_frames)
    t_common, vo_common, c_common = _common(vo_t, vo_T, c_t, c_T)
    out: dict = {
        "frames": n,
        "colmap_registered": int(len(c_t)),
        "registered_fraction": len(c_t) / n if n > 0 else 0.0,
        "common_frames": int(len(t_common)),
        "vo_vs_colmap": ate_summary(t_common, vo_common, t_common, c_common, "colmap"),
    }
    if gt is None or gt[0] is None or len(gt[0]) == 0:
        return out
    g_t, g_T = np.asarray(gt[0], np.float64), np.asarray(gt[1], np.float64)
    out["colmap_vs_gt"] = ate_summary(t_common, c_common, g_t, g_T, "gt")
    out["vo_vs_gt_common"] = ate_summary(t_common, vo_common, g_t, g_T, "gt")
    out["vo_vs_gt"] = ate_summary(vo_t, vo_T, g_t, g_T, "gt")
    if "alignment" in out["colmap_vs_gt"]:
        c_metric = transform_poses_by(np.asarray(out["colmap_vs_gt"]["alignment"]), c_common)
        out["vo_vs_colmap_metric"] = ate_summary(t_common, vo_common, t_common, c_metric, "colmap aligned to gt")
    return out


# ----------------------------------------------------------------------------------------------
def _read_run(run_dir: Path) -> dict:
    if not run_dir.is_dir():
        raise InputError(f"run folder not found: {run_dir}")
    rd = RunDir(run_dir)
    path = rd.info
    info = rd.read_info()
    if info is None:
        raise InputError(f"{run_dir} is not a finished `stvo-map run` output: {RUN_JSON} is missing")
    if not isinstance(info, dict) or not isinstance(info.get("inputs"), dict) or "input" not in info["inputs"]:
        raise InputError(f"{path}: no 'inputs.input' entry (not written by `stvo-map run`?)")
    if not rd.trajectory.is_file():
        raise InputError(f"{run_dir}: {TRAJECTORY_FILE} is missing (the run failed?)")
    return info


def open_run_frames(
    run_dir: str | os.PathLike,
    stride: int = 1,
    max_frames: int | None = None,
    input_path: str | os.PathLike | None = None,
    calib: str | None = None,
    intrinsics=None,
):
    """Re-open the frames a finished run used (same input, selection and working resolution).

    Args:
        run_dir: ``stvo-map run`` output folder (``run.json`` is read).
        stride: use every ``stride``-th of the run's frames.
        max_frames: at most this many of them (after ``stride``).
        input_path: the input, when the path recorded in run.json does not resolve from here.
        calib, intrinsics: camera of the raw input, when the run was given one (run.json records
            ``calib`` but not ``--intrinsics``).

    Returns:
        ``(source, run_info)``: the :class:`~stvo.data.FrameSource` (wrapped in
        :class:`FramesWithIntrinsics` when the run's working intrinsics must replace the input's)
        and the parsed run.json.

    Raises:
        InputError: no run here, input not found, or frames that differ from the run's.
    """
    from stvo.data import open_input

    run_dir = Path(run_dir)
    info = _read_run(run_dir)
    inp = info["inputs"]
    if stride < 1:
        raise InputError(f"--stride must be >= 1, got {stride}")
    if max_frames is not None and max_frames < 1:
        raise InputError(f"--max-frames must be >= 1, got {max_frames}")
    path = Path(input_path) if input_path is not None else Path(inp["input"])
    if not path.exists() and input_path is None and not path.is_absolute() and (run_dir / path).exists():
        path = run_dir / path
    if not path.exists():
        raise InputError(f"the run's input {path} is not found from here; pass --input PATH")
    run_stride = int(inp.get("stride") or 1)
    run_end = None if inp.get("max_frames") is None else int(inp["max_frames"]) * run_stride
    total_stride = run_stride * stride
    end = run_end
    if max_frames is not None:
        end = max_frames * total_stride if end is None else min(end, max_frames * total_stride)
    calib = calib if calib is not None else inp.get("calib")
    if intrinsics is None and calib is None and inp.get("intrinsics_arg") is not None:
        intrinsics = inp["intrinsics_arg"]  # the run's own --intrinsics, distortion included
    working = inp.get("intrinsics")
    kw = dict(calib=calib, intrinsics=intrinsics, stride=total_stride, end=end, resize=parse_resize(inp.get("resize")))
    try:
        src = open_input(path, **kw)
    except InputError as e:
        if intrinsics is not None or calib is not None or not working:
            raise
        # the run was given --intrinsics (not recorded in run.json) and the input has no camera of its
        # own: open it with a placeholder (pixels do not depend on a distortion-free camera), the run's
        # working intrinsics replace it below
        try:
            src = open_input(path, **{**kw, "intrinsics": PLACEHOLDER_INTRINSICS})
        except InputError:
            raise e from None
    size = inp.get("working_size")
    if size is not None and tuple(src.image_size) != tuple(int(v) for v in size):
        raise InputError(f"{path}: frames open at {src.image_size[0]}x{src.image_size[1]}, the run worked at "
                         f"{size[0]}x{size[1]}; pass the run's --calib/--intrinsics")
    if working is not None and intrinsics is None and not np.allclose(src.intrinsics, working, rtol=1e-6, atol=1e-6):
        if calib is not None:
            raise InputError(f"{path}: frames open with intrinsics {[float(v) for v in src.intrinsics]} "
                             f"(calib {calib}), the run used {working}; pass the run's --calib/--intrinsics")
        # no calib recorded: the run was given --intrinsics; use the camera it worked with
        src = FramesWithIntrinsics(src, np.asarray(working, np.float64))
    return src, info


class FramesWithIntrinsics:
    """A frame source whose frames carry other intrinsics (a run given ``--intrinsics``, which
    run.json does not record: its working intrinsics are used). Other attributes are the source's."""

    def __init__(self, src, K: np.ndarray):
        self._src, self._K = src, np.asarray(K, np.float64).reshape(4)

    @property
    def intrinsics(self) -> np.ndarray:
        return self._K.copy()

    def __getattr__(self, name):
        return getattr(self._src, name)

    def __len__(self) -> int:
        return len(self._src)

    def __getitem__(self, i: int):
        fr = self._src[i]
        fr.intrinsics = self._K.copy()
        return fr

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


def _write_outputs(out_dir: Path, sfm: SfmResult, report: dict) -> list[str]:
    """colmap_sfm/ (model), colmap_trajectory_tum.txt, colmap_check.json (last), atomically each."""
    from stvo.data import write_tum

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    od = RunDir(out_dir)
    if sfm.reconstruction is not None:
        with atomic_dir(od.colmap_sfm) as tmp:
            sfm.reconstruction.write(str(tmp))
        written.append(COLMAP_SFM_DIR)
    if sfm.n_registered > 0:
        t, T = sfm.registered_trajectory()
        write_tum(od.colmap_trajectory, t, T)
        written.append(COLMAP_TRAJECTORY_FILE)
    written.append(COLMAP_CHECK_JSON)
    report["outputs"] = written
    write_json_atomic(od.colmap_check, report)
    return written


def _status(sfm: SfmResult) -> tuple[str, str | None]:
    if sfm.ok:
        return "ok", None
    return "too_few_registered", (
        f"COLMAP registered only {sfm.n_registered} of {sfm.n_frames} frames (needs {MIN_REGISTERED} to "
        "compare trajectories): too little texture, too little parallax (a short or rotation-only clip: "
        "use more frames) or too large motion between frames (use a smaller --stride)")


def _sfm_report(src, config: ColmapSfmConfig | None, gt, progress: bool):
    """Run COLMAP on ``src``; the report's common fields (``run_dir`` None, ``inputs`` to be filled).
    A stop (Ctrl-C / SIGTERM between COLMAP's steps) gives ``(None, report)`` with ``"status":
    "stopped"``, ``"partial": true``: no COLMAP model is complete."""
    cfg = config or ColmapSfmConfig()
    try:
        sfm = run_sfm(src, cfg, progress=progress)
    except StopRequested as e:
        return None, {"command": "stvo-map colmap-check", "status": "stopped", "partial": True,
                      "message": f"{e} before COLMAP finished: no model", "run_dir": None, "inputs": {},
                      "config": asdict(cfg), "colmap": None, "ground_truth": gt is not None, "comparison": None}
    status, message = _status(sfm)
    report = {"command": "stvo-map colmap-check", "status": status, "message": message, "run_dir": None,
              "inputs": {}, "config": asdict(cfg), "colmap": sfm.summary(), "ground_truth": gt is not None,
              "comparison": None, "partial": False}
    return sfm, report


def _write_stopped(out_dir: Path, report: dict) -> dict:
    """The report of a stopped check: only ``colmap_check.json`` (earlier COLMAP outputs are left)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    report["outputs"] = [COLMAP_CHECK_JSON]
    write_json_atomic(RunDir(out_dir).colmap_check, report)
    return report


def colmap_check_run(
    run_dir: str | os.PathLike,
    out_dir: str | os.PathLike | None = None,
    stride: int = 1,
    max_frames: int | None = None,
    input_path: str | os.PathLike | None = None,
    calib: str | None = None,
    intrinsics=None,
    config: ColmapSfmConfig | None = None,
    progress: bool = True,
) -> dict:
    """COLMAP on a finished run's frames, compared with its trajectory; writes the report.

    Writes into ``out_dir`` (default ``run_dir``): ``colmap_sfm/`` (COLMAP model, binary),
    ``colmap_trajectory_tum.txt`` (registered frames, COLMAP units) and ``colmap_check.json``.

    Returns:
        the report (as written to colmap_check.json): ``status`` (``"ok"`` or
        ``"too_few_registered"``), ``message``, ``colmap`` (:meth:`SfmResult.summary`),
        ``comparison`` (:func:`compare_trajectories`, None unless ok), inputs and settings.
    """
    from stvo.data import read_trajectory

    t0 = time.perf_counter()
    run_dir = Path(run_dir)
    src, info = open_run_frames(run_dir, stride, max_frames, input_path, calib, intrinsics)
    if len(src) < MIN_FRAMES:
        raise InputError(f"colmap-check: {len(src)} frames selected; COLMAP needs at least {MIN_FRAMES}")
    vo_t, vo_T = RunDir(run_dir).read_trajectory()
    gt = None
    gt_file = info["inputs"].get("gt")
    if gt_file and Path(gt_file).is_file():
        gt = read_trajectory(gt_file)
    elif src.has_ground_truth:
        gt = src.ground_truth()
    if gt is not None and gt[0] is None:
        gt = None  # KITTI-style file without timestamps cannot be associated
    sfm, report = _sfm_report(src, config, gt, progress)
    report["run_dir"] = str(run_dir)
    if sfm is None:
        return _write_stopped(Path(out_dir) if out_dir is not None else run_dir, report)
    report["inputs"] = {"input": str(src.path), "format": src.name, "stride_over_run": stride, "max_frames": max_frames,
                        "source_stride": int(info["inputs"].get("stride") or 1) * stride,
                        "working_size": list(sfm.image_size),
                        "intrinsics_from": (f"{RUN_JSON} working intrinsics (the run's --intrinsics are not recorded)"
                                            if isinstance(src, FramesWithIntrinsics) else "the input's camera")}
    if sfm.ok:
        c_t, c_T = sfm.registered_trajectory()
        report["comparison"] = compare_trajectories(vo_t, vo_T, c_t, c_T, gt=gt, n_frames=sfm.n_frames)
    report["seconds_total"] = round(time.perf_counter() - t0, 3)
    report["peak_memory_mb"] = peak_memory_mb()
    _write_outputs(Path(out_dir) if out_dir is not None else run_dir, sfm, report)
    return report


def colmap_check_input(
    input_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    calib: str | None = None,
    intrinsics=None,
    resize=None,
    stride: int = 1,
    max_frames: int | None = None,
    config: ColmapSfmConfig | None = None,
    progress: bool = True,
) -> dict:
    """COLMAP on a sequence without a VO run (reference numbers); compared with ground truth if any.

    Same outputs as :func:`colmap_check_run`; ``comparison`` then holds ``colmap_vs_gt``.
    """
    from stvo.data import open_input

    t0 = time.perf_counter()
    if stride < 1:
        raise InputError(f"--stride must be >= 1, got {stride}")
    if max_frames is not None and max_frames < 1:
        raise InputError(f"--max-frames must be >= 1, got {max_frames}")
    end = None if max_frames is None else max_frames * stride
    src = open_input(input_path, calib=calib, intrinsics=intrinsics, stride=stride, end=end,
                     resize=parse_resize(resize))
    if len(src) < MIN_FRAMES:
        raise InputError(f"colmap-check: {len(src)} frames selected; COLMAP needs at least {MIN_FRAMES}")
    gt = src.ground_truth() if src.has_ground_truth else None
    sfm, report = _sfm_report(src, config, gt, progress)
    if sfm is None:
        return _write_stopped(Path(out_dir), report)
    report["inputs"] = {"input": str(input_path), "format": src.name, "stride": stride, "max_frames": max_frames,
                        "resize": resize, "working_size": list(sfm.image_size)}
    if sfm.ok and gt is not None:
        c_t, c_T = sfm.registered_trajectory()
        report["comparison"] = {
            "frames": sfm.n_frames,
            "colmap_registered": sfm.n_registered,
            "registered_fraction": sfm.n_registered / sfm.n_frames,
            "colmap_vs_gt": ate_summary(c_t, c_T, gt[0], gt[1], "gt"),
        }
    report["seconds_total"] = round(time.perf_counter() - t0, 3)
    _write_outputs(Path(out_dir), sfm, report)
    return report


__all__ = [
    "ColmapSfmConfig",
    "FramesWithIntrinsics",
    "DEFAULT_MAX_FEATURES",
    "DEFAULT_OVERLAP",
    "MIN_REGISTERED",
    "SfmResult",
    "ate_summary",
    "colmap_check_input",
    "colmap_check_run",
    "compare_trajectories",
    "open_run_frames",
    "path_length",
    "run_sfm",
]
