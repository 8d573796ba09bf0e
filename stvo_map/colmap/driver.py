"""The one pycolmap driver of stvo_map: what the SfM on frames (:mod:`.sfm`: ``colmap-check``, the
benchmarks, the capture comparison) and the SfM on feature tracks (:mod:`.track_sfm`:
self-calibration) share, on pycolmap's own option objects.

* :func:`camera_params` / :func:`reader_options`: COLMAP's parameters of a pinhole camera given as
  ``fx fy cx cy`` with OpenCV pixel centres (COLMAP puts the centre of pixel (0, 0) at (0.5, 0.5)),
  for ``PINHOLE``, ``SIMPLE_PINHOLE`` (one focal length: the mean) and ``SIMPLE_RADIAL`` (``k = 0``);
* :func:`incremental_options`: ``pycolmap.IncrementalPipelineOptions`` for a fixed camera or one whose
  focal length (and extra parameters) bundle adjustment refines; the principal point is never
  refined (COLMAP's default: ill-conditioned from a video);
* :func:`map_incremental`: ``pycolmap.incremental_mapping``, the reconstructions largest first
  (COLMAP's first model can be a 2-image fragment);
* :func:`model_camera`: the camera parameters of a reconstruction;
* :func:`colmap_log_level`: glog's level while COLMAP runs.

Callers set whatever else they need on the returned pycolmap objects.
"""
from __future__ import annotations

import contextlib
from typing import Iterator

import numpy as np

from stvo.errors import InputError
from stvo_map.export.colmap import COLMAP_PIXEL_OFFSET

# glog level while COLMAP runs: 3 = fatal only (docs/library_notes.md: 2 = errors; 3 also hides COLMAP's
# "Failed to create any sparse model", which the result reports itself).
COLMAP_LOG_LEVEL = 3
# Fewest registered images that make a trajectory comparable: 3 non-collinear positions fix a Sim(3)
# (same rule as stvo.eval.ate.MIN_MATCHED).
MIN_REGISTERED = 3
# Keep COLMAP models from this size on (COLMAP's default is 10, which would drop every model of a
# short sequence; the largest model is taken anyway).
MIN_MODEL_SIZE = MIN_REGISTERED
CAMERA_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL")


@contextlib.contextmanager
def colmap_log_level(level: int = COLMAP_LOG_LEVEL) -> Iterator[None]:
    """glog's minimum level ``level`` inside the block (COLMAP's console output)."""
    import pycolmap

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def camera_params(camera_model: str, intrinsics) -> list[float]:
    """COLMAP's parameters of ``camera_model`` for ``intrinsics = (fx, fy, cx, cy)`` (OpenCV pixel
    centres): ``PINHOLE`` ``fx fy cx cy``, ``SIMPLE_PINHOLE`` ``f cx cy``, ``SIMPLE_RADIAL``
    ``f cx cy k`` with ``f = (fx + fy) / 2``, ``k = 0`` and the centres at ``+0.5``."""
    fx, fy, cx, cy = (float(v) for v in np.asarray(intrinsics, np.float64).reshape(-1)[:4])
    centre = [cx + COLMAP_PIXEL_OFFSET, cy + COLMAP_PIXEL_OFFSET]
    if camera_model == "PINHOLE":
        return [fx, fy, *centre]
    if camera_model == "SIMPLE_PINHOLE":
        return [0.5 * (fx + fy), *centre]
    if camera_model == "SIMPLE_RADIAL":
        return [0.5 * (fx + fy), *centre, 0.0]
    raise InputError(f"colmap: camera model must be one of {', '.join(CAMERA_MODELS)}, got {camera_model!r}")


def reader_options(camera_model: str, intrinsics=None):
    """``pycolmap.ImageReaderOptions`` of one camera ``camera_model`` with the parameters of
    ``intrinsics`` (:func:`camera_params`; None: no parameters, COLMAP guesses them and takes the
    camera as uncalibrated)."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    if intrinsics is not None:
        reader.camera_params = ",".join(repr(v) for v in camera_params(camera_model, intrinsics))
    return reader


def incremental_options(refine_focal_length: bool, refine_extra_params: bool, num_threads: int, seed: int,
                        min_model_size: int = MIN_MODEL_SIZE):
    """``pycolmap.IncrementalPipelineOptions``: bundle adjustment and the absolute-pose steps refine
    the focal length / the extra parameters as asked (the principal point never), models from
    ``min_model_size`` images kept, ``num_threads`` threads (-1: all), random seed ``seed``."""
    import pycolmap

    opt = pycolmap.IncrementalPipelineOptions()
    opt.ba_refine_focal_length = refine_focal_length
    opt.ba_refine_principal_point = False  # COLMAP's default: ill-conditioned from a video
    opt.ba_refine_extra_params = refine_extra_params
    opt.mapper.abs_pose_refine_focal_length = refine_focal_length
    opt.mapper.abs_pose_refine_extra_params = refine_extra_params
    opt.min_model_size = min_model_size
    opt.num_threads = num_threads
    opt.random_seed = seed
    return opt


def map_incremental(database, image_dir, sparse_dir, options, next_image_callback=None) -> list:
    """``pycolmap.incremental_mapping`` with ``options``; the reconstructions, largest first."""
    import pycolmap

    kwargs = {} if next_image_callback is None else {"next_image_callback": next_image_callback}
    recs = pycolmap.incremental_mapping(database, image_dir, sparse_dir, options=options, **kwargs)
    return largest_first(recs)


def largest_first(recs) -> list:
    """Reconstructions (a list or pycolmap's dict) sorted by registered images, largest first."""
    recs = list(recs.values()) if isinstance(recs, dict) else list(recs)
    recs.sort(key=lambda r: r.num_reg_images(), reverse=True)
    return recs


def model_camera(rec) -> np.ndarray | None:
    """The parameters of ``rec``'s (first) camera, in COLMAP's order and pixel convention; None
    without a reconstruction or camera."""
    if rec is None or not len(rec.cameras):
        return None
    return np.asarray(next(iter(rec.cameras.values())).params, np.float64).copy()
