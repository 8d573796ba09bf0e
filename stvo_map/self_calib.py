"""``--calib auto``: estimate the camera of an uncalibrated video with COLMAP self-calibration.

Up to ``2 n_frames`` frames evenly spaced over the input (:attr:`SelfCalibConfig.n_frames`) are
split into two interleaved halves, and each half goes through COLMAP incremental SfM
(:func:`stvo_map.colmap_sfm.run_sfm`) with a pinhole camera (``SIMPLE_PINHOLE``: one focal length
and the principal point; ``SIMPLE_RADIAL`` adds one radial coefficient) starting from COLMAP's own
prior (focal ``1.2 max(W, H)``, principal point at the image centre); bundle adjustment refines
the focal length (and the radial coefficient). The two independent estimates must agree within
:data:`MAX_FOCAL_DISAGREEMENT`; the result is their mean. The principal point stays at the image
centre, as COLMAP does by default (from a video it is poorly constrained; real cameras have it
within a few % of the centre). The pinhole is the default: on a short clip the focal length and a
radial coefficient trade off against each other (measured on a synthetic 16-frame clip with
f = 180 px: SIMPLE_PINHOLE 182.6 px in two runs, SIMPLE_RADIAL 175 to 199 px from run to run of
COLMAP's multi-threaded mapper).

The estimate is checked before it is used:

* registered images: at least :data:`MIN_REGISTERED_FRACTION` of the subset and
  :data:`MIN_REGISTERED_IMAGES`; a static or textureless clip fails here;
* focal length inside the field-of-view bounds :data:`FOV_RANGE_DEG` (horizontal);
* radial coefficient ``|k| <=`` :data:`MAX_ABS_K1`;
* mean reprojection error ``<=`` :data:`MAX_REPROJECTION_PX`;
* the focal length moved away from the prior (BA that cannot refine it leaves it at the prior);
* the two halves' focal lengths agree within :data:`MAX_FOCAL_DISAGREEMENT` (a focal length the
  frames do not determine - low texture, little parallax - shows up here: on TartanAir P000,
  subsets of 40 and 60 frames gave 180 and 191 px for a true 160 px).

Confidence: ``high`` when every check passes with margin (registered fraction
``>=`` :data:`HIGH_REGISTERED_FRACTION`, reprojection error ``<=`` :data:`HIGH_REPROJECTION_PX`),
``medium`` when they pass with at least :data:`MEDIUM_REGISTERED_FRACTION` registered, ``low``
when they pass with fewer or the second half could not be reconstructed (the estimate is used, and
run.json says so), ``untrusted`` when a check fails: then :func:`self_calibrate` raises
:class:`~stvo.errors.InputError` with a line saying what to do.

Example:
    >>> est = self_calibrate(open_input("clip.mp4", intrinsics=guess_intrinsics((W, H))))
    >>> est.intrinsics, est.distortion, est.confidence
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stvo.errors import InputError
from stvo_map.colmap_export import COLMAP_PIXEL_OFFSET

# Frames given to COLMAP: enough views for a stable focal length, few enough for seconds on a CPU
# (LIBRARY_NOTES: 60 frames of 320x240 in ~16 s).
DEFAULT_CALIB_FRAMES = 30  # per estimate; two estimates (see MAX_FOCAL_DISAGREEMENT)
# Sanity bounds (see the module docstring).
# Registered images: the focal length is fixed by the views' geometry, not their share; on a
# low-texture sequence (TartanAir P000) COLMAP registered 7 of 40 frames and still got the focal
# length within 1% (SIMPLE_RADIAL, SIFT peak threshold 0.002: 159.4 px for 160), so the floor is an
# absolute count plus a small share, and the share sets the confidence.
MIN_REGISTERED_FRACTION = 0.15
MIN_REGISTERED_IMAGES = 6
MEDIUM_REGISTERED_FRACTION = 0.5
HIGH_REGISTERED_FRACTION = 0.8
FOV_RANGE_DEG = (20.0, 130.0)  # narrow telephoto .. wide action camera (fisheyes need another model)
MAX_ABS_K1 = 0.5  # SIMPLE_RADIAL k on normalised coordinates; beyond it the model is the wrong one
MAX_REPROJECTION_PX = 2.0  # COLMAP models of sharp images reproject to ~0.5-1 px
HIGH_REPROJECTION_PX = 1.0
MIN_FOCAL_CHANGE = 1e-3  # relative: a focal length still at its prior was not estimated
# Two independent estimates (interleaved halves of the frames) must agree this well (relative): the
# accuracy the estimate is meant to have (issue 15: focal length within 5%). A focal length that the
# frames do not determine (low texture, little parallax) shows up as disagreement.
MAX_FOCAL_DISAGREEMENT = 0.05

ADVICE = ("pass the camera with --intrinsics fx,fy,cx,cy or --calib FILE (e.g. from an OpenCV checkerboard "
          "calibration), or use a clip where the camera moves (translates) through a textured scene")


@dataclass
class SelfCalibConfig:
    """Settings of :func:`self_calibrate`.

    Attributes:
        n_frames: frames of the subset given to COLMAP (evenly spaced over the input).
        camera_model: ``SIMPLE_PINHOLE`` (one focal length) or ``SIMPLE_RADIAL`` (+ one radial coefficient).
        overlap: COLMAP sequential matching neighbours.
        seed: COLMAP's random seed.
        consistency_check: estimate twice, on two interleaved halves of ``2 n_frames`` candidate
            frames, and require the focal lengths to agree (the result is their mean).
    """

    n_frames: int = DEFAULT_CALIB_FRAMES
    camera_model: str = "SIMPLE_PINHOLE"
    overlap: int = 10
    seed: int = 0
    consistency_check: bool = True


@dataclass
class CalibEstimate:
    """A self-calibrated camera, for the frames it was estimated on (their resolution).

    Attributes:
        intrinsics: (4,) ``fx fy cx cy`` (OpenCV pixel centres).
        distortion: (4,) OpenCV ``k1 k2 p1 p2`` (``k1`` from SIMPLE_RADIAL, others 0; all 0 for the pinhole).
        image_size: (W, H) of those frames.
        confidence: ``high``, ``medium``, ``low`` or ``untrusted``.
        checks: each check's value, bound and outcome.
        problems: the failed checks, in words.
        registered, frames: images registered / given.
        reprojection_error_px: mean reprojection error of the model.
        seconds: COLMAP wall time.
    """

    intrinsics: np.ndarray
    distortion: np.ndarray
    image_size: tuple[int, int]
    confidence: str
    checks: dict = field(default_factory=dict)
    problems: list = field(default_factory=list)
    registered: int = 0
    frames: int = 0
    reprojection_error_px: float | None = None
    seconds: float = 0.0

    @property
    def trusted(self) -> bool:
        return self.confidence != "untrusted"

    def summary(self) -> dict:
        return {"intrinsics": [float(v) for v in self.intrinsics], "distortion": [float(v) for v in self.distortion],
                "image_size": list(self.image_size), "confidence": self.confidence, "checks": self.checks,
                "problems": self.problems, "registered": self.registered, "frames": self.frames,
                "reprojection_error_px": self.reprojection_error_px, "seconds": round(self.seconds, 3)}


def focal_bounds(width: int) -> tuple[float, float]:
    """Focal lengths (px) of the widest and narrowest accepted horizontal field of view."""
    lo, hi = FOV_RANGE_DEG
    return width / 2.0 / math.tan(math.radians(hi) / 2.0), width / 2.0 / math.tan(math.radians(lo) / 2.0)


def subset_indices(n: int, k: int) -> np.ndarray:
    """``min(n, k)`` frame indices evenly spaced over ``0 .. n-1`` (first and last included)."""
    return np.unique(np.round(np.linspace(0, n - 1, min(n, k))).astype(np.int64))


def self_calibrate(source, config: SelfCalibConfig | None = None, progress: bool = True,
                   raise_untrusted: bool = True) -> CalibEstimate:
    """Estimate the pinhole (+ radial) camera of ``source`` with COLMAP.

    Args:
        source: a :class:`~stvo.data.FrameSource` opened with any distortion-free placeholder
            camera (its intrinsics only seed COLMAP: :func:`stvo.data.calib.guess_intrinsics`).
        config: :class:`SelfCalibConfig`.
        progress: COLMAP progress on stderr.
        raise_untrusted: raise when the estimate cannot be trusted (else return it with
            ``confidence="untrusted"``).
    Raises:
        InputError: too few frames, or (``raise_untrusted``) an untrusted estimate; the message
            says what failed and what to do.
    """
    from stvo.data.calib import guess_intrinsics
    from stvo_map.colmap_sfm import ColmapSfmConfig, run_sfm

    cfg = config or SelfCalibConfig()
    n = len(source)
    if n < MIN_REGISTERED_IMAGES:
        raise InputError(f"--calib auto: {n} frames; self-calibration needs at least {MIN_REGISTERED_IMAGES}; {ADVICE}")
    W, H = source.image_size
    prior = guess_intrinsics((W, H))  # COLMAP's prior: f = 1.2 max(W, H), centred principal point
    cand = subset_indices(n, 2 * cfg.n_frames)
    halves = (cand[0::2], cand[1::2]) if cfg.consistency_check and len(cand) >= 2 * MIN_REGISTERED_IMAGES else (cand,)

    def estimate(idx):
        frames = []
        for i in idx:
            fr = source[int(i)]
            fr.intrinsics = prior  # COLMAP starts from its prior whatever placeholder opened the source
            frames.append(fr)
        sfm = run_sfm(frames, ColmapSfmConfig(overlap=cfg.overlap, seed=cfg.seed, camera_model=cfg.camera_model,
                                              refine_intrinsics=True), progress=progress)
        K, dist = prior.copy(), np.zeros(4)
        if sfm.camera_params is not None and sfm.n_registered >= 2:
            p = sfm.camera_params
            if cfg.camera_model in ("SIMPLE_RADIAL", "SIMPLE_PINHOLE"):  # f cx cy [k]
                K = np.array([p[0], p[0], p[1] - COLMAP_PIXEL_OFFSET, p[2] - COLMAP_PIXEL_OFFSET])
                if cfg.camera_model == "SIMPLE_RADIAL":
                    dist[0] = p[3]
            else:  # PINHOLE: fx fy cx cy
                K = np.array([p[0], p[1], p[2] - COLMAP_PIXEL_OFFSET, p[3] - COLMAP_PIXEL_OFFSET])
        return sfm, K, dist

    sfm, K, dist = estimate(halves[0])
    seconds = float(sum(sfm.seconds.values()))
    checks, problems = {}, []
    frac = sfm.n_registered / max(sfm.n_frames, 1)
    enough = frac >= MIN_REGISTERED_FRACTION and sfm.n_registered >= MIN_REGISTERED_IMAGES
    checks["registered_fraction"] = {"value": frac, "min": MIN_REGISTERED_FRACTION, "ok": bool(enough)}
    if not checks["registered_fraction"]["ok"]:
        problems.append(f"COLMAP registered only {sfm.n_registered} of {sfm.n_frames} frames "
                        "(static camera, too little texture, or too fast motion)")
    f = 0.5 * (K[0] + K[1])
    if sfm.camera_params is not None and sfm.n_registered >= 2:
        lo, hi = focal_bounds(W)
        checks["focal_px"] = {"value": f, "min": lo, "max": hi, "ok": bool(lo <= f <= hi)}
        if not checks["focal_px"]["ok"]:
            problems.append(f"focal length {f:.1f} px is outside {lo:.0f}..{hi:.0f} px "
                            f"(a {FOV_RANGE_DEG[0]:.0f}..{FOV_RANGE_DEG[1]:.0f} degree field of view)")
        change = abs(f - prior[0]) / prior[0]
        checks["focal_refined"] = {"value": change, "min": MIN_FOCAL_CHANGE, "ok": bool(change >= MIN_FOCAL_CHANGE)}
        if not checks["focal_refined"]["ok"]:
            problems.append("bundle adjustment did not refine the focal length (it stayed at COLMAP's prior)")
        if cfg.camera_model == "SIMPLE_RADIAL":
            checks["k1"] = {"value": float(dist[0]), "max_abs": MAX_ABS_K1, "ok": bool(abs(dist[0]) <= MAX_ABS_K1)}
            if not checks["k1"]["ok"]:
                problems.append(f"radial distortion k1={dist[0]:.2f} is beyond {MAX_ABS_K1} (a fisheye lens?)")
    else:
        problems.append("COLMAP built no model")
    err = sfm.mean_reprojection_error
    checks["reprojection_error_px"] = {"value": err, "max": MAX_REPROJECTION_PX,
                                       "ok": bool(err is not None and err <= MAX_REPROJECTION_PX)}
    if err is not None and err > MAX_REPROJECTION_PX:
        problems.append(f"mean reprojection error {err:.2f} px > {MAX_REPROJECTION_PX} px")
    confirmed = False
    if not problems and len(halves) == 2:
        # the same estimate from the other, interleaved half of the frames: agreement = confidence
        sfm2, K2, dist2 = estimate(halves[1])
        seconds += float(sum(sfm2.seconds.values()))
        f2 = 0.5 * (K2[0] + K2[1])
        if sfm2.n_registered >= MIN_REGISTERED_IMAGES and sfm2.camera_params is not None:
            spread = abs(f - f2) / (0.5 * (f + f2))
            checks["focal_agreement"] = {"value": spread, "max": MAX_FOCAL_DISAGREEMENT, "f_other_px": f2,
                                         "ok": bool(spread <= MAX_FOCAL_DISAGREEMENT)}
            if spread > MAX_FOCAL_DISAGREEMENT:
                problems.append(f"the focal length is not determined by these frames: two halves of them give "
                                f"{f:.1f} and {f2:.1f} px")
            else:
                confirmed = True
                K, dist = 0.5 * (K + K2), 0.5 * (dist + dist2)
                sfm_frac2 = sfm2.n_registered / max(sfm2.n_frames, 1)
                frac = min(frac, sfm_frac2)
                err = max(err, sfm2.mean_reprojection_error or err)
    if problems or not all(c["ok"] for c in checks.values()):
        confidence = "untrusted"
    elif confirmed and frac >= HIGH_REGISTERED_FRACTION and err <= HIGH_REPROJECTION_PX:
        confidence = "high"
    elif confirmed and frac >= MEDIUM_REGISTERED_FRACTION:
        confidence = "medium"
    else:
        confidence = "low"
    est = CalibEstimate(intrinsics=K, distortion=dist, image_size=(W, H), confidence=confidence, checks=checks,
                        problems=problems, registered=sfm.n_registered, frames=sfm.n_frames,
                        reprojection_error_px=err, seconds=seconds)
    if raise_untrusted and not est.trusted:
        raise InputError(f"--calib auto: the estimated camera cannot be trusted ({'; '.join(problems)}); {ADVICE}")
    return est


def to_native(est: CalibEstimate, scale: tuple[float, float]) -> np.ndarray:
    """Intrinsics of the native images from the estimate on frames resized by ``scale = (sx, sy)``.

    Inverse of cv2.resize's exact mapping ``f -> s f``, ``c -> s (c + 0.5) - 0.5``
    (:func:`stvo.geom.projective.scale_intrinsics`). The radial coefficient is on normalised
    coordinates and does not change.
    """
    sx, sy = scale
    fx, fy, cx, cy = est.intrinsics
    return np.array([fx / sx, fy / sy, (cx + 0.5) / sx - 0.5, (cy + 0.5) / sy - 0.5])


def calibrate_input(path, *, stride: int = 1, end: int | None = None, resize=None,
                    config: SelfCalibConfig | None = None, progress: bool = True) -> dict:
    """Self-calibrate an input (video, image folder or dataset sequence), ignoring any calibration it has.

    The frames are read as ``stvo-map run`` will read them (same stride, end and resize), with a
    placeholder camera; the estimate is mapped back to the native images.

    Returns:
        the estimate's :meth:`CalibEstimate.summary` plus ``native_intrinsics`` (4,),
        ``native_size`` (W, H) and ``calib``: ``fx fy cx cy k1 k2 p1 p2`` of the native images
        (the numbers to pass as ``--intrinsics``, or to write as a calibration file).
    Raises:
        InputError: unreadable input, too few frames, or an untrusted estimate.
    """
    from stvo.data import open_input

    # any distortion-free camera opens the input; its pixels do not depend on it (colmap_check's rule)
    placeholder = [1.0, 1.0, 0.0, 0.0]
    src = open_input(path, intrinsics=placeholder, stride=stride, end=end, resize=resize)
    est = self_calibrate(src, config, progress=progress)
    # resize scale of the reader, exact: the placeholder's fx = 1 became sx (fy: sy)
    scale = (float(src.intrinsics[0]), float(src.intrinsics[1]))
    K = to_native(est, scale)
    out = est.summary()
    out.update(native_intrinsics=[float(v) for v in K], native_size=list(src.native_size),
               calib=[float(v) for v in K] + [float(v) for v in est.distortion])
    return out
