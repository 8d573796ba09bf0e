"""``--calib auto``: estimate the camera of an uncalibrated video with COLMAP self-calibration.

1. **Tracks**: corners are tracked through the clip (KLT, :mod:`stvo_map.calib.klt_tracks`; up to
   :data:`MAX_TRACK_FRAMES` consecutive frames of the input): frame-to-frame tracking finds
   correspondences on low-texture, repetitive scenes where SIFT matching does not (TartanAir P000:
   COLMAP's SIFT registered 9 of 50 frames, the tracks 54 of 60).
2. **Keyframes by image motion**: a frame is kept when the tracks moved far enough since the
   previous keyframe (parallax, :data:`stvo_map.calib.klt_tracks.KEYFRAME_PARALLAX`), up to
   ``2 n_frames`` (:attr:`SelfCalibConfig.n_frames`).
3. **SfM from several focal priors**: COLMAP incremental SfM on the tracks
   (:class:`stvo_map.colmap.track_sfm.TrackSfm`: one workspace, each pair verified once) with a
   ``SIMPLE_PINHOLE`` camera (one focal length; ``SIMPLE_RADIAL`` adds one radial coefficient),
   bundle adjustment refining the focal length from each prior of :data:`PRIOR_FOCAL_FACTORS`
   ``x max(W, H)``, on the first interleaved half of the keyframes (the same motion as all of them,
   for a fraction of the cost); the prior whose model has the most registered images, then the
   lowest reprojection error, is kept (:func:`choose_model`) and maps all keyframes.
4. **Consistency**: the interleaved halves of the keyframes are reconstructed again from the kept
   prior (the first is the sweep's); their focal lengths and the one from all keyframes must agree
   within :data:`MAX_FOCAL_DISAGREEMENT` (largest minus smallest, over their mean).

5. **Camera model** (``camera_model="auto"``, the default; :func:`choose_camera_model`): the best
   pinhole's reconstruction is refitted with ``SIMPLE_RADIAL`` from its focal length (one bundle
   adjustment on the same observations, :meth:`~stvo_map.colmap.track_sfm.TrackSfm.refit`);
   the radial model is kept only when its term is significant: the mean reprojection error drops
   to at most :data:`RADIAL_MAX_ERROR_RATIO` of the pinhole's, the drop passes a chi-square test
   (:data:`RADIAL_SIGNIFICANCE_CHI2`), AND the radial term moves the image corner by at least
   :data:`MIN_CORNER_DISPLACEMENT_PX` pixels (:func:`corner_displacement_px`);
   otherwise the pinhole is kept (on a short clip the focal length and a weak radial coefficient
   trade off against each other). ``pinhole`` / ``radial`` force a model.
6. **EXIF check**: when the images carry a focal length (:mod:`stvo.data.exif`), it is one more
   prior of step 3, and an estimate more than :data:`EXIF_FOCAL_TOLERANCE` away from it is
   reported in :attr:`CalibEstimate.warnings`.

The principal point stays at the image centre, as COLMAP does by default (from a video it is
poorly constrained; real cameras have it within a few % of the centre).

The estimate is checked before it is used:

* registered images: at least :data:`MIN_REGISTERED_FRACTION` of the keyframes and
  :data:`MIN_REGISTERED_IMAGES`; a static or textureless clip fails here;
* focal length inside the field-of-view bounds :data:`FOV_RANGE_DEG` (horizontal);
* radial coefficient ``|k| <=`` :data:`MAX_ABS_K1`;
* mean reprojection error ``<=`` :data:`MAX_REPROJECTION_PX`;
* the focal length moved away from its prior (BA that cannot refine it leaves it at the prior);
* the two halves' focal lengths and the full estimate agree within :data:`MAX_FOCAL_DISAGREEMENT`
  (a focal length the frames do not determine shows up here: on the first 80 frames of KITTI 07,
  forward motion, all keyframes gave 572 px and the halves 454 / 466 px for a true 351 px).

Confidence: ``high`` when every check passes with margin (registered fraction
``>=`` :data:`HIGH_REGISTERED_FRACTION`, reprojection error ``<=`` :data:`HIGH_REPROJECTION_PX`),
``medium`` when they pass with at least :data:`MEDIUM_REGISTERED_FRACTION` registered, ``low``
when they pass with fewer or a half could not be reconstructed (the estimate is used, and
run.json says so), ``untrusted`` when a check fails: then :func:`self_calibrate` raises
:class:`~stvo.errors.InputError` with a line saying what to do.

Example:
    >>> est = self_calibrate(open_input("clip.mp4", intrinsics=[1, 1, 0, 0]))
    >>> est.intrinsics, est.distortion, est.confidence
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stvo.errors import InputError
from stvo_map.export.colmap import COLMAP_PIXEL_OFFSET

# Keyframes given to COLMAP: enough views for a stable focal length, few enough for seconds per
# reconstruction on a CPU (60 keyframes of 320x240: ~10 s).
DEFAULT_CALIB_FRAMES = 30  # per half; two halves (see MAX_FOCAL_DISAGREEMENT)
# Frames tracked (KLT): the first this many of the input, consecutive (the tracker needs small steps;
# 10 s of a 30 fps clip, 30 s of KITTI's 10 Hz; thinning a long video instead would break the tracks).
MAX_TRACK_FRAMES = 300
# Focal priors that SfM starts from, times max(W, H): COLMAP's default 1.2 (a 45 degree field of view
# across the long side) and wider lenses down to 0.35 (110 degrees): bundle adjustment started far
# from the true focal length can stop in another minimum (on TartanAir P000, 90 degrees, priors of
# 0.8 .. 1.2 end at 260 .. 269 px for a true 160 px). The best-fitting model is kept (choose_model).
PRIOR_FOCAL_FACTORS = (0.35, 0.5, 0.8, 1.2)
# Sanity bounds (see the module docstring).
# Registered images: the focal length is fixed by the views' geometry, not their share, so the floor
# is an absolute count plus a small share, and the share sets the confidence.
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
# accuracy the estimate is meant to have (focal length within 5 %). A focal length that the
# frames do not determine (low texture, little parallax) shows up as disagreement.
MAX_FOCAL_DISAGREEMENT = 0.05

# Radial model kept only when significant (choose_camera_model), both conditions:
# - statistically: the radial model is the pinhole plus one parameter (nested), so under "no
#   distortion" the drop of the residual sum of squares, over the noise variance, is chi-square with
#   one degree of freedom (likelihood-ratio test). With N observations, RSS ~ N e^2 (e the mean
#   reprojection error) and the noise variance estimated by the radial fit, the statistic is
#   N (e_pinhole^2 - e_radial^2) / e_radial^2; it must exceed the chi-square(1) 99.9 % quantile,
#   10.83. N is bounded from below by 2 observations per 3D point (each is seen twice at least).
#   (A necessary condition only: track residuals are correlated along a track, so N overstates
#   the evidence; the ratio below is the stronger condition on long clips.)
RADIAL_SIGNIFICANCE_CHI2 = 10.83
# - the radial fit's mean reprojection error is at most this share of the pinhole's. On a short
#   clip the focal length and k1 trade off: a spurious k1 buys a small drop (the synthetic
#   distortion-free room, 24 frames at 256x192: k1 = +0.046, "5.2 px at the corner", for a 1.2 %
#   lower error and a focal length 5 % off), while a real distortion that the pinhole has to absorb
#   into its focal length leaves a larger one (k1 = -0.1, 12 px at the corner: 9.4 % lower error,
#   the pinhole's focal length 21 % off). A 5 % drop lies between the two, 4x the spurious one.
RADIAL_MAX_ERROR_RATIO = 0.95
# - the radial term moves the image corner by at least this many pixels at the working size: below
#   one pixel it is under the VO's resolution (its flow lives on the 1/8 grid, KLT tracks to
#   ~0.1-0.5 px) and undistorting would only resample the frames. The same bound decides whether
#   frames are undistorted before the VO (calibrate_input).
MIN_CORNER_DISPLACEMENT_PX = 1.0
# The EXIF focal length (35 mm equivalent, rounded to whole mm: ~2 % at 26 mm) and the estimate
# may differ by the equivalence convention (long side vs diagonal: 4 %) and by a video's
# stabilisation crop (5-10 %); beyond 15 % one of them is wrong and the user is told.
EXIF_FOCAL_TOLERANCE = 0.15

# --calib-model names of the COLMAP camera models ("auto": choose_camera_model)
CALIB_MODELS = {"auto": "auto", "pinhole": "SIMPLE_PINHOLE", "radial": "SIMPLE_RADIAL"}

ADVICE = ("pass the camera with --intrinsics fx,fy,cx,cy or --calib FILE (e.g. from an OpenCV checkerboard "
          "calibration), or use a clip where the camera moves (translates) through a textured scene")


@dataclass
class SelfCalibConfig:
    """Settings of :func:`self_calibrate`.

    Attributes:
        n_frames: keyframes per half (up to ``2 n_frames`` keyframes are reconstructed).
        camera_model: ``auto`` (pinhole, or radial when significant: :func:`choose_camera_model`),
            ``SIMPLE_PINHOLE`` (one focal length) or ``SIMPLE_RADIAL`` (+ one radial coefficient).
        overlap: each keyframe is matched with its next ``overlap`` keyframes.
        seed: COLMAP's random seed.
        consistency_check: also reconstruct the two interleaved halves of the keyframes and require
            their focal lengths to agree (:data:`MAX_FOCAL_DISAGREEMENT`).
        prior_factors: focal priors, times ``max(W, H)``, that SfM starts from (:data:`PRIOR_FOCAL_FACTORS`).
        max_track_frames: frames tracked (the first ones of the input).
        num_threads: COLMAP threads.
    """

    n_frames: int = DEFAULT_CALIB_FRAMES
    camera_model: str = "auto"
    overlap: int = 10
    seed: int = 0
    consistency_check: bool = True
    prior_factors: tuple = PRIOR_FOCAL_FACTORS
    max_track_frames: int = MAX_TRACK_FRAMES
    num_threads: int = 1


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
        keyframes: the frames reconstructed (numbers in the raw input).
        candidates: per focal prior, its map of the first interleaved half of the keyframes (all of
            them without the consistency check): registered images, refined focal length,
            reprojection error.
        camera_model: the COLMAP model of the estimate (``SIMPLE_PINHOLE`` or ``SIMPLE_RADIAL``).
        model_selection: with ``camera_model="auto"``: both models' fits and the reason for the choice.
        exif_focal_px: the images' EXIF focal length at these frames' size, or ``None``.
        warnings: lines for the user (an EXIF focal length that disagrees).
        exif_agreement: relative difference to the EXIF focal length and its bound, or ``None``.
        prior_focal_px: the focal prior the kept model was mapped from (the candidate that fitted best).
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
    keyframes: list = field(default_factory=list)
    candidates: list = field(default_factory=list)
    camera_model: str = "SIMPLE_PINHOLE"
    model_selection: dict | None = None
    exif_focal_px: float | None = None
    warnings: list = field(default_factory=list)
    exif_agreement: dict | None = None
    prior_focal_px: float | None = None

    @property
    def trusted(self) -> bool:
        return self.confidence != "untrusted"

    def summary(self) -> dict:
        return {"intrinsics": [float(v) for v in self.intrinsics], "distortion": [float(v) for v in self.distortion],
                "image_size": list(self.image_size), "confidence": self.confidence, "checks": self.checks,
                "problems": self.problems, "registered": self.registered, "frames": self.frames,
                "reprojection_error_px": self.reprojection_error_px, "seconds": round(self.seconds, 3),
                "keyframes": self.keyframes, "candidates": self.candidates, "camera_model": self.camera_model,
                "model_selection": self.model_selection, "exif_focal_px": self.exif_focal_px,
                "warnings": self.warnings, "exif_agreement": self.exif_agreement,
                "prior_focal_px": self.prior_focal_px}


def focal_bounds(width: int) -> tuple[float, float]:
    """Focal lengths (px) of the widest and narrowest accepted horizontal field of view."""
    lo, hi = FOV_RANGE_DEG
    return width / 2.0 / math.tan(math.radians(hi) / 2.0), width / 2.0 / math.tan(math.radians(lo) / 2.0)


def _grey(image: np.ndarray) -> np.ndarray:
    import cv2

    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def _focal(params, camera_model: str) -> tuple[np.ndarray, np.ndarray]:
    """``K (4,)`` (OpenCV centres) and ``dist (4,)`` from COLMAP's ``f cx cy [k]``."""
    p = np.asarray(params, np.float64)
    K = np.array([p[0], p[0], p[1] - COLMAP_PIXEL_OFFSET, p[2] - COLMAP_PIXEL_OFFSET])
    dist = np.zeros(4)
    if camera_model == "SIMPLE_RADIAL":
        dist[0] = p[3]
    return K, dist


def choose_model(results: list, focal_range: tuple[float, float] | None = None) -> int:
    """Index of the reconstruction to keep: one with a focal length inside ``focal_range`` (when
    any has: bundle adjustment can also collapse to a focal length no lens has, e.g. 79 px on the
    first 80 frames of KITTI 07 at 608x184, forward motion, true 351 px), then the most registered
    images, then the lowest mean reprojection error (bundle adjustment from a prior far from the
    truth can stop in another minimum, which fits the tracks worse: TartanAir P000, 60 keyframes,
    priors 0.35 / 0.5 max(W, H): 165.7 / 165.5 px at 0.68 / 0.69 px error, priors 0.8 / 1.2:
    259.8 / 261.3 px at 0.85 px, for a true 160 px)."""
    def key(i):
        r = results[i]
        ok = r.camera_params is not None and r.mean_reprojection_error is not None
        inside = ok and (focal_range is None or focal_range[0] <= r.camera_params[0] <= focal_range[1])
        return (ok, inside, r.n_registered, -(r.mean_reprojection_error if ok else np.inf))
    return max(range(len(results)), key=key)


def corner_displacement_px(k1: float, focal: float, size_wh: tuple[int, int]) -> float:
    """Pixels by which the radial term ``x_d = x (1 + k1 r^2)`` (COLMAP's SIMPLE_RADIAL, OpenCV's
    ``k1``; ``r`` on normalised coordinates) moves the image corner farthest from the centre:
    ``|k1| r_n^2 r_px`` with ``r_px`` the centre-to-corner distance and ``r_n = r_px / f``."""
    w, h = size_wh
    r_px = math.hypot((w - 1) / 2.0, (h - 1) / 2.0)
    return abs(float(k1)) * (r_px / float(focal)) ** 2 * r_px


def choose_camera_model(pinhole, radial, size_wh: tuple[int, int]) -> tuple[bool, dict]:
    """Keep the radial fit instead of the pinhole one? ``(keep, record)`` (module docstring, step 5).

    Args:
        pinhole, radial: :class:`~stvo_map.colmap.track_sfm.TrackSfmResult` of the same keyframes.
        size_wh: the frames' ``(W, H)``.
    """
    def fit(r):
        ok = r is not None and r.camera_params is not None and r.mean_reprojection_error is not None
        return {"registered": None if r is None else r.n_registered,
                "focal_px": float(r.camera_params[0]) if ok else None,
                "reprojection_error_px": r.mean_reprojection_error if ok else None}

    rec = {"pinhole": fit(pinhole), "radial": fit(radial), "min_chi2": RADIAL_SIGNIFICANCE_CHI2,
           "max_error_ratio": RADIAL_MAX_ERROR_RATIO,
           "min_corner_displacement_px": MIN_CORNER_DISPLACEMENT_PX}
    if rec["radial"]["focal_px"] is None or rec["pinhole"]["focal_px"] is None:
        rec.update(chosen="pinhole" if rec["pinhole"]["focal_px"] is not None else "radial",
                   reason="the other model built no reconstruction")
        return rec["chosen"] == "radial", rec
    k1 = float(radial.camera_params[3])
    disp = corner_displacement_px(k1, rec["radial"]["focal_px"], size_wh)
    e_p, e_r = rec["pinhole"]["reprojection_error_px"], rec["radial"]["reprojection_error_px"]
    n_obs = 2 * min(pinhole.n_points3D, radial.n_points3D)  # lower bound (see RADIAL_SIGNIFICANCE_CHI2)
    chi2 = n_obs * (e_p**2 - e_r**2) / max(e_r**2, 1e-12)
    rec["radial"].update(k1=k1, corner_displacement_px=disp)
    rec.update(error_ratio=e_r / max(e_p, 1e-12), chi2=chi2, n_observations_min=n_obs)
    keep = (radial.n_registered >= pinhole.n_registered and chi2 >= RADIAL_SIGNIFICANCE_CHI2
            and rec["error_ratio"] <= RADIAL_MAX_ERROR_RATIO and disp >= MIN_CORNER_DISPLACEMENT_PX
            and abs(k1) <= MAX_ABS_K1)
    if keep:
        why = (f"radial: reprojection error {e_r:.3f} px vs the pinhole's {e_p:.3f} px (chi-square {chi2:.0f}), "
               f"the corner moved {disp:.1f} px by k1 = {k1:.3f}")
    elif radial.n_registered < pinhole.n_registered:
        why = f"pinhole: the radial model registered fewer frames ({radial.n_registered} < {pinhole.n_registered})"
    elif abs(k1) > MAX_ABS_K1:
        why = f"pinhole: the radial fit's k1 = {k1:.2f} is beyond {MAX_ABS_K1}"
    else:
        why = (f"pinhole: the radial term is not significant (error ratio {rec['error_ratio']:.3f}, needs <= "
               f"{RADIAL_MAX_ERROR_RATIO}; chi-square {chi2:.1f}, needs >= {RADIAL_SIGNIFICANCE_CHI2}; corner "
               f"displacement {disp:.2f} px, needs >= {MIN_CORNER_DISPLACEMENT_PX} px)")
    rec.update(chosen="radial" if keep else "pinhole", reason=why)
    return keep, rec


def self_calibrate(source, config: SelfCalibConfig | None = None, progress: bool = True,
                   raise_untrusted: bool = True, exif_focal_px: float | None = None) -> CalibEstimate:
    """Estimate the pinhole (+ radial) camera of ``source`` with COLMAP on KLT tracks.

    Args:
        source: a :class:`~stvo.data.FrameSource` opened with any distortion-free placeholder
            camera (its intrinsics are not used: :func:`calibrate_input`).
        config: :class:`SelfCalibConfig`.
        progress: progress on stderr.
        raise_untrusted: raise when the estimate cannot be trusted (else return it with
            ``confidence="untrusted"``).
        exif_focal_px: the images' EXIF focal length at the source's frame size (one more prior,
            and a check), or ``None``.
    Raises:
        InputError: too few frames, or (``raise_untrusted``) an untrusted estimate; the message
            says what failed and what to do.
    """
    import sys

    from stvo_map.calib.klt_tracks import select_keyframes, track_frames
    from stvo_map.colmap.track_sfm import TrackSfm

    cfg = config or SelfCalibConfig()
    n = len(source)
    if n < MIN_REGISTERED_IMAGES:
        raise InputError(f"--calib auto: {n} frames; self-calibration needs at least {MIN_REGISTERED_IMAGES}; {ADVICE}")
    W, H = source.image_size
    centre = ((W - 1) / 2.0, (H - 1) / 2.0)  # the principal point stays at the image centre (module docstring)
    tracked = np.arange(min(n, cfg.max_track_frames))  # contiguous: the tracker needs small steps
    grey, source_index = [], []
    frames = iter(source)  # in order: a video is decoded once, not sought frame by frame
    try:
        for i in tracked:
            fr = next(frames)
            grey.append(_grey(fr.image))
            source_index.append(int(getattr(fr, "source_index", i)))
    finally:
        if hasattr(frames, "close"):
            frames.close()
    tracks = track_frames(grey, progress=progress)
    kf = select_keyframes(tracks, 2 * cfg.n_frames if cfg.consistency_check else cfg.n_frames,
                          min_keyframes=2 * MIN_REGISTERED_IMAGES if cfg.consistency_check else MIN_REGISTERED_IMAGES)
    seconds = 0.0
    auto = cfg.camera_model == "auto"
    model = sweep_model = "SIMPLE_PINHOLE" if auto else cfg.camera_model

    # one COLMAP workspace for every run below: frames written once, each pair verified once
    colmap = TrackSfm(grey, tracks, overlap=cfg.overlap, seed=cfg.seed, num_threads=cfg.num_threads)

    def sfm(keyframes, f0, camera_model):
        r = colmap.run(keyframes, [f0, f0, *centre], camera_model=camera_model)
        if progress:
            f = "-" if r.camera_params is None else f"{r.camera_params[0]:.1f} px"
            k = f", k1 {r.camera_params[3]:.4f}" if camera_model == "SIMPLE_RADIAL" and r.camera_params is not None else ""
            print(f"calib: {camera_model} prior {f0:.0f} px -> {r.n_registered}/{r.n_frames} registered, focal {f}{k}, "
                  f"reprojection {r.mean_reprojection_error or float('nan'):.2f} px ({r.seconds:.0f} s)",
                  file=sys.stderr)
        return r

    priors = [fac * max(W, H) for fac in cfg.prior_factors] + ([float(exif_focal_px)] if exif_focal_px else [])
    # The priors are tried on the first interleaved half of the keyframes: it spans the same motion as
    # all of them, so the start from which bundle adjustment reaches the best-fitting focal length is
    # the same, at a fraction of the cost (mapping grows faster than linearly with the images). The
    # kept prior then maps every keyframe, and its run of that half is the consistency check's first
    # half; the check then also catches a full run that went elsewhere than the halves.
    halves_kf = (kf[0::2], kf[1::2])
    check_halves = cfg.consistency_check and len(kf) >= 2 * MIN_REGISTERED_IMAGES
    results = []
    for f0 in priors:
        results.append(sfm(halves_kf[0] if check_halves else kf, f0, model))
        seconds += results[-1].seconds
    best = results[choose_model(results, focal_bounds(W))]
    swept_half = best if check_halves else None  # (keyframes halves_kf[0], prior, model) of the sweep
    if check_halves:
        best = sfm(kf, best.prior_focal, model)
        seconds += best.seconds
    selection = None
    if auto and best.camera_params is not None:
        # the pinhole's reconstruction refitted with the radial term (TrackSfm.refit: the same observations)
        radial = colmap.refit(best, "SIMPLE_RADIAL")
        seconds += radial.seconds
        if progress:
            k = "-" if radial.camera_params is None else f"{radial.camera_params[0]:.1f} px, k1 {radial.camera_params[3]:.4f}"
            print(f"calib: SIMPLE_RADIAL refit of the pinhole -> focal {k}, reprojection "
                  f"{radial.mean_reprojection_error or float('nan'):.2f} px ({radial.seconds:.0f} s)", file=sys.stderr)
        keep, selection = choose_camera_model(best, radial, (W, H))
        if keep:
            model, best = "SIMPLE_RADIAL", radial
        if progress:
            print(f"calib: camera model {selection['reason']}", file=sys.stderr)
    K, dist = np.array([best.prior_focal, best.prior_focal, *centre]), np.zeros(4)
    checks, problems = {}, []
    frac = best.n_registered / max(best.n_frames, 1)
    enough = frac >= MIN_REGISTERED_FRACTION and best.n_registered >= MIN_REGISTERED_IMAGES
    checks["registered_fraction"] = {"value": frac, "min": MIN_REGISTERED_FRACTION, "ok": bool(enough)}
    if not enough:
        problems.append(f"COLMAP registered only {best.n_registered} of {best.n_frames} frames "
                        "(static camera, too little texture, or too fast motion)")
    if best.camera_params is not None and best.n_registered >= 2:
        K, dist = _focal(best.camera_params, model)
        f = float(K[0])
        lo, hi = focal_bounds(W)
        checks["focal_px"] = {"value": f, "min": lo, "max": hi, "ok": bool(lo <= f <= hi)}
        if not checks["focal_px"]["ok"]:
            problems.append(f"focal length {f:.1f} px is outside {lo:.0f}..{hi:.0f} px "
                            f"(a {FOV_RANGE_DEG[0]:.0f}..{FOV_RANGE_DEG[1]:.0f} degree field of view)")
        # (the radial fit starts from the pinhole's refined focal length: compare with the pinhole's prior)
        prior = results[choose_model(results, focal_bounds(W))].prior_focal
        change = abs(f - prior) / prior
        checks["focal_refined"] = {"value": change, "min": MIN_FOCAL_CHANGE, "ok": bool(change >= MIN_FOCAL_CHANGE)}
        if not checks["focal_refined"]["ok"]:
            problems.append("bundle adjustment did not refine the focal length (it stayed at its prior)")
        if model == "SIMPLE_RADIAL":
            checks["k1"] = {"value": float(dist[0]), "max_abs": MAX_ABS_K1, "ok": bool(abs(dist[0]) <= MAX_ABS_K1)}
            if not checks["k1"]["ok"]:
                problems.append(f"radial distortion k1={dist[0]:.2f} is beyond {MAX_ABS_K1} (a fisheye lens?)")
    else:
        problems.append("COLMAP built no model")
    err = best.mean_reprojection_error
    checks["reprojection_error_px"] = {"value": err, "max": MAX_REPROJECTION_PX,
                                       "ok": bool(err is not None and err <= MAX_REPROJECTION_PX)}
    if err is not None and err > MAX_REPROJECTION_PX:
        problems.append(f"mean reprojection error {err:.2f} px > {MAX_REPROJECTION_PX} px")
    confirmed = False
    if not problems and cfg.consistency_check and len(kf) >= 2 * MIN_REGISTERED_IMAGES:
        # two independent estimates from the interleaved halves of the keyframes, from the kept prior
        # (the sweep already mapped the first half from this prior with this model)
        reuse = swept_half is not None and model == sweep_model and swept_half.prior_focal == best.prior_focal
        halves = [swept_half if reuse else sfm(halves_kf[0], best.prior_focal, model), sfm(halves_kf[1], best.prior_focal, model)]
        seconds += sum(h.seconds for h in halves[0 if not reuse else 1:])
        if all(h.camera_params is not None and h.n_registered >= MIN_REGISTERED_IMAGES for h in halves):
            fh = [float(h.camera_params[0]) for h in halves]
            # the halves must agree with each other and with the estimate from all keyframes
            fs = np.array([float(K[0]), *fh])
            spread = float((fs.max() - fs.min()) / fs.mean())
            checks["focal_agreement"] = {"value": spread, "max": MAX_FOCAL_DISAGREEMENT, "f_halves_px": fh,
                                         "ok": bool(spread <= MAX_FOCAL_DISAGREEMENT)}
            if spread > MAX_FOCAL_DISAGREEMENT:
                problems.append(f"the focal length is not determined by these frames: all of them give "
                                f"{K[0]:.1f} px, two halves of them {fh[0]:.1f} and {fh[1]:.1f} px")
            else:
                confirmed = True
    colmap.close()
    if problems or not all(c["ok"] for c in checks.values()):
        confidence = "untrusted"
    elif confirmed and frac >= HIGH_REGISTERED_FRACTION and err <= HIGH_REPROJECTION_PX:
        confidence = "high"
    elif confirmed and frac >= MEDIUM_REGISTERED_FRACTION:
        confidence = "medium"
    else:
        confidence = "low"
    candidates = [{"prior_focal_px": r.prior_focal, "registered": r.n_registered, "frames": r.n_frames,
                   "focal_px": None if r.camera_params is None else float(r.camera_params[0]),
                   "reprojection_error_px": r.mean_reprojection_error, "seconds": round(r.seconds, 3)}
                  for r in results]
    warnings, exif_agreement = [], None
    if exif_focal_px and best.camera_params is not None:
        rel = abs(float(K[0]) - exif_focal_px) / exif_focal_px
        checks_exif = {"value": rel, "max": EXIF_FOCAL_TOLERANCE, "exif_focal_px": float(exif_focal_px)}
        if rel > EXIF_FOCAL_TOLERANCE:
            warnings.append(f"--calib auto: the estimated focal length {K[0]:.0f} px differs by {100 * rel:.0f} % "
                            f"from the images' EXIF focal length {exif_focal_px:.0f} px (more than "
                            f"{100 * EXIF_FOCAL_TOLERANCE:.0f} %): one of them is wrong; check with --intrinsics")
        exif_agreement = dict(checks_exif, ok=bool(rel <= EXIF_FOCAL_TOLERANCE))
    est = CalibEstimate(intrinsics=K, distortion=dist, image_size=(W, H), confidence=confidence, checks=checks,
                        problems=problems, registered=best.n_registered, frames=best.n_frames,
                        reprojection_error_px=err, seconds=seconds,
                        keyframes=[source_index[int(k)] for k in kf],
                        candidates=candidates, camera_model=model, model_selection=selection,
                        exif_focal_px=None if exif_focal_px is None else float(exif_focal_px), warnings=warnings,
                        exif_agreement=exif_agreement,
                        prior_focal_px=float(results[choose_model(results, focal_bounds(W))].prior_focal))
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
                    config: SelfCalibConfig | None = None, progress: bool = True, source=None) -> dict:
    """Self-calibrate an input (video, image folder or dataset sequence), ignoring any calibration it has.

    The frames are read as ``stvo-map run`` will read them (same stride, end and resize), with a
    placeholder camera; the estimate is mapped back to the native images. ``source``: the input
    already opened that way with any distortion-free camera (its pixels do not depend on it), read
    instead of opening it again; the caller may have it keep the frames it decodes
    (:meth:`~stvo.data.frame.FrameSource.hold_images`) for the VO's reader to take.

    The images' EXIF focal length (image folders, :mod:`stvo.data.exif`) is a prior and a check
    (:func:`self_calibrate`). The radial coefficient is used, and the frames undistorted before the
    VO, only when it moves the image corner by at least :data:`MIN_CORNER_DISPLACEMENT_PX` at the
    calibrated (working) size; otherwise ``calib`` carries zeros and no frame is resampled.

    Returns:
        the estimate's :meth:`CalibEstimate.summary` plus ``native_intrinsics`` (4,),
        ``native_size`` (W, H), ``calib``: ``fx fy cx cy k1 k2 p1 p2`` of the native images
        (the numbers to pass as ``--intrinsics``, or to write as a calibration file) and
        ``undistort``: ``{"applied", "corner_displacement_px", "min_corner_displacement_px"}``.
    Raises:
        InputError: unreadable input, too few frames, or an untrusted estimate.
    """
    from stvo.data import open_input

    # any distortion-free camera opens the input; its pixels do not depend on it (colmap_check's rule)
    placeholder = [1.0, 1.0, 0.0, 0.0]
    if source is not None and source.undistorts:
        raise ValueError("calibrate_input: the source given must be opened without distortion")
    src = source if source is not None else open_input(path, intrinsics=placeholder, stride=stride, end=end,
                                                       resize=resize)
    scale = tuple(float(v) for v in src.resize_scale)  # working size / native size: intrinsics scale by it
    exif = getattr(src, "exif_focal_px", None)
    est = self_calibrate(src, config, progress=progress,
                         exif_focal_px=None if exif is None else exif * 0.5 * (scale[0] + scale[1]))
    K = to_native(est, scale)
    disp = corner_displacement_px(est.distortion[0], est.intrinsics[0], est.image_size)
    undistort = bool(np.any(est.distortion != 0) and disp >= MIN_CORNER_DISPLACEMENT_PX)
    out = est.summary()
    out.update(native_intrinsics=[float(v) for v in K], native_size=list(src.native_size),
               calib=[float(v) for v in K] + [float(v) if undistort else 0.0 for v in est.distortion],
               undistort={"applied": undistort, "corner_displacement_px": disp,
                          "min_corner_displacement_px": MIN_CORNER_DISPLACEMENT_PX})
    return out
