"""COLMAP incremental SfM (pycolmap 4.2.1, CPU) on given feature tracks, refining the camera.

The keypoints and matches come from :mod:`stvo_map.calib.klt_tracks` instead of COLMAP's SIFT: the
images are imported into a COLMAP database (``pycolmap.import_images``, one camera), each image's
keypoints are its tracked points (``+0.5``: COLMAP's pixel centres), each pair of images within
``overlap`` keyframes gets the tracks they share as matches, COLMAP verifies them geometrically
(``pycolmap.geometric_verification``: RANSAC two-view geometry) and maps incrementally, bundle
adjustment refining the focal length (and a radial coefficient with ``SIMPLE_RADIAL``) from the
given prior. The largest reconstruction is kept.

Example:
    >>> res = run_track_sfm(grey, tracks, keyframes, prior=[f, f, cx, cy])
    >>> res.n_registered, res.camera_params
"""
from __future__ import annotations

import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo_map.export.colmap import COLMAP_PIXEL_OFFSET, IMAGE_NAME_FORMAT
from stvo_map.colmap.sfm import COLMAP_LOG_LEVEL, DEFAULT_OVERLAP, MIN_MODEL_SIZE, _colmap_log_level
from stvo.vo.klt import Tracks

# Fewest shared tracks for a pair of images to be matched (COLMAP's min_num_matches default, 15).
MIN_PAIR_MATCHES = 15
CAMERA_MODELS = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL")


@dataclass
class TrackSfmResult:
    """The kept reconstruction's camera and quality.

    Attributes:
        n_frames, n_registered: images given / registered in the kept model.
        model_sizes: registered images of every model, largest first.
        camera_params: COLMAP's refined parameters (``f cx cy [k]``, centres at +0.5) or None.
        mean_reprojection_error: px, of the kept model (None without points).
        n_points3D: points of the kept model.
        prior_focal: the focal length mapping started from.
        seconds: wall time.
    """

    n_frames: int
    n_registered: int = 0
    model_sizes: list = field(default_factory=list)
    camera_params: np.ndarray | None = None
    mean_reprojection_error: float | None = None
    n_points3D: int = 0
    prior_focal: float = 0.0
    seconds: float = 0.0


def run_track_sfm(images, tracks: Tracks, keyframes, prior, camera_model: str = "SIMPLE_PINHOLE",
                  overlap: int = DEFAULT_OVERLAP, seed: int = 0, num_threads: int = 1) -> TrackSfmResult:
    """Incremental SfM of the keyframes ``(K,)`` of ``tracks``, refining the camera from ``prior``.

    Args:
        images: the tracked frames (``(H, W)`` uint8), indexed like ``tracks``.
        tracks: :class:`~stvo_map.calib.klt_tracks.Tracks`.
        keyframes: frame indices to reconstruct.
        prior: ``(4,)`` ``fx fy cx cy`` (OpenCV pixel centres): the focal length BA starts from
            (mean of fx, fy) and the fixed principal point.
        camera_model: ``SIMPLE_PINHOLE`` or ``SIMPLE_RADIAL``.
        overlap: each keyframe is matched with its next ``overlap`` keyframes.
        seed: COLMAP's random seed.
        num_threads: COLMAP threads.
    """
    import cv2
    import pycolmap

    if camera_model not in CAMERA_MODELS:
        raise InputError(f"--calib auto: camera model must be one of {', '.join(CAMERA_MODELS)}, got {camera_model!r}")
    kf = [int(k) for k in keyframes]
    f0 = 0.5 * (float(prior[0]) + float(prior[1]))
    res = TrackSfmResult(n_frames=len(kf), prior_focal=f0)
    t0 = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="stvo_calib_"))
    try:
        img_dir, db_path, sparse = work / "images", work / "database.db", work / "sparse"
        img_dir.mkdir()
        sparse.mkdir()
        names = [IMAGE_NAME_FORMAT.format(k) for k in kf]
        for name, k in zip(names, kf):
            if not cv2.imwrite(str(img_dir / name), images[k]):
                raise InputError(f"--calib auto: cannot write image {img_dir / name}")
        params = [f0, float(prior[2]) + COLMAP_PIXEL_OFFSET, float(prior[3]) + COLMAP_PIXEL_OFFSET]
        if camera_model == "SIMPLE_RADIAL":
            params.append(0.0)
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera_model
        reader.camera_params = ",".join(repr(v) for v in params)
        with _colmap_log_level(COLMAP_LOG_LEVEL):
            pycolmap.Database.open(db_path).close()  # creates the schema
            pycolmap.import_images(db_path, img_dir, pycolmap.CameraMode.SINGLE, image_names=names, options=reader)
            db = pycolmap.Database.open(db_path)
            try:
                image_id = {im.name: im.image_id for im in db.read_all_images()}
                for name, k in zip(names, kf):
                    db.write_keypoints(image_id[name], (tracks.xy[k] + COLMAP_PIXEL_OFFSET).astype(np.float32))
                for a in range(len(kf)):
                    for b in range(a + 1, min(a + 1 + overlap, len(kf))):
                        ia, ib = tracks.shared(kf[a], kf[b])
                        if len(ia) >= MIN_PAIR_MATCHES:
                            db.write_matches(image_id[names[a]], image_id[names[b]],
                                             np.stack([ia, ib], axis=1).astype(np.uint32))
            finally:
                db.close()
            verifier = pycolmap.GeometricVerifierOptions()
            if hasattr(verifier, "num_threads"):
                verifier.num_threads = num_threads
            pycolmap.geometric_verification(db_path, verifier_options=verifier)
            opt = pycolmap.IncrementalPipelineOptions()
            opt.ba_refine_focal_length = True
            opt.ba_refine_principal_point = False  # COLMAP's default: ill-conditioned from a video
            opt.ba_refine_extra_params = camera_model == "SIMPLE_RADIAL"
            opt.mapper.abs_pose_refine_focal_length = True
            opt.mapper.abs_pose_refine_extra_params = camera_model == "SIMPLE_RADIAL"
            opt.min_model_size = MIN_MODEL_SIZE
            opt.num_threads = num_threads
            opt.random_seed = seed
            recs = pycolmap.incremental_mapping(db_path, img_dir, sparse, options=opt)
        recs = list(recs.values()) if isinstance(recs, dict) else list(recs)
        recs.sort(key=lambda r: r.num_reg_images(), reverse=True)
        res.model_sizes = [int(r.num_reg_images()) for r in recs]
        if recs:
            best = recs[0]
            res.n_registered = int(best.num_reg_images())
            res.n_points3D = int(best.num_points3D())
            if len(best.cameras):
                res.camera_params = np.asarray(next(iter(best.cameras.values())).params, np.float64).copy()
            if res.n_points3D:
                res.mean_reprojection_error = float(best.compute_mean_reprojection_error())
    finally:
        shutil.rmtree(work, ignore_errors=True)
        res.seconds = time.perf_counter() - t0
    return res
