"""Keyframes -> filtered coloured point cloud and TSDF mesh.

Steps (:func:`fuse_keyframes`):

1. depth = 1 / inverse depth, keeping pixels with positive inverse depth and confidence above
   ``min_confidence``, nearer than ``depth_max``;
2. multi-view consistency filter (:func:`consistency_filter`), in the spirit of DROID-SLAM's
   visualiser filter (``droid_kernels.cu::depth_filter``): every pixel of keyframe ``i`` is projected
   into its neighbouring keyframes ``j`` (index distance <= ``neighbor_radius``); it agrees with
   ``j`` when the projected depth matches the depth of ``j`` at one of the 4 pixels around the
   projection (DROID's rule) or the bilinearly interpolated inverse depth there (exact on planes,
   also at grazing angles); it survives when at least ``min_consistent`` neighbours agree. DROID
   compares depths with an absolute threshold; here the tolerance is relative to the depth, so
   that it does not depend on the arbitrary monocular scale;
3. a coloured point cloud of the surviving pixels (world frame);
4. TSDF fusion of the surviving depths with Open3D's tensor ``VoxelBlockGrid`` (the legacy
   ``ScalableTSDFVolume`` returns empty meshes in Open3D 0.20), mesh extraction by marching cubes,
   and removal of small connected components.

The voxel size and truncation follow the scene's depth statistics unless given (monocular depth
has an arbitrary scale): ``voxel = median depth * VOXEL_PER_MEDIAN_DEPTH``,
``truncation = trunc_voxels * voxel``, widened per keyframe where its surfaces are seen at grazing
angles (:func:`grazing_truncation`: the road ahead of a car).

Conventions (see ``docs/library_notes.md``): Open3D's integrate takes the
world-to-camera extrinsic ``T_cw``, and VoxelBlockGrid projects with a half-pixel truncation, so it
is given ``cx + 0.5, cy + 0.5`` for OpenCV pixel centres.

Example:
    >>> kfs = KeyframeSet.load("run/keyframes.npz")
    >>> result = fuse_keyframes(kfs, FusionConfig())
    >>> result.mesh.vertices.shape, len(result.points)
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from tqdm import tqdm

from stvo.errors import InputError
from stvo.utils.interrupt import check_stop
from stvo.eval.align import scale_poses, umeyama
from stvo.geom.mesh_types import Mesh, Points
from stvo.geom.pinhole import backproject, camera_matrix, invert_poses, project, transform_points
from stvo.vo.keyframe_set import KeyframeSet

# Voxel edge = median scene depth * this: at 320x240 (fx ~ 160-250) about 2.5-4 pixel footprints at
# the median depth, a scale the VO's depth (upsampled from 1/8 resolution) resolves. Measured with
# GT depth: synthetic room (3 m median, 4.7 cm voxels at 160x120) mean error 3 mm, F-score 0.98;
# TartanAir P000 (0.67 m median, 1 cm voxels) F-score 0.98. 1/128 quadrupled the mesh size and time.
VOXEL_PER_MEDIAN_DEPTH = 1.0 / 64.0
# Pixels farther than this percentile of the valid depths are dropped when depth_max is not given:
# a few far pixels (sky, windows) would otherwise allocate blocks along long rays.
DEPTH_MAX_PERCENTILE = 98.0
# TSDF truncation in voxels (Open3D's default trunc_voxel_multiplier is 8; 4 keeps thin structures).
TRUNC_VOXELS = 4.0
# Open3D's VoxelBlockGrid block: 16^3 voxels (its default block_resolution).
BLOCK_RESOLUTION = 16
# Hash-map capacity: Open3D grows it when full (measured here), but every block holds 16^3 voxels x
# 5 float32 (tsdf, weight, rgb) = 80 KiB allocated up front (20000 blocks took 1.1 s just to allocate),
# so the capacity is estimated from the blocks the surface points fall in, times this margin: the
# truncation band around the surface touched 1.8x the surface blocks on TartanAir P000, and a
# rehash when the map fills up made integration 2.5x slower (measured) ...
BLOCK_COUNT_MARGIN = 4.0
# ... and at least this many blocks (80 MiB).
MIN_BLOCK_COUNT = 1000
# DROID visualiser filter: 3 keyframes on each side are checked (blockIdx.y in [0, 6)) ...
NEIGHBOR_RADIUS = 3
# ... and a pixel survives when at least 2 of them agree (droid_visualization: count >= 2).
MIN_CONSISTENT = 2
# Relative depth tolerance of the agreement test (DROID: |1/d_proj - 1/d_j| < 0.005, an absolute
# depth difference in its own units; 2 % of the depth is scale-free and admits a few % of noise).
REL_DEPTH_TOL = 0.02
# With a per-pixel inverse-depth uncertainty (MVS depth, :mod:`stvo_map.mvs.uncertainty`) two
# depths agree within this many standard deviations of their difference (2: 95 % of a Gaussian) ...
SIGMA_TOL = 2.0
# ... but never beyond the TSDF truncation band at the median depth (TRUNC_VOXELS voxels of
# VOXEL_PER_MEDIAN_DEPTH: 6.25 % of the depth): two depths further apart cannot be averaged into one
# surface. (Measured on the synthetic room, `stvo-map synth` + the dis VO: a 25 % cap, the
# delta < 1.25 limit of depth evaluation, admitted so many wrong depths that the map F-score fell
# from 0.818 / 0.781 (points / mesh, 2 % rule) to 0.792 / 0.723; 5 %: 0.810 / 0.779.)
MAX_REL_DEPTH_TOL = TRUNC_VOXELS * VOXEL_PER_MEDIAN_DEPTH
# Per keyframe the truncation widens for surfaces seen at grazing angles (grazing_truncation): the
# depth difference a voxel one voxel off a surface sees along the ray is voxel / tan(theta) for a
# ray at angle theta to the surface, so a band of trunc_voxels holds a voxel on both sides of the
# surface (a sign change for marching cubes) only where 1 / tan(theta) <= trunc_voxels. The band
# is sized for this percentile of the keyframe's fused pixels' angles (the road ahead of a car, seen
# at 5-10 degrees, is 10-25 % of a KITTI keyframe) ...
GRAZING_PERCENTILE = 10.0
# ... and at most one TSDF block (BLOCK_RESOLUTION voxels): a wider band allocates blocks far from
# every surface.
MAX_TRUNC_VOXELS = 16.0
# A pixel lies on a surface (its normal is taken) where the second difference of inverse depth
# across it, 0 on any plane at any angle, is below this fraction of its inverse depth in both image
# directions; larger ones are depth edges (the MVS stage's flying-pixel test, FLYING_REL_TOL).
NORMAL_PLANAR_REL_TOL = 0.1
# Marching cubes keeps voxels with weight > threshold (strictly; measured): min_weight - 0.5 keeps
# every voxel integrated at least min_weight times.
MIN_WEIGHT = 1
# Connected components with fewer triangles than this fraction of the mesh are removed (floaters).
MIN_COMPONENT_FRACTION = 0.01


@dataclass
class FusionConfig:
    """Settings of :func:`fuse_keyframes` (None = derived from the data).

    Attributes:
        voxel_size: TSDF voxel edge in scene units; None: ``median depth * VOXEL_PER_MEDIAN_DEPTH``.
        trunc_voxels: TSDF truncation distance in voxels (the least, with ``grazing_trunc``).
        grazing_trunc: widen it per keyframe for surfaces seen at grazing angles
            (:func:`grazing_truncation`).
        depth_max: ignore pixels farther than this; None: the ``DEPTH_MAX_PERCENTILE`` of depths.
        min_confidence: pixels with ``confidence <= min_confidence`` are ignored (0 = unreliable).
        filter: run the multi-view consistency filter.
        neighbor_radius: keyframes ``j`` with ``0 < |i - j| <= neighbor_radius`` are checked.
        min_consistent: agreeing neighbours needed (capped at the neighbours a keyframe has).
        rel_depth_tol: relative depth tolerance of the agreement test.
        sigma_tol, max_rel_depth_tol: with per-pixel uncertainties (``fuse_keyframes(inv_sigma=)``)
            the tolerance is ``min(max(rel_depth_tol z, sigma_tol sigma_diff), max_rel_depth_tol z)``.
        min_weight: mesh voxels must be integrated at least this many times.
        min_component_fraction: remove mesh components smaller than this fraction of all triangles.
        point_voxel: voxel size for down-sampling the point cloud; None: ``voxel_size / 2``; 0: keep all.
        device: Open3D device ("CPU:0", "CUDA:0"); None: CUDA when Open3D was built with it.
        progress: show tqdm progress bars.
    """

    voxel_size: float | None = None
    trunc_voxels: float = TRUNC_VOXELS
    grazing_trunc: bool = True
    depth_max: float | None = None
    min_confidence: float = 0.0
    filter: bool = True
    neighbor_radius: int = NEIGHBOR_RADIUS
    min_consistent: int = MIN_CONSISTENT
    rel_depth_tol: float = REL_DEPTH_TOL
    sigma_tol: float = SIGMA_TOL
    max_rel_depth_tol: float = MAX_REL_DEPTH_TOL
    min_weight: int = MIN_WEIGHT
    min_component_fraction: float = MIN_COMPONENT_FRACTION
    point_voxel: float | None = None
    device: str | None = None
    progress: bool = True


@dataclass
class FusionResult:
    """Output of :func:`fuse_keyframes`.

    Attributes:
        mesh: TSDF mesh (world frame, vertex colours).
        points: filtered coloured point cloud (world frame; down-sampled by ``point_voxel``).
        masks: (K, H, W) bool, the pixels that were fused.
        voxel_size, truncation, depth_max: the values used (``truncation``: the least of the
            keyframes', ``stats["truncation_voxels"]`` has them all).
        stats: counts (pixels valid / kept, vertices, faces, removed components ...).
    """

    mesh: Mesh
    points: Points
    masks: np.ndarray
    voxel_size: float
    truncation: float
    depth_max: float
    stats: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------
# inputs
# ----------------------------------------------------------------------------------------------
def keyframe_depths(kfs: KeyframeSet, min_confidence: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Depth maps and their validity from a keyframe set.

    Returns:
        depths (K, H, W) float64 (0 where invalid), valid (K, H, W) bool: finite positive inverse
        depth and ``confidence > min_confidence``.
    """
    disps = kfs.disps_up.astype(np.float64)
    valid = np.isfinite(disps) & (disps > 0) & (kfs.confidence > min_confidence)
    depths = np.zeros_like(disps)
    depths[valid] = 1.0 / disps[valid]
    return depths, valid


def scale_keyframes(kfs: KeyframeSet, s: float) -> KeyframeSet:
    """Keyframes with depths and camera positions multiplied by ``s`` (e.g. a metric scale)."""
    if not (np.isfinite(s) and s > 0):
        raise InputError(f"scale must be a positive number, got {s}")
    T = scale_poses(kfs.T_wc, s)  # T_wc is float64: bit-identical to T[:, :3, 3] *= s
    return replace(kfs, T_wc=T, disps=kfs.disps / s, disps_up=kfs.disps_up / s)


def scale_from_trajectory(est_T_wc: np.ndarray, ref_T_wc: np.ndarray) -> float:
    """Metric scale of an estimated trajectory from a reference one (ground truth or COLMAP).

    Args:
        est_T_wc: (N, 4, 4) estimated poses (e.g. the keyframes').
        ref_T_wc: (N, 4, 4) reference poses of the same frames, in metres.

    Returns:
        ``s`` of the Umeyama Sim(3) alignment of the camera centres (``ref ≈ s R est + t``).
    """
    est = np.asarray(est_T_wc, dtype=np.float64)
    ref = np.asarray(ref_T_wc, dtype=np.float64)
    if est.shape != ref.shape:
        raise InputError(f"scale_from_trajectory: {est.shape} poses vs {ref.shape} reference poses")
    s, _, _ = umeyama(est[:, :3, 3], ref[:, :3, 3], with_scale=True)
    return s


def depth_statistics(depths: np.ndarray, valid: np.ndarray) -> dict:
    """Median and percentiles of the valid depths (for the voxel size and depth cut)."""
    d = depths[valid]
    if d.size == 0:
        raise InputError("the keyframes have no valid depth (all inverse depths <= 0 or zero confidence)")
    return {
        "median": float(np.median(d)),
        "p02": float(np.percentile(d, 2.0)),
        f"p{DEPTH_MAX_PERCENTILE:g}": float(np.percentile(d, DEPTH_MAX_PERCENTILE)),
        "count": int(d.size),
    }


# ----------------------------------------------------------------------------------------------
# consistency filter
# ----------------------------------------------------------------------------------------------
def consistency_counts(
    depths: np.ndarray,
    valid: np.ndarray,
    T_wc: np.ndarray,
    intrinsics: np.ndarray,
    neighbor_radius: int = NEIGHBOR_RADIUS,
    rel_depth_tol: float = REL_DEPTH_TOL,
    progress: bool = False,
    inv_sigma: np.ndarray | None = None,
    sigma_tol: float = SIGMA_TOL,
    max_rel_depth_tol: float = MAX_REL_DEPTH_TOL,
) -> tuple[np.ndarray, np.ndarray]:
    """For every pixel, how many neighbouring keyframes agree with its depth.

    Args:
        depths: (K, H, W) z-depths.
        valid: (K, H, W) bool.
        T_wc: (K, 4, 4) camera-to-world.
        intrinsics: (K, 4) fx fy cx cy.
        neighbor_radius: keyframes ``j`` with ``0 < |i - j| <= neighbor_radius`` are tested.
        rel_depth_tol: agreement when ``|z_ij - depth_j| < rel_depth_tol * z_ij`` for one of the 4
            pixels of ``j`` around the projection, or for their bilinearly interpolated inverse
            depth (``z_ij``: depth of the point in camera ``j``).
        progress: tqdm bar over keyframes.
        inv_sigma: optional (K, H, W) standard deviation of each pixel's inverse depth (0: not
            known, inf: unconstrained). Then the tolerance is ``min(max(rel_depth_tol z_ij,
            sigma_tol s), max_rel_depth_tol z_ij)`` with ``s = sqrt(sz_i^2 + sz_j^2)`` the
            standard deviation of the depth difference, ``sz = depth^2 inv_sigma`` (first order;
            ``i``'s along its ray, taken as the same in ``j``), ``sz_j`` the largest of the 4 pixels'.
        sigma_tol, max_rel_depth_tol: see ``inv_sigma``.

    Returns:
        counts (K, H, W) int32 of agreeing neighbours, and neighbours (K,) int32, the number of
        neighbours each keyframe has.
    """
    K, H, W = depths.shape
    T_cw = invert_poses(T_wc)
    counts = np.zeros((K, H, W), dtype=np.int32)
    n_neighbors = np.zeros(K, dtype=np.int32)
    sz = None
    if inv_sigma is not None:
        with np.errstate(invalid="ignore", over="ignore"):
            sz = np.where(valid, depths**2 * inv_sigma, 0.0)  # (K, H, W) depth std, inf allowed
    for i in tqdm(range(K), desc="consistency filter", unit="kf", disable=not progress, leave=False):
        check_stop()  # Ctrl-C / SIGTERM: StopRequested at the next keyframe (stvo.utils.interrupt)
        Xw = transform_points(T_wc[i], backproject(depths[i], intrinsics[i]))  # (H, W, 3)
        sz_i2 = None if sz is None else sz[i] ** 2  # i's depth variance, the same for every neighbour
        for j in range(max(0, i - neighbor_radius), min(K, i + neighbor_radius + 1)):
            if j == i:
                continue
            n_neighbors[i] += 1
            u, v, z = project(transform_points(T_cw[j], Xw), intrinsics[j])
            u0 = np.floor(u)
            v0 = np.floor(v)
            inside = valid[i] & (z > 0) & (u0 >= 0) & (v0 >= 0) & (u0 < W - 1) & (v0 < H - 1)
            ui = np.where(inside, u0, 0).astype(np.int64)
            vi = np.where(inside, v0, 0).astype(np.int64)
            if sz is None or sigma_tol <= 0:
                tol = rel_depth_tol * z
            else:
                s_j = np.max([sz[j, vi + dv, ui + du] for dv in (0, 1) for du in (0, 1)], axis=0)
                with np.errstate(invalid="ignore", over="ignore"):
                    s = np.sqrt(sz_i2 + s_j**2)
                tol = np.minimum(np.maximum(rel_depth_tol * z, sigma_tol * s), max_rel_depth_tol * z)
            agree = np.zeros((H, W), dtype=bool)
            all_valid = np.ones((H, W), dtype=bool)
            inv_interp = np.zeros((H, W))
            wx = u - u0  # bilinear weights (nan outside; masked by `inside`)
            wy = v - v0
            for dv in (0, 1):
                for du in (0, 1):
                    dj = depths[j, vi + dv, ui + du]
                    vj = valid[j, vi + dv, ui + du]
                    agree |= vj & (np.abs(z - dj) < tol)  # DROID: any of the 4 pixels
                    all_valid &= vj
                    w = (wx if du else 1 - wx) * (wy if dv else 1 - wy)
                    inv_interp += w * np.where(vj, 1.0 / np.where(vj, dj, 1.0), 0.0)
            # plus the bilinearly interpolated inverse depth (exact on planes, also at grazing
            # angles where the 4 pixels' depths all differ by more than the tolerance)
            with np.errstate(divide="ignore", invalid="ignore"):
                d_interp = 1.0 / inv_interp
                agree |= all_valid & (np.abs(z - d_interp) < tol)
            counts[i] += (agree & inside).astype(np.int32)
    return counts, n_neighbors


def consistency_filter(
    depths: np.ndarray,
    valid: np.ndarray,
    T_wc: np.ndarray,
    intrinsics: np.ndarray,
    neighbor_radius: int = NEIGHBOR_RADIUS,
    min_consistent: int = MIN_CONSISTENT,
    rel_depth_tol: float = REL_DEPTH_TOL,
    progress: bool = False,
    inv_sigma: np.ndarray | None = None,
    sigma_tol: float = SIGMA_TOL,
    max_rel_depth_tol: float = MAX_REL_DEPTH_TOL,
) -> np.ndarray:
    """Pixels whose depth is confirmed by enough neighbouring keyframes.

    See :func:`consistency_counts` for the test (and ``inv_sigma``, ``sigma_tol``,
    ``max_rel_depth_tol``); a pixel survives when it is valid and at least
    ``min(min_consistent, neighbours of its keyframe)`` neighbours agree (a 2-keyframe set needs 1).

    Returns:
        (K, H, W) bool mask.
    """
    counts, n_nb = consistency_counts(depths, valid, T_wc, intrinsics, neighbor_radius, rel_depth_tol, progress,
                                      inv_sigma, sigma_tol, max_rel_depth_tol)
    need = np.maximum(np.minimum(min_consistent, n_nb), 1)
    return valid & (counts >= need[:, None, None])


# ----------------------------------------------------------------------------------------------
# point cloud
# ----------------------------------------------------------------------------------------------
def keyframe_points(
    depths: np.ndarray, masks: np.ndarray, T_wc: np.ndarray, intrinsics: np.ndarray, images_bgr: np.ndarray | None
) -> Points:
    """World points and RGB colours of the masked pixels of every keyframe.

    Args:
        depths: (K, H, W); masks: (K, H, W) bool; T_wc: (K, 4, 4); intrinsics: (K, 4);
        images_bgr: (K, H, W, 3) uint8 or None.

    Returns:
        :class:`Points` with ``masks.sum()`` points.
    """
    pts, cols = [], []
    for i in range(depths.shape[0]):
        m = masks[i]
        if not m.any():
            continue
        pts.append(transform_points(T_wc[i], backproject(depths[i], intrinsics[i])[m]))
        if images_bgr is not None:
            cols.append(images_bgr[i][m][:, ::-1])
    if not pts:
        return Points(np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    return Points(np.concatenate(pts), np.concatenate(cols) if cols else None)


def downsample_points(points: Points, voxel: float) -> Points:
    """Voxel-grid down-sampling (Open3D; the centroid and mean colour of each occupied voxel)."""
    import open3d as o3d

    if voxel <= 0 or len(points) == 0:
        return points
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.points))
    if points.colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(points.colors.astype(np.float64) / 255.0)
    pcd = pcd.voxel_down_sample(voxel)
    colors = None
    if points.colors is not None:
        colors = np.clip(np.round(np.asarray(pcd.colors) * 255.0), 0, 255).astype(np.uint8)
    return Points(np.asarray(pcd.points), colors)


# ----------------------------------------------------------------------------------------------
# TSDF
# ----------------------------------------------------------------------------------------------
def _o3d_device(name: str | None):
    import open3d as o3d

    if name is None:
        name = "CUDA:0" if o3d.core.cuda.is_available() else "CPU:0"
    return o3d.core.Device(name)


def _estimate_block_count(depths, masks, T_wc, intrinsics, block_size: float) -> int:
    """Hash-map capacity for the blocks the masked surface points fall in (sub-sampled pixels)."""
    step = 4  # every 4th pixel in u and v is plenty to find the occupied 16-voxel blocks
    keys = []
    for i in range(depths.shape[0]):
        X = backproject(depths[i], intrinsics[i])[::step, ::step][masks[i, ::step, ::step]]
        keys.append(np.floor(transform_points(T_wc[i], X) / block_size).astype(np.int64))
    n = len(np.unique(np.concatenate(keys), axis=0)) if keys else 0
    return max(MIN_BLOCK_COUNT, int(BLOCK_COUNT_MARGIN * n))


def integrate_tsdf(
    depths: np.ndarray,
    masks: np.ndarray,
    T_wc: np.ndarray,
    intrinsics: np.ndarray,
    images_bgr: np.ndarray | None,
    voxel_size: float,
    truncation: float | np.ndarray,
    depth_max: float,
    device: str | None = None,
    progress: bool = False,
):
    """TSDF-fuse masked depth maps into an Open3D ``VoxelBlockGrid``.

    Args:
        depths: (K, H, W) z-depths; masks: (K, H, W) bool (False pixels are not fused);
        T_wc: (K, 4, 4) camera-to-world; intrinsics: (K, 4) OpenCV fx fy cx cy;
        images_bgr: (K, H, W, 3) uint8 or None (grey mesh);
        voxel_size, truncation, depth_max: in scene units (``truncation``: one for all keyframes,
            or (K,) one per keyframe).

    Returns:
        ``o3d.t.geometry.VoxelBlockGrid`` with attributes tsdf, weight, color.
    """
    import open3d as o3d
    import open3d.core as o3c

    dev = _o3d_device(device)
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=float(voxel_size),
        block_resolution=BLOCK_RESOLUTION,
        block_count=_estimate_block_count(depths, masks, T_wc, intrinsics, voxel_size * BLOCK_RESOLUTION),
        device=dev,
    )
    K_ = depths.shape[0]
    trunc_mult = np.broadcast_to(np.asarray(truncation, np.float64) / voxel_size, (K_,))
    T_cw = invert_poses(T_wc)
    for i in tqdm(range(K_), desc="TSDF fusion", unit="kf", disable=not progress, leave=False):
        check_stop()  # Ctrl-C / SIGTERM: StopRequested at the next keyframe, no map from a part of them
        if not masks[i].any():
            continue
        d = np.where(masks[i], depths[i], 0.0).astype(np.float32)
        Kmat = camera_matrix(intrinsics[i])
        Kmat[0, 2] += 0.5  # VoxelBlockGrid's half-pixel convention (docs/library_notes.md)
        Kmat[1, 2] += 0.5
        K_t = o3c.Tensor(Kmat, o3c.float64)
        E_t = o3c.Tensor(np.ascontiguousarray(T_cw[i]), o3c.float64)  # world-to-camera extrinsic
        depth_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d))).to(dev)
        if images_bgr is not None:
            rgb = np.ascontiguousarray(images_bgr[i][..., ::-1]).astype(np.float32) / 255.0  # BGR -> RGB
        else:
            rgb = np.full(d.shape + (3,), 0.7, np.float32)
        color_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb))).to(dev)
        try:
            blocks = vbg.compute_unique_block_coordinates(depth_img, K_t, E_t, 1.0, float(depth_max),
                                                          float(trunc_mult[i]))
        except RuntimeError:  # Open3D aborts when no block is touched (no usable depth): skip the frame
            continue
        vbg.integrate(blocks, depth_img, color_img, K_t, K_t, E_t, 1.0, float(depth_max), float(trunc_mult[i]))
    return vbg


def grazing_sines(depth: np.ndarray, mask: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """``sin`` of the angle between each masked pixel's ray and its surface.

    The surface normal is the cross product of the central differences of the back-projected depth
    along the image axes; pixels whose four neighbours are not all masked, or that are not on a
    surface (second difference of inverse depth above ``NORMAL_PLANAR_REL_TOL`` of it: a depth
    edge), are left out.

    Args:
        depth: (H, W) z-depth; mask: (H, W) bool; intrinsics: (4,) fx fy cx cy.

    Returns:
        (M,) values in [0, 1] (1: the surface faces the camera, 0: seen edge-on).
    """
    X = backproject(depth, intrinsics)  # (H, W, 3)
    du = X[1:-1, 2:] - X[1:-1, :-2]
    dv = X[2:, 1:-1] - X[:-2, 1:-1]
    c = X[1:-1, 1:-1]
    ok = mask[1:-1, 1:-1] & mask[1:-1, 2:] & mask[1:-1, :-2] & mask[2:, 1:-1] & mask[:-2, 1:-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(mask, 1.0 / np.where(mask, depth, 1.0), 0.0)
    wc = w[1:-1, 1:-1]
    curv = np.maximum(np.abs(w[1:-1, 2:] - 2 * wc + w[1:-1, :-2]), np.abs(w[2:, 1:-1] - 2 * wc + w[:-2, 1:-1]))
    ok &= curv < NORMAL_PLANAR_REL_TOL * wc
    n = np.cross(du[ok], dv[ok])
    ray = c[ok]
    den = np.linalg.norm(n, axis=1) * np.linalg.norm(ray, axis=1)
    good = den > 0
    return np.abs(np.sum(n[good] * ray[good], axis=1)) / den[good]


def grazing_truncation(depths: np.ndarray, masks: np.ndarray, intrinsics: np.ndarray, voxel_size: float,
                       trunc_voxels: float = TRUNC_VOXELS) -> np.ndarray:
    """Per-keyframe TSDF truncation that holds a voxel on both sides of grazing surfaces.

    For the ``GRAZING_PERCENTILE`` angle ``theta`` of a keyframe's fused pixels
    (:func:`grazing_sines`) the band is ``voxel / tan(theta)``, at least ``trunc_voxels`` voxels and
    at most ``MAX_TRUNC_VOXELS``.

    Args:
        depths, masks: (K, H, W); intrinsics: (K, 4); voxel_size: scene units.

    Returns:
        (K,) truncation distances in scene units.
    """
    out = np.full(len(depths), trunc_voxels * voxel_size)
    for i in range(len(depths)):
        s = grazing_sines(depths[i], masks[i], intrinsics[i])
        if len(s) == 0:
            continue
        sin = max(float(np.percentile(s, GRAZING_PERCENTILE)), 1e-6)
        need = np.sqrt(max(1.0 - sin * sin, 0.0)) / sin  # 1 / tan(theta), in voxels
        out[i] = float(np.clip(need, trunc_voxels, max(trunc_voxels, MAX_TRUNC_VOXELS))) * voxel_size
    return out


def remove_small_components(mesh: Mesh, min_fraction: float) -> tuple[Mesh, int]:
    """Drop connected components (by shared vertices) with fewer than ``min_fraction`` of the faces.

    Returns:
        the cleaned mesh (unreferenced vertices removed) and the number of components removed.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if mesh.is_empty or min_fraction <= 0:
        return mesh, 0
    V = len(mesh.vertices)
    f = mesh.faces
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    graph = coo_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(V, V))
    n_comp, labels = connected_components(graph, directed=False)
    face_label = labels[f[:, 0]]
    sizes = np.bincount(face_label, minlength=n_comp)
    keep_comp = sizes >= min_fraction * len(f)
    keep_face = keep_comp[face_label]
    removed = int(np.count_nonzero((sizes > 0) & ~keep_comp))
    faces = f[keep_face]
    used = np.zeros(V, bool)
    used[faces.ravel()] = True
    remap = -np.ones(V, np.int64)
    remap[used] = np.arange(used.sum())
    colors = mesh.vertex_colors[used] if mesh.vertex_colors is not None else None
    return Mesh(mesh.vertices[used], remap[faces], colors), removed


def canonical_order(mesh: Mesh) -> Mesh:
    """The same mesh with its vertices and faces in an order that depends on the geometry alone.

    Open3D's marching cubes runs in parallel threads, so the order of the vertices and triangles
    it returns changes from run to run (same surface, different ``mesh.ply`` bytes, and a
    seeded area sampling then draws different points). Vertices are sorted by position (then
    colour), exact duplicates merged; each face is rotated to start at its smallest index
    (winding kept), faces are sorted and exact duplicates dropped.
    """
    if mesh.is_empty:
        return mesh
    key = mesh.vertices if mesh.vertex_colors is None else np.c_[mesh.vertices, mesh.vertex_colors]
    uniq, inverse = _unique_rows(key)
    faces = inverse[mesh.faces]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    first = np.argmin(faces, axis=1)
    rot = (np.arange(3)[None, :] + first[:, None]) % 3  # cyclic rotation: the winding is kept
    faces, _ = _unique_rows(np.take_along_axis(faces, rot, axis=1))
    colors = None if mesh.vertex_colors is None else uniq[:, 3:]
    return Mesh(uniq[:, :3], faces, colors)


def _unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct rows of ``a (n, c)`` in lexicographic order (first column first) and, per input
    row, its index among them (``np.unique(axis=0)``, by a lexsort: several times faster)."""
    order = np.lexsort(a.T[::-1])
    s = a[order]
    new = np.ones(len(s), bool)
    new[1:] = np.any(s[1:] != s[:-1], axis=1)
    rank = np.cumsum(new) - 1
    inverse = np.empty(len(a), np.int64)
    inverse[order] = rank
    return s[new], inverse


def extract_mesh(vbg, min_weight: int = MIN_WEIGHT, min_component_fraction: float = MIN_COMPONENT_FRACTION) -> tuple[Mesh, int]:
    """Marching-cubes mesh of a VoxelBlockGrid in :func:`canonical_order`, small components removed.

    Returns:
        (:class:`Mesh`, number of removed components). Raises :class:`InputError` when the grid
        holds no surface.
    """
    if vbg.hashmap().size() == 0:
        raise InputError("TSDF fusion produced no surface (nothing was integrated)")
    tm = vbg.extract_triangle_mesh(weight_threshold=float(min_weight) - 0.5).to_legacy()
    vertices = np.asarray(tm.vertices)
    faces = np.asarray(tm.triangles)
    if len(vertices) == 0 or len(faces) == 0:
        raise InputError(
            "TSDF fusion produced an empty mesh: the depth maps do not overlap enough "
            f"(every surface must be seen by at least {min_weight} keyframe(s))"
        )
    colors = None
    if tm.has_vertex_colors():
        colors = np.clip(np.round(np.asarray(tm.vertex_colors) * 255.0), 0, 255).astype(np.uint8)
    return remove_small_components(canonical_order(Mesh(vertices, faces, colors)), min_component_fraction)


# ----------------------------------------------------------------------------------------------
# the whole pipeline
# ----------------------------------------------------------------------------------------------
def _check_keyframes(kfs: KeyframeSet) -> None:
    if len(kfs) == 0:
        raise InputError("the keyframe set is empty: nothing to fuse")
    if not np.isfinite(kfs.T_wc).all():
        raise InputError("the keyframe poses contain NaN or inf")
    if not np.isfinite(kfs.intrinsics).all() or (kfs.intrinsics[:, :2] <= 0).any():
        raise InputError("the keyframe intrinsics are invalid (non-finite or non-positive focal length)")
    R = kfs.T_wc[:, :3, :3]
    if np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max() > 1e-3:
        raise InputError("the keyframe poses are not rigid transforms (rotation part is not orthonormal)")


def fuse_keyframes(kfs: KeyframeSet, config: FusionConfig | None = None, prior_inv_depth: np.ndarray | None = None,
                   prior_config=None, inv_sigma: np.ndarray | None = None) -> FusionResult:
    """Filter, back-project and TSDF-fuse a keyframe set.

    Args:
        kfs: keyframes (poses ``T_wc``, inverse depths ``disps_up``, images, intrinsics, confidence).
        config: :class:`FusionConfig` (defaults derive voxel size and depth cut from the data).
            The map is in the keyframes' units; for another scale (a metric one), scale the
            keyframes first (:func:`scale_keyframes`; the pipeline's ``MapOptions(scale=...)`` does).
        prior_inv_depth: optional (K, H, W) monocular relative inverse depth (e.g. Depth Anything
            V2): per keyframe fitted to the confident depth and used where confidence is low
            (:func:`stvo_map.fusion.depth_prior.fill_depth`, settings ``prior_config``): "confident"
            are the pixels that pass the consistency filter (without the filter: keyframe
            confidence >= ``prior_config.min_confidence``); the filled depth is filtered again.
            Voxel size and depth cut still come from the keyframes' own depth.
        inv_sigma: optional (K, H, W) standard deviation of each pixel's inverse depth (MVS depth:
            :attr:`stvo_map.mvs.KeyframeDepths.inv_sigma`; 0 = not known): the consistency
            filter's tolerance then follows it (:func:`consistency_counts`).

    Returns:
        :class:`FusionResult`.

    Raises:
        InputError: empty or degenerate input (no valid depth, no consistent pixels, no surface).
    """
    cfg = config or FusionConfig()
    _check_keyframes(kfs)
    depths, valid = keyframe_depths(kfs, cfg.min_confidence)
    stats_d = depth_statistics(depths, valid)
    depth_max = float(cfg.depth_max) if cfg.depth_max is not None else stats_d[f"p{DEPTH_MAX_PERCENTILE:g}"]
    valid &= depths <= depth_max
    voxel = float(cfg.voxel_size) if cfg.voxel_size is not None else stats_d["median"] * VOXEL_PER_MEDIAN_DEPTH
    if not (np.isfinite(voxel) and voxel > 0):
        raise InputError(f"voxel size must be a positive number, got {voxel}")
    truncation = cfg.trunc_voxels * voxel
    filtered = cfg.filter and len(kfs) > 1

    def _filter(depths, valid):
        if not filtered:
            return valid.copy()
        return consistency_filter(
            depths, valid, kfs.T_wc, kfs.intrinsics, cfg.neighbor_radius, cfg.min_consistent, cfg.rel_depth_tol,
            cfg.progress, inv_sigma, cfg.sigma_tol, cfg.max_rel_depth_tol,
        )

    masks = _filter(depths, valid)
    prior_stats = None
    if prior_inv_depth is not None:
        from stvo_map.fusion.depth_prior import apply_prior

        # confident = multi-view consistent (without the filter: the keyframe confidence); the
        # filled depth is filtered again, so prior pixels must agree across keyframes as well
        conf = masks.astype(np.float32) if filtered else kfs.confidence
        depths, valid, prior_stats = apply_prior(depths, valid, conf, prior_inv_depth, prior_config)
        valid &= depths <= depth_max
        masks = _filter(depths, valid)
    n_kept = int(masks.sum())
    if n_kept == 0:
        raise InputError(
            "no pixel passed the multi-view consistency filter: the keyframes do not agree on any depth "
            "(check the poses, or fuse without the filter)"
        )

    points = keyframe_points(depths, masks, kfs.T_wc, kfs.intrinsics, kfs.images)
    point_voxel = voxel / 2.0 if cfg.point_voxel is None else float(cfg.point_voxel)
    points = downsample_points(points, point_voxel)

    if cfg.grazing_trunc:
        truncation = grazing_truncation(depths, masks, kfs.intrinsics, voxel, cfg.trunc_voxels)
    vbg = integrate_tsdf(
        depths, masks, kfs.T_wc, kfs.intrinsics, kfs.images, voxel, truncation, depth_max, cfg.device, cfg.progress
    )
    mesh, removed = extract_mesh(vbg, cfg.min_weight, cfg.min_component_fraction)
    if mesh.is_empty:
        raise InputError("TSDF fusion left no mesh after removing small components")
    stats = {
        "keyframes": len(kfs),
        "pixels_valid": int(valid.sum()),
        "pixels_fused": n_kept,
        "median_depth": stats_d["median"],
        "points": len(points),
        "vertices": int(len(mesh.vertices)),
        "faces": int(len(mesh.faces)),
        "components_removed": removed,
        "tsdf_blocks": int(vbg.hashmap().size()),
        "truncation_voxels": [round(float(t) / voxel, 2) for t in np.broadcast_to(truncation, (len(kfs),))],
    }
    if prior_stats is not None:
        prior_stats["pixels_fused_from_prior"] = int((masks & prior_stats.pop("_from_prior")).sum())
        stats["depth_prior"] = prior_stats
    return FusionResult(mesh, points, masks, voxel, float(np.min(truncation)), depth_max, stats)
