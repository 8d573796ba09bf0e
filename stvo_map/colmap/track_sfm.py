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
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo_map.colmap.driver import colmap_log_level, incremental_options, map_incremental, model_camera, reader_options
from stvo_map.colmap.sfm import DEFAULT_OVERLAP
from stvo_map.export.colmap import COLMAP_PIXEL_OFFSET, IMAGE_NAME_FORMAT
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
        reconstruction: the kept ``pycolmap.Reconstruction`` (None without one).
    """

    n_frames: int
    n_registered: int = 0
    model_sizes: list = field(default_factory=list)
    camera_params: np.ndarray | None = None
    mean_reprojection_error: float | None = None
    n_points3D: int = 0
    prior_focal: float = 0.0
    seconds: float = 0.0
    reconstruction: object = field(default=None, repr=False)  # the kept pycolmap.Reconstruction (TrackSfm.refit)


def run_track_sfm(images, tracks: Tracks, keyframes, prior, camera_model: str = "SIMPLE_PINHOLE",
                  overlap: int = DEFAULT_OVERLAP, seed: int = 0, num_threads: int = 1) -> TrackSfmResult:
    """Incremental SfM of the keyframes ``(K,)`` of ``tracks``, refining the camera from ``prior``
    (one :meth:`TrackSfm.run`; several runs on the same tracks share their work through one
    :class:`TrackSfm`).

    Args:
        images: the tracked frames (``(H, W)`` uint8), indexed like ``tracks``.
        tracks: :class:`~stvo.vo.klt.Tracks`.
        keyframes: frame indices to reconstruct.
        prior: ``(4,)`` ``fx fy cx cy`` (OpenCV pixel centres): the focal length BA starts from
            (mean of fx, fy) and the fixed principal point.
        camera_model: ``SIMPLE_PINHOLE`` or ``SIMPLE_RADIAL``.
        overlap: each keyframe is matched with its next ``overlap`` keyframes.
        seed: COLMAP's random seed (mapping and the pairs' RANSAC).
        num_threads: COLMAP threads.
    """
    with TrackSfm(images, tracks, overlap=overlap, seed=seed, num_threads=num_threads) as sfm:
        return sfm.run(keyframes, prior, camera_model)


class TrackSfm:
    """COLMAP runs on the tracks of one clip, from several priors and keyframe sets (self-calibration).

    The frames are written once; every pair of keyframes is verified once, by the first run that
    needs it, and its verified two-view geometry is copied into the database of every later run.
    The verification does not depend on the run's prior: it is the uncalibrated one (fundamental
    matrix and homography, COLMAP's choice for a camera without a known focal length, which is
    what is being estimated), with a fixed RANSAC seed. Each run then maps with its own camera
    prior (``has_prior_focal_length``, as ``import_images`` sets it from given parameters).

    Args: as :func:`run_track_sfm`. Use as a context manager (or call :meth:`close`): the
    temporary folder is removed at the end.
    """

    def __init__(self, images, tracks: Tracks, overlap: int = DEFAULT_OVERLAP, seed: int = 0,
                 num_threads: int = 1) -> None:
        self.images, self.tracks = images, tracks
        self.overlap, self.seed, self.num_threads = int(overlap), int(seed), int(num_threads)
        self._work = Path(tempfile.mkdtemp(prefix="stvo_calib_"))
        self._img_dir = self._work / "images"
        self._img_dir.mkdir()
        self._written: set[int] = set()
        self._verified: dict = {}  # (frame a, frame b) -> pycolmap.TwoViewGeometry, or None (not verified)
        self._n_db = 0
        # the folder goes also when a run raises and the caller never closes (at collection or exit)
        self._cleanup = weakref.finalize(self, shutil.rmtree, str(self._work), True)

    def __enter__(self) -> "TrackSfm":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._cleanup()

    def pairs(self, keyframes) -> list[tuple[int, int]]:
        """Pairs of frames ``(a, b)`` matched for ``keyframes``: each with its next ``overlap``
        keyframes, when they share at least :data:`MIN_PAIR_MATCHES` tracks."""
        kf = [int(k) for k in keyframes]
        out = []
        for a in range(len(kf)):
            for b in range(a + 1, min(a + 1 + self.overlap, len(kf))):
                if len(self.tracks.shared(kf[a], kf[b])[0]) >= MIN_PAIR_MATCHES:
                    out.append((kf[a], kf[b]))
        return out

    def _database(self, frames: list[int], reader) -> tuple[Path, dict[int, int]]:
        """A new database of ``frames`` (images imported with ``reader``, keypoints written):
        ``(path, frame -> image id)``."""
        import cv2
        import pycolmap

        for k in frames:
            if k not in self._written:
                if not cv2.imwrite(str(self._img_dir / IMAGE_NAME_FORMAT.format(k)), self.images[k]):
                    raise InputError(f"--calib auto: cannot write image {self._img_dir / IMAGE_NAME_FORMAT.format(k)}")
                self._written.add(k)
        self._n_db += 1
        path = self._work / f"database_{self._n_db}.db"
        names = [IMAGE_NAME_FORMAT.format(k) for k in frames]
        pycolmap.Database.open(path).close()  # creates the schema
        pycolmap.import_images(path, self._img_dir, pycolmap.CameraMode.SINGLE, image_names=names, options=reader)
        db = pycolmap.Database.open(path)
        try:
            by_name = {im.name: im.image_id for im in db.read_all_images()}
            ids = {k: by_name[n] for k, n in zip(frames, names)}
            for k in frames:
                db.write_keypoints(ids[k], (self.tracks.xy[k] + COLMAP_PIXEL_OFFSET).astype(np.float32))
        finally:
            db.close()
        return path, ids

    def _matches(self, a: int, b: int) -> np.ndarray:
        ia, ib = self.tracks.shared(a, b)
        return np.stack([ia, ib], axis=1).astype(np.uint32)

    def _verify(self, pairs: list[tuple[int, int]]) -> None:
        """Verify the pairs not verified yet (one COLMAP verification of all of them)."""
        import pycolmap

        new = [p for p in pairs if p not in self._verified]
        if not new:
            return
        frames = sorted({k for p in new for k in p})
        reader = reader_options("SIMPLE_PINHOLE")  # no parameters given: no prior focal length, uncalibrated
        path, ids = self._database(frames, reader)
        db = pycolmap.Database.open(path)
        try:
            for a, b in new:
                db.write_matches(ids[a], ids[b], self._matches(a, b))
        finally:
            db.close()
        verifier = pycolmap.GeometricVerifierOptions()
        verifier.num_threads = self.num_threads
        two_view = pycolmap.TwoViewGeometryOptions()
        two_view.ransac.random_seed = self.seed
        pycolmap.geometric_verification(path, verifier_options=verifier, two_view_geometry_options=two_view)
        db = pycolmap.Database.open(path)
        try:
            for a, b in new:
                ok = db.exists_two_view_geometry(ids[a], ids[b])
                self._verified[(a, b)] = db.read_two_view_geometry(ids[a], ids[b]) if ok else None
        finally:
            db.close()

    def run(self, keyframes, prior, camera_model: str = "SIMPLE_PINHOLE") -> TrackSfmResult:
        """Incremental SfM of ``keyframes`` from ``prior`` (:func:`run_track_sfm`)."""
        import pycolmap

        if camera_model not in CAMERA_MODELS:
            raise InputError(f"--calib auto: camera model must be one of {', '.join(CAMERA_MODELS)}, got {camera_model!r}")
        kf = [int(k) for k in keyframes]
        f0 = 0.5 * (float(prior[0]) + float(prior[1]))
        res = TrackSfmResult(n_frames=len(kf), prior_focal=f0)
        t0 = time.perf_counter()
        try:
            with colmap_log_level():
                pairs = self.pairs(kf)
                self._verify(pairs)
                reader = reader_options(camera_model, prior)  # f = the mean of fx, fy; k = 0
                path, ids = self._database(kf, reader)
                db = pycolmap.Database.open(path)
                try:
                    for a, b in pairs:
                        geometry = self._verified[(a, b)]
                        db.write_matches(ids[a], ids[b], self._matches(a, b))
                        if geometry is not None:
                            db.write_two_view_geometry(ids[a], ids[b], geometry)
                finally:
                    db.close()
                opt = incremental_options(True, camera_model == "SIMPLE_RADIAL", self.num_threads, self.seed)
                opt.extract_colors = False  # the points' colours are not used (COLMAP would read every image)
                sparse = self._work / f"sparse_{self._n_db}"
                sparse.mkdir()
                recs = map_incremental(path, self._img_dir, sparse, opt)
            res.model_sizes = [int(r.num_reg_images()) for r in recs]
            if recs:
                best = recs[0]
                res.n_registered = int(best.num_reg_images())
                res.n_points3D = int(best.num_points3D())
                res.camera_params = model_camera(best)
                if res.n_points3D:
                    res.mean_reprojection_error = float(best.compute_mean_reprojection_error())
                res.reconstruction = best
        finally:
            res.seconds = time.perf_counter() - t0
        return res

    def refit(self, result: TrackSfmResult, camera_model: str) -> TrackSfmResult:
        """``result``'s reconstruction with the camera ``camera_model`` (``SIMPLE_RADIAL``: the same
        focal length and ``k1 = 0`` to start), by one global bundle adjustment over the same images and
        points (focal length and radial term refined, principal point fixed): the nested model fitted
        to the same observations, which is what a likelihood-ratio test between the two assumes, for a
        fraction of a new incremental mapping. ``result`` itself is left as it was."""
        import pycolmap

        if camera_model not in CAMERA_MODELS:
            raise InputError(f"--calib auto: camera model must be one of {', '.join(CAMERA_MODELS)}, got {camera_model!r}")
        res = TrackSfmResult(n_frames=result.n_frames, prior_focal=result.prior_focal, model_sizes=list(result.model_sizes))
        if result.reconstruction is None or result.camera_params is None:
            return res
        t0 = time.perf_counter()
        rec = pycolmap.Reconstruction(result.reconstruction)  # a copy
        f, cx, cy = (float(v) for v in result.camera_params[:3])
        for cam in rec.cameras.values():
            cam.model = pycolmap.CameraModelId.SIMPLE_RADIAL if camera_model == "SIMPLE_RADIAL" \
                else pycolmap.CameraModelId.SIMPLE_PINHOLE
            cam.params = [f, cx, cy, 0.0] if camera_model == "SIMPLE_RADIAL" else [f, cx, cy]
        opt = pycolmap.BundleAdjustmentOptions()
        opt.refine_focal_length = True
        opt.refine_principal_point = False
        opt.refine_extra_params = camera_model == "SIMPLE_RADIAL"
        opt.print_summary = False
        config = pycolmap.BundleAdjustmentConfig()  # every registered image, the gauge fixed by three points
        for image_id in rec.reg_image_ids():
            config.add_image(image_id)
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
        with colmap_log_level():
            pycolmap.create_default_bundle_adjuster(opt, config, rec).solve()
        rec.update_point_3d_errors()  # the points' stored errors are the pinhole's until recomputed
        res.n_registered = int(rec.num_reg_images())
        res.n_points3D = int(rec.num_points3D())
        res.camera_params = np.asarray(next(iter(rec.cameras.values())).params, np.float64).copy()
        if res.n_points3D:
            res.mean_reprojection_error = float(rec.compute_mean_reprojection_error())
        res.reconstruction = rec
        res.seconds = time.perf_counter() - t0
        return res
