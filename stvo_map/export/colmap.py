"""COLMAP model from keyframes, through pycolmap's Reconstruction API.

Layout written (what COLMAP, nerfstudio's ``colmap`` dataparser and Gaussian-splatting trainers
read)::

    OUT/images/000012.png ...        keyframe images (file name = raw input frame number,
                                     ``KeyframeSet.source_index``, as in ``colmap_sfm.NAME_FORMAT``)
    OUT/sparse/0/cameras.bin images.bin points3D.bin (+ rigs.bin frames.bin, COLMAP >= 3.12)

* cameras: ``PINHOLE`` with ``fx, fy, cx + 0.5, cy + 0.5`` (COLMAP puts the centre of pixel (0, 0)
  at (0.5, 0.5), OpenCV at (0, 0)); one camera per distinct intrinsics;
* images: ``cam_from_world`` = ``T_cw`` of each keyframe;
* points3D with 2D tracks: pixels sampled on a grid in each (host) keyframe, back-projected with
  their depth and projected into the neighbouring keyframes; a neighbour observes the point when
  the nearest pixel there is valid and its depth agrees. The 3D point is the mean of the
  back-projections of all its observations (host and neighbours), its track the observed pixels,
  so the reprojection errors are those of real, pixel-quantised correspondences.

Example:
    >>> rec = write_colmap("run/colmap", kfs, masks=result.masks)
    >>> pycolmap.Reconstruction("run/colmap/sparse/0").summary()
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.utils.atomic import atomic_dir
from stvo.vo.keyframe_set import KeyframeSet
from stvo_map.fusion.tsdf import NEIGHBOR_RADIUS, REL_DEPTH_TOL, keyframe_depths
from stvo.geom.pinhole import backproject, invert_poses, project, transform_points

# Image file names: the frame's number in the raw input (stvo_map.colmap.sfm.NAME_FORMAT is this one).
IMAGE_NAME_FORMAT = "{:06d}.png"
# COLMAP pixel centres are OpenCV's + 0.5 (docs/library_notes.md, pycolmap 4.2.1).
COLMAP_PIXEL_OFFSET = 0.5
# Host pixels are sampled every POINT_STRIDE pixels in u and v (~1200 points per 240x320 keyframe).
POINT_STRIDE = 8
# A 3D point needs at least this many observations (COLMAP's triangulator needs 2 views).
MIN_TRACK_LENGTH = 2


@dataclass
class ColmapExportConfig:
    """Settings of :func:`write_colmap`.

    Attributes:
        point_stride: host-pixel grid step.
        min_track_length: fewest observations of a written point.
        neighbor_radius: keyframes within this index distance are searched for observations.
        rel_depth_tol: relative depth agreement for an observation.
        write_images: also write ``images/*.png``.
        binary: ``.bin`` model files (else ``.txt``).
    """

    point_stride: int = POINT_STRIDE
    min_track_length: int = MIN_TRACK_LENGTH
    neighbor_radius: int = NEIGHBOR_RADIUS
    rel_depth_tol: float = REL_DEPTH_TOL
    write_images: bool = True
    binary: bool = True


def image_names(kfs: KeyframeSet) -> list[str]:
    """File names of the keyframe images: ``{source_index:06d}.png`` (unique per keyframe).

    ``source_index`` is the raw frame number in the input (before ``start`` / ``stride``), so the
    names are those :mod:`stvo_map.colmap.sfm` gives the same frames (``NAME_FORMAT``) and the
    dataset's own frame numbers. Keyframes whose source indices repeat are named by position.
    """
    names = [IMAGE_NAME_FORMAT.format(int(i)) for i in kfs.source_index]
    if len(set(names)) != len(names):
        names = [IMAGE_NAME_FORMAT.format(k) for k in range(len(kfs))]
    return names


def _tracks(
    depths: np.ndarray,
    masks: np.ndarray,
    T_wc: np.ndarray,
    intrinsics: np.ndarray,
    cfg: ColmapExportConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points and their observations.

    Returns:
        xyz (P, 3) world points; obs (M, 4) int64 rows [point, keyframe, u, v] sorted by point;
        host (P, 3) int64 rows [keyframe, u, v] of the pixel each point was sampled at.
    """
    K, H, W = depths.shape
    T_cw = invert_poses(T_wc)
    xyz_all, obs_all, host_all = [], [], []
    n_points = 0
    s = max(int(cfg.point_stride), 1)
    v_grid, u_grid = np.mgrid[s // 2 : H : s, s // 2 : W : s]
    for i in range(K):
        sel = masks[i, v_grid, u_grid]
        u_i, v_i = u_grid[sel], v_grid[sel]
        n = u_i.size
        if n == 0:
            continue
        Xw = transform_points(T_wc[i], backproject(depths[i], intrinsics[i])[v_i, u_i])  # (n, 3)
        sum_X = Xw.copy()
        count = np.ones(n, np.int64)
        obs = [np.stack([np.arange(n), np.full(n, i), u_i, v_i], axis=1)]
        for j in range(max(0, i - cfg.neighbor_radius), min(K, i + cfg.neighbor_radius + 1)):
            if j == i:
                continue
            u, v, z = project(transform_points(T_cw[j], Xw), intrinsics[j])
            ru = np.round(np.nan_to_num(u, nan=-1.0)).astype(np.int64)
            rv = np.round(np.nan_to_num(v, nan=-1.0)).astype(np.int64)
            ok = (z > 0) & (ru >= 0) & (rv >= 0) & (ru < W) & (rv < H)
            ru, rv = np.clip(ru, 0, W - 1), np.clip(rv, 0, H - 1)
            dj = depths[j, rv, ru]
            ok &= masks[j, rv, ru] & (np.abs(z - dj) < cfg.rel_depth_tol * np.abs(z))
            if not ok.any():
                continue
            # the observed pixel of j back-projected with j's depth: a second measurement of the point
            fx, fy, cx, cy = intrinsics[j]
            Xj = np.stack([(ru - cx) * dj / fx, (rv - cy) * dj / fy, dj], axis=1)
            sum_X[ok] += transform_points(T_wc[j], Xj)[ok]
            count[ok] += 1
            idx = np.flatnonzero(ok)
            obs.append(np.stack([idx, np.full(idx.size, j), ru[idx], rv[idx]], axis=1))
        keep = count >= cfg.min_track_length
        if not keep.any():
            continue
        new_id = -np.ones(n, np.int64)
        new_id[keep] = n_points + np.arange(int(keep.sum()))
        o = np.concatenate(obs)
        o = o[keep[o[:, 0]]]
        o[:, 0] = new_id[o[:, 0]]
        obs_all.append(o)
        xyz_all.append(sum_X[keep] / count[keep, None])
        host_all.append(np.stack([np.full(int(keep.sum()), i), u_i[keep], v_i[keep]], axis=1))
        n_points += int(keep.sum())
    if not xyz_all:
        return np.zeros((0, 3)), np.zeros((0, 4), np.int64), np.zeros((0, 3), np.int64)
    obs = np.concatenate(obs_all).astype(np.int64)
    obs = obs[np.argsort(obs[:, 0], kind="stable")]
    return np.concatenate(xyz_all), obs, np.concatenate(host_all).astype(np.int64)


def build_reconstruction(kfs: KeyframeSet, masks: np.ndarray | None = None, config: ColmapExportConfig | None = None):
    """A ``pycolmap.Reconstruction`` of the keyframes (cameras, posed images, points with tracks).

    Args:
        kfs: keyframe set.
        masks: (K, H, W) bool pixels allowed as observations (e.g. ``FusionResult.masks``);
            None: every pixel with a valid depth.
        config: :class:`ColmapExportConfig`.

    Returns:
        ``(reconstruction, names)``: the pycolmap object and the image names in keyframe order.

    Raises:
        InputError: empty keyframe set, or no point is observed in two keyframes.
    """
    import pycolmap

    cfg = config or ColmapExportConfig()
    if len(kfs) == 0:
        raise InputError("COLMAP export: the keyframe set is empty")
    depths, valid = keyframe_depths(kfs)
    if masks is not None:
        if masks.shape != valid.shape:
            raise InputError(f"COLMAP export: masks have shape {masks.shape}, expected {valid.shape}")
        valid = valid & masks
    H, W = kfs.image_size
    names = image_names(kfs)

    rec = pycolmap.Reconstruction()
    cam_ids: dict[tuple, int] = {}
    image_cam = []
    for k in range(len(kfs)):
        key = tuple(np.round(kfs.intrinsics[k], 9))
        if key not in cam_ids:
            fx, fy, cx, cy = kfs.intrinsics[k]
            cid = len(cam_ids) + 1
            cam = pycolmap.Camera(
                model="PINHOLE",
                width=W,
                height=H,
                params=[fx, fy, cx + COLMAP_PIXEL_OFFSET, cy + COLMAP_PIXEL_OFFSET],
                camera_id=cid,
            )
            rec.add_camera_with_trivial_rig(cam)
            cam_ids[key] = cid
        image_cam.append(cam_ids[key])

    xyz, obs, host = _tracks(depths, valid, kfs.T_wc, kfs.intrinsics, cfg)  # (P, 3), (M, 4), (P, 3)
    if len(xyz) == 0:
        raise InputError(
            "COLMAP export: no point is observed in two keyframes (the keyframes do not overlap, "
            "or their depths disagree)"
        )
    # every observation is its own 2D point: its index in its image = rank among that image's rows
    n_img = len(kfs)
    order = np.argsort(obs[:, 1], kind="stable")
    point2d_idx = np.empty(len(obs), np.int64)
    counts = np.bincount(obs[:, 1], minlength=n_img)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    point2d_idx[order] = np.arange(len(obs)) - np.repeat(starts, counts)

    T_cw = invert_poses(kfs.T_wc)
    for k in range(n_img):
        rows = order[starts[k] : starts[k] + counts[k]]  # observations in image k, in 2D-point order
        kp = obs[rows][:, 2:4].astype(np.float64) + COLMAP_PIXEL_OFFSET
        im = pycolmap.Image(name=names[k], keypoints=kp.reshape(-1, 2), camera_id=image_cam[k], image_id=k + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(np.ascontiguousarray(T_cw[k][:3, :4])))

    rgb = kfs.images[..., ::-1]
    colors = rgb[host[:, 0], host[:, 2], host[:, 1]]
    bounds = np.searchsorted(obs[:, 0], np.arange(len(xyz) + 1))
    for p in range(len(xyz)):
        rows = slice(bounds[p], bounds[p + 1])
        track = pycolmap.Track(
            [pycolmap.TrackElement(int(kf) + 1, int(ix)) for kf, ix in zip(obs[rows, 1], point2d_idx[rows])]
        )
        rec.add_point3D(xyz[p], track, colors[p])
    rec.update_point_3d_errors()
    return rec, names


def write_colmap(
    out_dir: str | os.PathLike, kfs: KeyframeSet, masks: np.ndarray | None = None, config: ColmapExportConfig | None = None
):
    """Write ``out_dir/sparse/0`` (and ``out_dir/images``) atomically.

    Returns:
        the ``pycolmap.Reconstruction`` written.
    """
    import cv2

    cfg = config or ColmapExportConfig()
    rec, names = build_reconstruction(kfs, masks, cfg)
    with atomic_dir(out_dir) as tmp:
        model = tmp / "sparse" / "0"
        model.mkdir(parents=True)
        if cfg.binary:
            rec.write(str(model))
        else:
            rec.write_text(str(model))
        if cfg.write_images:
            (tmp / "images").mkdir()
            for name, img in zip(names, kfs.images):
                if not cv2.imwrite(str(tmp / "images" / name), img):
                    raise InputError(f"COLMAP export: cannot write image {name}")
    return rec


def read_colmap_poses(model_dir: str | os.PathLike) -> dict[str, np.ndarray]:
    """Camera-to-world poses ``{image name: T_wc (4, 4)}`` of a COLMAP model folder.

    Useful for a metric scale or a cross-check (:func:`stvo_map.fusion.tsdf.scale_from_trajectory`).
    """
    import pycolmap

    if not Path(model_dir).is_dir():
        raise InputError(f"COLMAP model folder not found: {model_dir}")
    rec = pycolmap.Reconstruction(str(model_dir))
    out = {}
    for im in rec.images.values():
        if not im.has_pose:
            continue
        T_cw = np.eye(4)
        T_cw[:3, :4] = im.cam_from_world().matrix()
        out[im.name] = invert_poses(T_cw)
    return out
