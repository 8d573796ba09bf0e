"""COLMAP incremental structure-from-motion (pycolmap 4.2.1, CPU) on frames with a known camera.

The camera is KNOWN and FIXED: ``PINHOLE`` with ``fx, fy, cx + 0.5, cy + 0.5`` (COLMAP puts pixel
centres at +0.5), and focal length, principal point and extra parameters are not refined. SIFT
features, sequential matching (each image with its next ``overlap``), incremental mapping; the
reconstruction with the most registered images is kept (COLMAP's first model can be a 2-image
fragment). Its world-to-camera poses (``image.cam_from_world()``, a method) are inverted to
camera-to-world ``T_wc`` and mapped back to frames by image name (image ids are not in file order).

Example:
    >>> sfm = run_sfm(open_input("datasets/tartanair/P000", end=60))
    >>> print(sfm.n_registered, "of", sfm.n_frames, "frames registered")
    >>> t, T_wc = sfm.registered_trajectory()
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from stvo.errors import InputError
from stvo.utils.interrupt import check_stop
from stvo.geom.pinhole import invert_poses
from stvo_map.colmap.driver import (MIN_MODEL_SIZE, MIN_REGISTERED, colmap_log_level, incremental_options,
                                    largest_first, map_incremental, model_camera, reader_options)
from stvo_map.export.colmap import IMAGE_NAME_FORMAT

# COLMAP sequential matching: each image is matched with its next OVERLAP images (brief; COLMAP's
# default is also 10).
DEFAULT_OVERLAP = 10
# COLMAP's default SIFT feature budget per image (SiftExtractionOptions.max_num_features).
DEFAULT_MAX_FEATURES = 8192
# Fewest input frames worth running SfM on (as many as registered images make a trajectory comparable).
MIN_FRAMES = MIN_REGISTERED
# Image file names of the frames given to COLMAP: the frame's number in the raw input (the same names
# as the keyframe COLMAP export, stvo_map.export.colmap.image_names).
NAME_FORMAT = IMAGE_NAME_FORMAT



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
    # Self-calibration (stvo_map.calib.self_calib): "PINHOLE" with the frames' intrinsics held fixed is the
    # cross-check; "SIMPLE_RADIAL" / "PINHOLE" with refine_intrinsics=True lets bundle adjustment
    # refine the focal length (and the radial coefficient), starting from the frames' intrinsics.
    camera_model: str = "PINHOLE"
    refine_intrinsics: bool = False
    # None: COLMAP's defaults (SIFT peak threshold 0.0067; initial-pair triangulation angle 16 deg)
    sift_peak_threshold: float | None = None
    init_min_tri_angle: float | None = None
    # "incremental" (COLMAP's incremental mapper) or "global" (pycolmap.global_mapping: GLOMAP's
    # rotation averaging + global positioning + BA, on the same features and matches), on the CPU.
    mapper: str = "incremental"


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
        camera_model: COLMAP camera model used.
        camera_params: the kept reconstruction's camera parameters in COLMAP's order and pixel
            convention (``PINHOLE``: fx fy cx cy; ``SIMPLE_PINHOLE``: f cx cy; ``SIMPLE_RADIAL``: f cx cy k;
            centres at +0.5),
            refined when ``refine_intrinsics`` (None without a reconstruction).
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
    camera_model: str = "PINHOLE"
    camera_params: np.ndarray | None = None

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


MAPPERS = ("incremental", "global")


def _global_options(cfg: ColmapSfmConfig):
    """``pycolmap.GlobalPipelineOptions`` matching the incremental settings of ``cfg`` (CPU only)."""
    import pycolmap

    opt = pycolmap.GlobalPipelineOptions()
    opt.num_threads = cfg.num_threads
    opt.random_seed = cfg.seed
    opt.min_num_matches = cfg.min_num_matches
    opt.min_model_size = cfg.min_model_size
    m = opt.mapper
    m.num_threads, m.random_seed = cfg.num_threads, cfg.seed
    m.global_positioning.use_gpu = False
    m.bundle_adjustment.ceres.use_gpu = False
    m.bundle_adjustment.refine_focal_length = cfg.refine_intrinsics
    m.bundle_adjustment.refine_extra_params = cfg.refine_intrinsics
    m.bundle_adjustment.refine_principal_point = False
    return opt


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
    if cfg.mapper not in MAPPERS:
        raise InputError(f"colmap: mapper must be one of {', '.join(MAPPERS)}, got {cfg.mapper!r}")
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

        reader = reader_options(cfg.camera_model, K)  # the known camera (the prior when refined)
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.use_gpu = False
        extraction.num_threads = cfg.num_threads
        extraction.sift.max_num_features = cfg.max_num_features
        if cfg.sift_peak_threshold is not None:
            extraction.sift.peak_threshold = cfg.sift_peak_threshold
        matching = pycolmap.FeatureMatchingOptions()
        matching.use_gpu = False
        matching.num_threads = cfg.num_threads
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = cfg.overlap
        pairing.loop_detection = cfg.loop_detection
        pipeline = incremental_options(cfg.refine_intrinsics, cfg.refine_intrinsics, cfg.num_threads, cfg.seed,
                                       min_model_size=cfg.min_model_size)
        pipeline.min_num_matches = cfg.min_num_matches
        if cfg.init_min_tri_angle is not None:
            pipeline.mapper.init_min_tri_angle = cfg.init_min_tri_angle
        pipeline.max_runtime_seconds = int(cfg.max_runtime_seconds)

        with colmap_log_level():
            t = time.perf_counter()
            if progress:
                print(f"colmap: SIFT features of {len(names)} images ...", file=sys.stderr)
            pycolmap.extract_features(db, img_dir, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                      extraction_options=extraction, device=pycolmap.Device.cpu)
            seconds["features"] = time.perf_counter() - t
            check_stop()  # Ctrl-C / SIGTERM (stvo.utils.interrupt): stop between COLMAP's steps
            t = time.perf_counter()
            if progress:
                print(f"colmap: sequential matching (overlap {cfg.overlap}) ...", file=sys.stderr)
            pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing,
                                      device=pycolmap.Device.cpu)
            seconds["matching"] = time.perf_counter() - t
            check_stop()
            t = time.perf_counter()
            bar = tqdm(total=len(names), desc="colmap: mapping", unit="image", disable=not progress,
                       file=sys.stderr, dynamic_ncols=True)
            try:
                if cfg.mapper == "global":
                    recs = largest_first(pycolmap.global_mapping(db, img_dir, sparse, options=_global_options(cfg)))
                else:  # the callback fires once per image registered after the initial pair
                    recs = map_incremental(db, img_dir, sparse, pipeline, next_image_callback=lambda: bar.update(1))
                if recs:
                    bar.n = recs[0].num_reg_images()
                    bar.set_postfix(models=len(recs))
                    bar.refresh()
            finally:
                bar.close()
            seconds["mapping"] = time.perf_counter() - t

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
            camera_model=cfg.camera_model,
            camera_params=model_camera(best),
        )
    finally:
        if own_tmp:
            shutil.rmtree(work, ignore_errors=True)
