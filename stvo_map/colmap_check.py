"""Cross-check a VO trajectory against COLMAP incremental structure-from-motion (pycolmap, CPU).

COLMAP runs on the same frames the VO saw (same working resolution, optionally every N-th one)
with the camera KNOWN and FIXED (``PINHOLE`` ``fx, fy, cx + 0.5, cy + 0.5``; focal length,
principal point and extra parameters are not refined), SIFT features, sequential matching and
incremental mapping. The reconstruction with the most registered images is kept (COLMAP's
first model can be a 2-image fragment). Its world-to-camera poses (``image.cam_from_world()``)
are inverted to camera-to-world ``T_wc`` and mapped to frames by image name.

The comparison (:func:`compare_trajectories`) reports

* the fraction of frames COLMAP registered;
* the Sim(3) ATE of the VO trajectory against COLMAP's on the commonly registered frames
  (in COLMAP's arbitrary units, and relative to COLMAP's path length over those frames; in
  metres too when ground truth is known: COLMAP is first Sim(3)-aligned to it);
* with ground truth: the Sim(3) ATE of each of COLMAP and the VO against it, on the common
  frames (and of the VO on all its frames).

When COLMAP registers fewer than :data:`MIN_REGISTERED` images the result says so
(``status = "too_few_registered"``) instead of raising.

Example:
    >>> src = open_input("../shared/data/tartanair/P000_320x240", end=60)
    >>> sfm = run_sfm(src)
    >>> print(sfm.n_registered, "of", sfm.n_frames, "frames registered")
    >>> report = compare_trajectories(vo_t, vo_T_wc, sfm.timestamps[sfm.registered], sfm.T_wc[sfm.registered])
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from stvo.errors import InputError, STVOError
from stvo.utils.atomic import write_text_atomic
from stvo_map.colmap_export import COLMAP_PIXEL_OFFSET, atomic_dir
from stvo_map.geometry import invert_poses

# COLMAP sequential matching: each image is matched with its next OVERLAP images (brief; COLMAP's
# default is also 10).
DEFAULT_OVERLAP = 10
# COLMAP's default SIFT feature budget per image (SiftExtractionOptions.max_num_features).
DEFAULT_MAX_FEATURES = 8192
# Fewest registered images that make a trajectory comparable: 3 non-collinear positions fix a Sim(3)
# (same rule as stvo.eval.ate.MIN_MATCHED).
MIN_REGISTERED = 3
# Fewest input frames worth running SfM on (same reason).
MIN_FRAMES = 3
# Keep COLMAP models from this size on (COLMAP's default is 10, which would drop every model of a
# short sequence; the largest model is taken anyway).
MIN_MODEL_SIZE = MIN_REGISTERED
# glog level while COLMAP runs: 3 = fatal only (LIBRARY_NOTES suggests 2 = errors; 3 also hides COLMAP's
# "Failed to create any sparse model", which the result reports itself).
COLMAP_LOG_LEVEL = 3
# Association tolerance between trajectories (s): the same frames carry the same timestamps, so
# only file rounding separates them (evo's default, stvo.eval.ate.DEFAULT_MAX_DIFF).
MAX_TIME_DIFF = 0.01
# Image file names of the frames given to COLMAP: the frame's number in the raw input.
NAME_FORMAT = "{:06d}.png"


@dataclass
class ColmapSfmConfig:
    """Settings of :func:`run_sfm`.

    Attributes:
        overlap: sequential matching neighbours per image.
        max_num_features: SIFT features per image.
        min_num_matches: fewest verified matches for an image pair to be used (COLMAP: 15).
        min_model_size: smallest model COLMAP keeps.
        loop_detection: vocabulary-tree loop detection (needs a vocabulary file; off).
        num_threads: CPU threads (-1: all).
        seed: COLMAP's random seed (RANSAC, initial pair); -1 = random.
        max_runtime_seconds: stop mapping after this long (-1: no limit).
    """

    overlap: int = DEFAULT_OVERLAP
    max_num_features: int = DEFAULT_MAX_FEATURES
    min_num_matches: int = 15
    min_model_size: int = MIN_MODEL_SIZE
    loop_detection: bool = False
    num_threads: int = -1
    seed: int = 0
    max_runtime_seconds: int = -1


@dataclass
class SfmResult:
    """COLMAP's poses of the input frames.

    Attributes:
        names: (N,) image names given to COLMAP, in input order.
        timestamps: (N,) frame timestamps (s).
        registered: (N,) bool, the frame is in the kept reconstruction.
        T_wc: (N, 4, 4) camera-to-world poses (NaN where not registered), COLMAP's units.
        image_size: (W, H).
        intrinsics: (4,) ``fx fy cx cy`` (OpenCV pixel centres) given to COLMAP.
        n_models: number of reconstructions COLMAP produced.
        model_sizes: registered images of each of them, largest first.
        n_points3D, mean_reprojection_error, mean_track_length: of the kept reconstruction.
        seconds: wall time per stage (``write_images``, ``features``, ``matching``, ``mapping``).
        reconstruction: the kept ``pycolmap.Reconstruction`` (None when there is none).
    """

    names: list[str]
    timestamps: np.ndarray
    registered: np.ndarray
    T_wc: np.ndarray
    image_size: tuple[int, int]
    intrinsics: np.ndarray
    n_models: int = 0
    model_sizes: list[int] = field(default_factory=list)
    n_points3D: int = 0
    mean_reprojection_error: float | None = None
    mean_track_length: float | None = None
    seconds: dict = field(default_factory=dict)
    reconstruction: object = field(default=None, repr=False)

    @property
    def n_frames(self) -> int:
        return len(self.names)

    @property
    def n_registered(self) -> int:
        return int(self.registered.sum())

    @property
    def ok(self) -> bool:
        """Enough registered images to compare trajectories."""
        return self.n_registered >= MIN_REGISTERED

    def registered_trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """``timestamps (M,)`` and ``T_wc (M, 4, 4)`` of the registered frames."""
        return self.timestamps[self.registered].copy(), self.T_wc[self.registered].copy()

    def summary(self) -> dict:
        """JSON-friendly summary (no poses)."""
        return {
            "frames": self.n_frames,
            "registered": self.n_registered,
            "registered_fraction": self.n_registered / max(self.n_frames, 1),
            "unregistered_names": [n for n, r in zip(self.names, self.registered) if not r],
            "image_size": list(self.image_size),
            "intrinsics": [float(v) for v in self.intrinsics],
            "models": self.n_models,
            "model_sizes": self.model_sizes,
            "points3D": self.n_points3D,
            "mean_reprojection_error_px": self.mean_reprojection_error,
            "mean_track_length": self.mean_track_length,
            "seconds": self.seconds,
        }


@contextlib.contextmanager
def _colmap_log_level(level: int) -> Iterator[None]:
    import pycolmap

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def _frames_to_folder(frames: Iterable, folder: Path, progress: bool, total: int | None):
    """Write the frames as PNGs; returns names, timestamps, intrinsics (4,), (W, H)."""
    import cv2
    from tqdm import tqdm

    names, stamps = [], []
    K, size = None, None
    for fr in tqdm(frames, total=total, desc="colmap: frames", unit="frame", disable=not progress,
                   file=sys.stderr, dynamic_ncols=True):
        h, w = fr.image.shape[:2]
        if K is None:
            K, size = np.asarray(fr.intrinsics, np.float64).reshape(4), (w, h)
        elif (w, h) != size or not np.allclose(fr.intrinsics, K, rtol=0, atol=1e-9):
            raise InputError(f"colmap-check: frame {fr.index} is {w}x{h} with intrinsics {list(fr.intrinsics)}, "
                             f"the first frame {size[0]}x{size[1]} with {list(K)}: COLMAP needs one camera")
        name = NAME_FORMAT.format(int(getattr(fr, "source_index", fr.index)))
        if names and name in names[-1:]:
            raise InputError(f"colmap-check: two frames would both be named {name}")
        if not cv2.imwrite(str(folder / name), fr.image):
            raise InputError(f"colmap-check: cannot write image {folder / name}")
        names.append(name)
        stamps.append(float(fr.timestamp))
    if len(set(names)) != len(names):
        raise InputError("colmap-check: the frames' source indices are not unique")
    return names, np.asarray(stamps, np.float64), K, size


def run_sfm(
    frames: Iterable,
    config: ColmapSfmConfig | None = None,
    workdir: str | os.PathLike | None = None,
    progress: bool = True,
) -> SfmResult:
    """COLMAP incremental SfM on frames with known, fixed pinhole intrinsics.

    Args:
        frames: :class:`stvo.data.Frame` s (e.g. a :class:`~stvo.data.FrameSource`), all of one
            size and intrinsics; ``timestamp``, ``image`` (BGR), ``intrinsics``, ``source_index``
            are used.
        config: :class:`ColmapSfmConfig`.
        workdir: folder for COLMAP's images, database and models (default: a temporary folder,
            removed afterwards).
        progress: tqdm bars on stderr.

    Returns:
        :class:`SfmResult` (check ``.ok``: COLMAP may register fewer than 3 images).

    Raises:
        InputError: fewer than :data:`MIN_FRAMES` frames, or frames of different cameras.
    """
    import pycolmap
    from tqdm import tqdm

    cfg = config or ColmapSfmConfig()
    if cfg.overlap < 1:
        raise InputError(f"colmap-check: overlap must be >= 1, got {cfg.overlap}")
    total = len(frames) if hasattr(frames, "__len__") else None
    if total is not None and total < MIN_FRAMES:
        raise InputError(f"colmap-check: {total} frames selected; COLMAP needs at least {MIN_FRAMES}")
    own_tmp = workdir is None
    work = Path(tempfile.mkdtemp(prefix="stvo_colmap_")) if own_tmp else Path(workdir)
    try:
        img_dir, db, sparse = work / "images", work / "database.db", work / "sparse"
        if img_dir.exists() or db.exists() or sparse.exists():
            raise InputError(f"colmap-check: work folder {work} is not empty (images/, database.db or sparse/ exist)")
        img_dir.mkdir(parents=True)
        sparse.mkdir()
        seconds = {}
        t = time.perf_counter()
        names, stamps, K, size = _frames_to_folder(frames, img_dir, progress, total)
        seconds["write_images"] = time.perf_counter() - t
        if len(names) < MIN_FRAMES:
            raise InputError(f"colmap-check: {len(names)} frames selected; COLMAP needs at least {MIN_FRAMES}")

        fx, fy, cx, cy = K
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        reader.camera_params = ",".join(repr(float(v)) for v in
                                        (fx, fy, cx + COLMAP_PIXEL_OFFSET, cy + COLMAP_PIXEL_OFFSET))
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.use_gpu = False
        extraction.num_threads = cfg.num_threads
        extraction.sift.max_num_features = cfg.max_num_features
        matching = pycolmap.FeatureMatchingOptions()
        matching.use_gpu = False
        matching.num_threads = cfg.num_threads
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = cfg.overlap
        pairing.loop_detection = cfg.loop_detection
        pipeline = pycolmap.IncrementalPipelineOptions()
        pipeline.ba_refine_focal_length = False
        pipeline.ba_refine_principal_point = False
        pipeline.ba_refine_extra_params = False
        pipeline.mapper.abs_pose_refine_focal_length = False
        pipeline.mapper.abs_pose_refine_extra_params = False
        pipeline.min_num_matches = cfg.min_num_matches
        pipeline.min_model_size = cfg.min_model_size
        pipeline.num_threads = cfg.num_threads
        pipeline.random_seed = cfg.seed
        pipeline.max_runtime_seconds = int(cfg.max_runtime_seconds)

        with _colmap_log_level(COLMAP_LOG_LEVEL):
            t = time.perf_counter()
            if progress:
                print(f"colmap: SIFT features of {len(names)} images ...", file=sys.stderr)
            pycolmap.extract_features(db, img_dir, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                      extraction_options=extraction, device=pycolmap.Device.cpu)
            seconds["features"] = time.perf_counter() - t
            t = time.perf_counter()
            if progress:
                print(f"colmap: sequential matching (overlap {cfg.overlap}) ...", file=sys.stderr)
            pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing,
                                      device=pycolmap.Device.cpu)
            seconds["matching"] = time.perf_counter() - t
            t = time.perf_counter()
            bar = tqdm(total=len(names), desc="colmap: mapping", unit="image", disable=not progress,
                       file=sys.stderr, dynamic_ncols=True)
            try:
                recs = pycolmap.incremental_mapping(db, img_dir, sparse, options=pipeline,
                                                    next_image_callback=lambda: bar.update(1))
            finally:
                bar.close()
            seconds["mapping"] = time.perf_counter() - t

        recs = list(recs.values()) if isinstance(recs, dict) else list(recs)
        recs.sort(key=lambda r: r.num_reg_images(), reverse=True)
        index = {n: i for i, n in enumerate(names)}
        registered = np.zeros(len(names), bool)
        T_wc = np.full((len(names), 4, 4), np.nan)
        best = recs[0] if recs else None
        if best is not None:
            for im in best.images.values():
                if not im.has_pose or im.name not in index:
                    continue
                T_cw = np.eye(4)
                T_cw[:3, :4] = im.cam_from_world().matrix()  # a method: world-to-camera Rigid3d
                i = index[im.name]
                T_wc[i] = invert_poses(T_cw)
                registered[i] = True
        has_points = best is not None and best.num_points3D() > 0
        return SfmResult(
            names=names,
            timestamps=stamps,
            registered=registered,
            T_wc=T_wc,
            image_size=size,
            intrinsics=K,
            n_models=len(recs),
            model_sizes=[int(r.num_reg_images()) for r in recs],
            n_points3D=0 if best is None else int(best.num_points3D()),
            mean_reprojection_error=float(best.compute_mean_reprojection_error()) if has_points else None,
            mean_track_length=float(best.compute_mean_track_length()) if has_points else None,
            seconds={k: round(v, 3) for k, v in seconds.items()},
            reconstruction=best,
        )
    finally:
        if own_tmp:
            shutil.rmtree(work, ignore_errors=True)


# ----------------------------------------------------------------------------------------------
def path_length(T_wc: np.ndarray) -> float:
    """Length of the polyline through the camera centres of ``T_wc (N, 4, 4)``."""
    p = np.asarray(T_wc)[:, :3, 3]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def _ate_dict(est_t, est_T, ref_t, ref_T, ref_name: str) -> dict:
    """Sim(3) ATE as a dict (``{"error": ...}`` when it cannot be computed)."""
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
    t = np.asarray(t, np.float64).reshape(-1)
    wanted = np.asarray(wanted, np.float64).reshape(-1)
    if len(t) == 0:
        return np.zeros(len(wanted), np.int64), np.zeros(len(wanted), bool)
    order = np.argsort(t, kind="stable")
    ts = t[order]
    j = np.clip(np.searchsorted(ts, wanted), 0, len(ts) - 1)
    jm = np.clip(j - 1, 0, len(ts) - 1)
    j = np.where(np.abs(ts[jm] - wanted) <= np.abs(ts[j] - wanted), jm, j)
    return order[j], np.abs(ts[j] - wanted) <= MAX_TIME_DIFF


def _select(t: np.ndarray, T: np.ndarray, wanted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``(t, T)`` nearest in time to each of ``wanted`` that lie within :data:`MAX_TIME_DIFF`."""
    idx, ok = _nearest(t, wanted)
    return np.asarray(t, np.float64)[idx[ok]], np.asarray(T)[idx[ok]]


def _common(a_t, a_T, b_t, b_T):
    """The poses of ``a`` and ``b`` at the timestamps both have: ``(t (K,), a_T (K,4,4), b_T (K,4,4))``."""
    a_t = np.asarray(a_t, np.float64).reshape(-1)
    idx, ok = _nearest(b_t, a_t)
    return a_t[ok], np.asarray(a_T)[ok], np.asarray(b_T)[idx[ok]]


def _apply_sim3(S: np.ndarray, T_wc: np.ndarray) -> np.ndarray:
    """Map camera-to-world poses by a similarity ``S = [[s R, t], [0, 1]]`` (positions and rotations)."""
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    R = S[:3, :3] / s
    out = np.array(T_wc, dtype=np.float64, copy=True)
    out[:, :3, :3] = R @ out[:, :3, :3]
    out[:, :3, 3] = out[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    return out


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
        n_frames: frames given to COLMAP (for ``registered_fraction``); default: those of the VO
            that fall within the COLMAP time span are not guessed, ``len(vo_timestamps)`` is used.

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
        "vo_vs_colmap": _ate_dict(t_common, vo_common, t_common, c_common, "colmap"),
    }
    if gt is None or gt[0] is None or len(gt[0]) == 0:
        return out
    g_t, g_T = np.asarray(gt[0], np.float64), np.asarray(gt[1], np.float64)
    out["colmap_vs_gt"] = _ate_dict(t_common, c_common, g_t, g_T, "gt")
    out["vo_vs_gt_common"] = _ate_dict(t_common, vo_common, g_t, g_T, "gt")
    out["vo_vs_gt"] = _ate_dict(vo_t, vo_T, g_t, g_T, "gt")
    if "alignment" in out["colmap_vs_gt"]:
        c_metric = _apply_sim3(np.asarray(out["colmap_vs_gt"]["alignment"]), c_common)
        out["vo_vs_colmap_metric"] = _ate_dict(t_common, vo_common, t_common, c_metric, "colmap aligned to gt")
    return out


# ----------------------------------------------------------------------------------------------
def _read_run(run_dir: Path) -> dict:
    if not run_dir.is_dir():
        raise InputError(f"run folder not found: {run_dir}")
    path = run_dir / "run.json"
    if not path.is_file():
        raise InputError(f"{run_dir} is not a finished `stvo-map run` output: run.json is missing")
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read ({e})") from None
    if not isinstance(info, dict) or not isinstance(info.get("inputs"), dict) or "input" not in info["inputs"]:
        raise InputError(f"{path}: no 'inputs.input' entry (not written by `stvo-map run`?)")
    if not (run_dir / "trajectory_tum.txt").is_file():
        raise InputError(f"{run_dir}: trajectory_tum.txt is missing (the run failed?)")
    return info


def _parse_resize(value):
    if value is None:
        return None
    if isinstance(value, (list, tuple)) and len(value) == 2:
        return (int(value[0]), int(value[1]))
    if isinstance(value, int):
        return value
    try:
        w, h = (int(v) for v in str(value).lower().split("x"))
    except ValueError:
        raise InputError(f"resize: expected WxH like 320x240, got '{value}'") from None
    return (w, h)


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
        ``(source, run_info)``: the :class:`~stvo.data.FrameSource` and the parsed run.json.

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
    working = inp.get("intrinsics")
    kw = dict(calib=calib, intrinsics=intrinsics, stride=total_stride, end=end, resize=_parse_resize(inp.get("resize")))
    try:
        src = open_input(path, **kw)
    except InputError as e:
        if intrinsics is not None or calib is not None or not working:
            raise
        # the run was given --intrinsics (not recorded): open without them, the images do not depend on
        # a distortion-free camera; the run's working intrinsics are used below
        try:
            src = open_input(path, **{**kw, "intrinsics": [1.0, 1.0, 0.0, 0.0]})
        except InputError:
            raise e from None
        src._working_intrinsics_override = np.asarray(working, np.float64)
    size = inp.get("working_size")
    if size is not None and tuple(src.image_size) != tuple(int(v) for v in size):
        raise InputError(f"{path}: frames open at {src.image_size[0]}x{src.image_size[1]}, the run worked at "
                         f"{size[0]}x{size[1]}; pass the run's --calib/--intrinsics")
    if working is not None and getattr(src, "_working_intrinsics_override", None) is None and intrinsics is None \
            and not np.allclose(src.intrinsics, working, rtol=1e-6, atol=1e-6):
        raise InputError(f"{path}: frames open with intrinsics {list(src.intrinsics)}, the run used {working}; "
                         "pass the run's --calib/--intrinsics")
    return src, info


class _WithIntrinsics:
    """Frames of a source with their intrinsics replaced (a run given ``--intrinsics``)."""

    def __init__(self, src, K: np.ndarray):
        self._src, self._K = src, np.asarray(K, np.float64)

    def __len__(self):
        return len(self._src)

    def __iter__(self):
        for fr in self._src:
            fr.intrinsics = self._K.copy()
            yield fr


def _sfm_frames(src):
    K = getattr(src, "_working_intrinsics_override", None)
    return src if K is None else _WithIntrinsics(src, K)


def _write_outputs(out_dir: Path, sfm: SfmResult, report: dict) -> list[str]:
    """colmap_sfm/ (model), colmap_trajectory_tum.txt, colmap_check.json (last), atomically each."""
    from stvo.data import write_tum

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    if sfm.reconstruction is not None:
        with atomic_dir(out_dir / "colmap_sfm") as tmp:
            sfm.reconstruction.write(str(tmp))
        written.append("colmap_sfm")
    if sfm.n_registered > 0:
        t, T = sfm.registered_trajectory()
        write_tum(out_dir / "colmap_trajectory_tum.txt", t, T)
        written.append("colmap_trajectory_tum.txt")
    written.append("colmap_check.json")
    report["outputs"] = written
    write_text_atomic(out_dir / "colmap_check.json", json.dumps(report, indent=2, default=_json_default) + "\n")
    return written


def _json_default(o):
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _status(sfm: SfmResult) -> tuple[str, str | None]:
    if sfm.ok:
        return "ok", None
    return "too_few_registered", (
        f"COLMAP registered only {sfm.n_registered} of {sfm.n_frames} frames (needs {MIN_REGISTERED} to "
        "compare trajectories): too little texture or parallax, or too large motion between frames; "
        "try a smaller --stride")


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
    from stvo.data import read_trajectory, read_tum

    t0 = time.perf_counter()
    run_dir = Path(run_dir)
    src, info = open_run_frames(run_dir, stride, max_frames, input_path, calib, intrinsics)
    if len(src) < MIN_FRAMES:
        raise InputError(f"colmap-check: {len(src)} frames selected; COLMAP needs at least {MIN_FRAMES}")
    vo_t, vo_T = read_tum(run_dir / "trajectory_tum.txt")
    gt = None
    gt_file = info["inputs"].get("gt")
    if gt_file and Path(gt_file).is_file():
        gt = read_trajectory(gt_file)
    elif src.has_ground_truth:
        gt = src.ground_truth()
    if gt is not None and gt[0] is None:
        gt = None  # KITTI-style file without timestamps cannot be associated
    cfg = config or ColmapSfmConfig()
    sfm = run_sfm(_sfm_frames(src), cfg, progress=progress)
    status, message = _status(sfm)
    report = {
        "command": "stvo-map colmap-check",
        "status": status,
        "message": message,
        "run_dir": str(run_dir),
        "inputs": {"input": str(src.path), "format": src.name, "stride_over_run": stride, "max_frames": max_frames,
                   "source_stride": int(info["inputs"].get("stride") or 1) * stride,
                   "working_size": list(sfm.image_size)},
        "config": asdict(cfg),
        "colmap": sfm.summary(),
        "ground_truth": gt is not None,
        "comparison": None,
    }
    if sfm.ok:
        c_t, c_T = sfm.registered_trajectory()
        report["comparison"] = compare_trajectories(vo_t, vo_T, c_t, c_T, gt=gt, n_frames=sfm.n_frames)
    report["seconds_total"] = round(time.perf_counter() - t0, 3)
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
                     resize=_parse_resize(resize))
    if len(src) < MIN_FRAMES:
        raise InputError(f"colmap-check: {len(src)} frames selected; COLMAP needs at least {MIN_FRAMES}")
    gt = src.ground_truth() if src.has_ground_truth else None
    cfg = config or ColmapSfmConfig()
    sfm = run_sfm(src, cfg, progress=progress)
    status, message = _status(sfm)
    report = {
        "command": "stvo-map colmap-check",
        "status": status,
        "message": message,
        "run_dir": None,
        "inputs": {"input": str(input_path), "format": src.name, "stride": stride, "max_frames": max_frames,
                   "resize": resize, "working_size": list(sfm.image_size)},
        "config": asdict(cfg),
        "colmap": sfm.summary(),
        "ground_truth": gt is not None,
        "comparison": None,
    }
    if sfm.ok and gt is not None:
        c_t, c_T = sfm.registered_trajectory()
        report["comparison"] = {
            "frames": sfm.n_frames,
            "colmap_registered": sfm.n_registered,
            "registered_fraction": sfm.n_registered / sfm.n_frames,
            "colmap_vs_gt": _ate_dict(c_t, c_T, gt[0], gt[1], "gt"),
        }
    report["seconds_total"] = round(time.perf_counter() - t0, 3)
    _write_outputs(Path(out_dir), sfm, report)
    return report


__all__ = [
    "ColmapSfmConfig",
    "MIN_REGISTERED",
    "SfmResult",
    "colmap_check_input",
    "colmap_check_run",
    "compare_trajectories",
    "open_run_frames",
    "path_length",
    "run_sfm",
]
