"""Map accuracy against a reference surface: accuracy, completeness, Chamfer, precision/recall/F-score.

Definitions (as in Tanks and Temples / NICE-SLAM style evaluations):

* accuracy: mean distance from the reconstruction's samples to the reference surface;
* completeness: mean distance from the reference's samples to the reconstruction;
* Chamfer distance: ``(accuracy + completeness) / 2``;
* precision / recall at ``threshold``: fraction of reconstruction / reference samples within
  ``threshold`` of the other; F-score ``2 P R / (P + R)``.

Distances to a mesh are exact point-to-triangle distances (``o3d.t.geometry.RaycastingScene``);
distances to a cloud are nearest-neighbour distances (scipy cKDTree). A mesh is represented by
points sampled uniformly over its area.

A monocular map lives in the VO's frame with an arbitrary scale: bring it into the reference frame
first with the Sim(3) alignment of the trajectories (:func:`align_to_reference`).

The reference can be the generator's mesh (synthetic), or a cloud built from ground-truth depth and
poses: :func:`reference_points_from_depth` from arrays, :func:`reference_from_source` from a dataset
reader that has both (TartanAir, TUM RGB-D, ETH3D, a synthetic sequence in TartanAir layout). When the reference covers more than
the cameras saw (a whole synthetic room), pass the observed part as ``reference_points`` so that
completeness is measured on what could have been reconstructed.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from stvo.data.poses import MAX_TIME_DIFF, associate_poses
from stvo.errors import InputError
from stvo.eval.align import apply_sim3, umeyama
from stvo.geom.mesh_types import Mesh, Points
from stvo.geom.pinhole import backproject, transform_points

# Samples drawn on a mesh that represents it for precision / recall (area-uniform).
DEFAULT_MESH_SAMPLES = 200_000
# F-score threshold as a fraction of the reference's bounding-box diagonal when none is given
# ("F-score at 1 % of the scene extent", the project's acceptance test).
DEFAULT_THRESHOLD_FRACTION = 0.01
# Reference clouds from ground-truth depth: at most this many frames (evenly spread over the selection;
# consecutive frames see nearly the same surface) ...
DEFAULT_REFERENCE_FRAMES = 100
# ... and about this many pixels per frame (pixel stride sqrt(H W / this): 2 at 320x240, 4 at 640x480,
# sample spacing ~ 2-4 pixel footprints, well below the 1 %-of-extent F-score threshold).
REFERENCE_PIXELS_PER_FRAME = 20_000


@dataclass
class MapMetrics:
    """Map-quality numbers (units of the reference)."""

    accuracy: float
    completeness: float
    chamfer: float
    precision: float
    recall: float
    fscore: float
    threshold: float
    n_reconstruction: int
    n_reference: int

    def as_dict(self) -> dict:
        return asdict(self)


def scene_extent(points: np.ndarray) -> float:
    """Diagonal of the axis-aligned bounding box of ``(N, 3)`` points."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        raise InputError("scene_extent: no points")
    return float(np.linalg.norm(points.max(0) - points.min(0)))


def sample_mesh(mesh: Mesh, n: int = DEFAULT_MESH_SAMPLES, seed: int = 0) -> np.ndarray:
    """``n`` points uniformly distributed over the mesh area, ``(n, 3)`` (deterministic per seed)."""
    if mesh.is_empty:
        raise InputError("sample_mesh: the mesh is empty")
    tri = mesh.vertices[mesh.faces]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if not total > 0:
        raise InputError("sample_mesh: the mesh has zero area")
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(area), size=n, p=area / total)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    a, b, c = tri[idx, 0], tri[idx, 1], tri[idx, 2]
    return (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c


def point_to_mesh_distance(points: np.ndarray, mesh: Mesh) -> np.ndarray:
    """Exact unsigned distance of ``(N, 3)`` points to the closest triangle of ``mesh`` -> ``(N,)``."""
    import open3d as o3d
    import open3d.core as o3c

    if mesh.is_empty:
        raise InputError("point_to_mesh_distance: the mesh is empty")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3c.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
        o3c.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)),
    )
    q = o3c.Tensor(np.ascontiguousarray(np.asarray(points).reshape(-1, 3), dtype=np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)


def nearest_distance(points: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """Distance of each of ``(N, 3)`` points to its nearest neighbour in ``(M, 3)`` ``cloud``."""
    from scipy.spatial import cKDTree

    cloud = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
    if len(cloud) == 0:
        raise InputError("nearest_distance: the target cloud is empty")
    d, _ = cKDTree(cloud).query(np.asarray(points, dtype=np.float64).reshape(-1, 3), k=1, workers=-1)
    return d


def reference_points_from_depth(
    depths: np.ndarray,
    T_wc: np.ndarray,
    intrinsics: np.ndarray,
    stride: int = 1,
    depth_max: float | None = None,
) -> np.ndarray:
    """Reference cloud from ground-truth depth maps and poses.

    Args:
        depths: (N, H, W) metric z-depth (<= 0 or non-finite = no depth).
        T_wc: (N, 4, 4) ground-truth camera-to-world.
        intrinsics: (4,) or (N, 4) fx fy cx cy.
        stride: keep every ``stride``-th pixel in u and v.
        depth_max: drop pixels farther than this.

    Returns:
        (M, 3) world points.
    """
    depths = np.asarray(depths, dtype=np.float64)
    intr = np.broadcast_to(np.asarray(intrinsics, dtype=np.float64), (len(depths), 4))
    out = []
    for i in range(len(depths)):
        d = depths[i]
        X = backproject(d, intr[i])[::stride, ::stride]
        z = d[::stride, ::stride]
        ok = np.isfinite(z) & (z > 0)
        if depth_max is not None:
            ok &= z <= depth_max
        out.append(transform_points(T_wc[i], X[ok]))
    return np.concatenate(out) if out else np.zeros((0, 3))


@dataclass
class DepthReference:
    """A reference cloud from ground-truth depth and poses (:func:`reference_from_source`).

    Attributes:
        points: (M, 3) world points (ground-truth frame, metres).
        source_index: (F,) raw frame numbers of the frames whose depth was used.
        timestamps: (F,) their timestamps.
        T_wc: (F, 4, 4) their ground-truth camera-to-world poses.
        pixel_stride: pixel step in u and v.
    """

    points: np.ndarray
    source_index: np.ndarray
    timestamps: np.ndarray
    T_wc: np.ndarray
    pixel_stride: int


def reference_from_source(
    source,
    stride: int = 1,
    max_frames: int | None = DEFAULT_REFERENCE_FRAMES,
    pixel_stride: int | None = None,
    depth_max: float | None = None,
    time_range: tuple[float, float] | None = None,
    progress: bool = False,
) -> DepthReference:
    """Reference cloud from a dataset reader's ground-truth depth and poses.

    Frames are the source's (after its own start / end / stride) whose timestamp lies in
    ``time_range``, every ``stride``-th of them, at most ``max_frames`` spread evenly over them;
    frames without a ground-truth pose are skipped. Each frame's depth (``Frame.depth``, metres, at
    the frame's resolution with ``Frame.intrinsics``) is back-projected with its pose
    ``Frame.T_wc`` (looked up by the reader by raw frame number).

    Args:
        source: a :class:`stvo.data.FrameSource` with depth and ground truth (TartanAir, TUM
            RGB-D, ETH3D, a synthetic sequence written in TartanAir layout).
        stride: use every ``stride``-th selected frame.
        max_frames: at most this many frames (None: all).
        pixel_stride: pixel step in u and v; None: about :data:`REFERENCE_PIXELS_PER_FRAME` per frame.
        depth_max: drop ground-truth depths beyond this (metres).
        time_range: ``(t0, t1)`` inclusive, e.g. the span of the keyframes (None: every frame).
        progress: tqdm bar.

    Returns:
        :class:`DepthReference`.

    Raises:
        InputError: the source has no depth or no ground-truth poses, bad arguments, or no valid
            depth in the frames used.
    """
    from tqdm import tqdm

    name = f"{getattr(source, 'name', 'input')} {getattr(source, 'path', '')}".strip()
    if not getattr(source, "has_depth", False):
        raise InputError(f"reference {name}: the input has no ground-truth depth (TartanAir, TUM RGB-D, ETH3D "
                         "and synthetic sequences in TartanAir layout have)")
    if not source.has_ground_truth:
        raise InputError(f"reference {name}: the input has no ground-truth poses")
    if stride < 1:
        raise InputError(f"reference stride must be >= 1, got {stride}")
    if max_frames is not None and max_frames < 1:
        raise InputError(f"reference max_frames must be >= 1, got {max_frames}")
    if pixel_stride is not None and pixel_stride < 1:
        raise InputError(f"reference pixel_stride must be >= 1, got {pixel_stride}")
    ts = np.asarray(source.timestamps, np.float64)
    cand = np.arange(len(ts))
    if time_range is not None:
        cand = cand[(ts >= time_range[0]) & (ts <= time_range[1])]
    cand = cand[::stride]
    if max_frames is not None and len(cand) > max_frames:
        cand = cand[np.unique(np.rint(np.linspace(0, len(cand) - 1, max_frames)).astype(np.int64))]
    if len(cand) == 0:
        raise InputError(f"reference {name}: no frame in the time range {time_range}")
    w, h = source.image_size
    step = pixel_stride or max(1, int(math.ceil(math.sqrt(w * h / REFERENCE_PIXELS_PER_FRAME))))
    pts, used, stamps, poses = [], [], [], []
    for i in tqdm(cand, desc="reference", unit="frame", disable=not progress):
        fr = source[int(i)]
        if fr.T_wc is None or fr.depth is None:
            continue
        pts.append(reference_points_from_depth(fr.depth[None], fr.T_wc[None], fr.intrinsics, step, depth_max))
        used.append(fr.source_index)
        stamps.append(fr.timestamp)
        poses.append(fr.T_wc)
    points = np.concatenate(pts) if pts else np.zeros((0, 3))
    if len(points) == 0:
        raise InputError(f"reference {name}: no valid ground-truth depth in the {len(cand)} frames used")
    return DepthReference(points, np.asarray(used, np.int64), np.asarray(stamps, np.float64),
                          np.stack(poses), step)


def observed_mesh_samples(
    mesh: Mesh,
    T_wc: np.ndarray,
    intrinsics: np.ndarray,
    depths: np.ndarray,
    n: int = DEFAULT_MESH_SAMPLES,
    rel_tol: float = 0.01,
    seed: int = 0,
) -> np.ndarray:
    """Area-uniform samples of ``mesh`` that at least one camera saw (the reconstructable part).

    A sample is seen by camera ``i`` when it projects inside the image in front of the camera and
    its depth matches the ground-truth depth at the nearest pixel within ``rel_tol`` (not occluded).

    Args:
        mesh: reference surface; T_wc: (N, 4, 4); intrinsics: (4,) or (N, 4); depths: (N, H, W).

    Returns:
        (M, 3) samples, M <= n.
    """
    from stvo.geom.pinhole import invert_poses, project

    pts = sample_mesh(mesh, n, seed)
    depths = np.asarray(depths, dtype=np.float64)
    N, H, W = depths.shape
    intr = np.broadcast_to(np.asarray(intrinsics, dtype=np.float64), (N, 4))
    T_cw = invert_poses(T_wc)
    seen = np.zeros(len(pts), bool)
    for i in range(N):
        u, v, z = project(transform_points(T_cw[i], pts), intr[i])
        ru = np.round(np.nan_to_num(u, nan=-1.0)).astype(np.int64)
        rv = np.round(np.nan_to_num(v, nan=-1.0)).astype(np.int64)
        inside = (z > 0) & (ru >= 0) & (rv >= 0) & (ru < W) & (rv < H)
        d = depths[i, np.clip(rv, 0, H - 1), np.clip(ru, 0, W - 1)]
        seen |= inside & (d > 0) & (np.abs(d - z) < rel_tol * np.abs(z))
    return pts[seen]


def align_to_reference(
    geometry: np.ndarray | Mesh | Points, est_T_wc: np.ndarray, ref_T_wc: np.ndarray, with_scale: bool = True
) -> tuple[np.ndarray | Mesh | Points, tuple[float, np.ndarray, np.ndarray]]:
    """Move a map from the VO frame into the reference frame by aligning the trajectories.

    Args:
        geometry: (N, 3) points, a :class:`Mesh` or :class:`Points`.
        est_T_wc: (K, 4, 4) estimated poses of frames that ``ref_T_wc`` (K, 4, 4) also has.
        with_scale: Sim(3) (monocular) or SE(3).

    Returns:
        the transformed geometry (same type) and the ``(s, R, t)`` used.
    """
    est = np.asarray(est_T_wc, dtype=np.float64)
    ref = np.asarray(ref_T_wc, dtype=np.float64)
    if est.shape != ref.shape:
        raise InputError(f"align_to_reference: {est.shape} estimated vs {ref.shape} reference poses")
    s, R, t = umeyama(est[:, :3, 3], ref[:, :3, 3], with_scale=with_scale)
    if isinstance(geometry, Mesh):
        out = Mesh(apply_sim3(s, R, t, geometry.vertices), geometry.faces, geometry.vertex_colors)
    elif isinstance(geometry, Points):
        out = Points(apply_sim3(s, R, t, geometry.points), geometry.colors)
    else:
        out = apply_sim3(s, R, t, np.asarray(geometry).reshape(-1, 3))
    return out, (s, R, t)


def align_to_ground_truth(
    geometry: np.ndarray | Mesh | Points,
    est_timestamps: np.ndarray,
    est_T_wc: np.ndarray,
    gt_timestamps: np.ndarray,
    gt_T_wc: np.ndarray,
    max_diff: float = MAX_TIME_DIFF,
    with_scale: bool = True,
) -> tuple[np.ndarray | Mesh | Points, tuple[float, np.ndarray, np.ndarray]]:
    """:func:`align_to_reference` with the ground-truth poses found by timestamp.

    Args:
        geometry: the map in the VO frame.
        est_timestamps: (K,) timestamps of ``est_T_wc`` (K, 4, 4), e.g. the keyframes'.
        gt_timestamps: (N,), gt_T_wc: (N, 4, 4) ground truth.
        max_diff: association tolerance in seconds (interpolating between close samples).

    Returns:
        the aligned geometry and ``(s, R, t)``.
    """
    T_gt, ok = associate_poses(est_timestamps, gt_timestamps, gt_T_wc, max_diff)
    if ok.sum() < 3:
        raise InputError(f"align_to_ground_truth: only {int(ok.sum())} poses matched within {max_diff} s; need 3")
    return align_to_reference(geometry, np.asarray(est_T_wc)[ok], T_gt[ok], with_scale)


def _subsample(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    """At most ``n`` points, drawn uniformly without replacement (unbiased for means and fractions)."""
    if len(points) <= n:
        return points
    return points[np.random.default_rng(seed).choice(len(points), size=n, replace=False)]


def _as_samples(geometry, n: int, seed: int) -> tuple[np.ndarray, Mesh | None]:
    if isinstance(geometry, Mesh):
        return sample_mesh(geometry, n, seed), geometry
    pts = geometry.points if isinstance(geometry, Points) else np.asarray(geometry, dtype=np.float64).reshape(-1, 3)
    return _subsample(pts, n, seed), None


@dataclass
class MapDistances:
    """Distances behind :class:`MapMetrics`, reusable for several thresholds (:meth:`metrics`).

    Attributes:
        to_reference: (N,) distance of each reconstruction sample to the reference.
        to_reconstruction: (M,) distance of each reference sample to the reconstruction.
        extent: bounding-box diagonal of the reference.
    """

    to_reference: np.ndarray
    to_reconstruction: np.ndarray
    extent: float

    def metrics(self, threshold: float | None = None) -> MapMetrics:
        """Metrics at ``threshold`` (None: ``DEFAULT_THRESHOLD_FRACTION`` of the extent)."""
        if threshold is None:
            threshold = DEFAULT_THRESHOLD_FRACTION * self.extent
        precision = float(np.mean(self.to_reference < threshold))
        recall = float(np.mean(self.to_reconstruction < threshold))
        fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
        acc, comp = float(self.to_reference.mean()), float(self.to_reconstruction.mean())
        return MapMetrics(
            accuracy=acc,
            completeness=comp,
            chamfer=0.5 * (acc + comp),
            precision=precision,
            recall=recall,
            fscore=float(fscore),
            threshold=float(threshold),
            n_reconstruction=int(len(self.to_reference)),
            n_reference=int(len(self.to_reconstruction)),
        )


def map_distances(
    reconstruction: Mesh | Points | np.ndarray,
    reference_mesh: Mesh | None = None,
    reference_points: np.ndarray | None = None,
    n_samples: int = DEFAULT_MESH_SAMPLES,
    seed: int = 0,
) -> MapDistances:
    """Reconstruction-to-reference and reference-to-reconstruction distances.

    Args:
        reconstruction: the map (already in the reference frame): a :class:`Mesh` (sampled
            uniformly, and measured exactly for completeness), :class:`Points` or (N, 3) array.
        reference_mesh: reference surface; accuracy uses exact point-to-mesh distances to it.
        reference_points: (M, 3) reference samples (e.g. from ground-truth depth, or the observed
            part of ``reference_mesh``); used for completeness/recall, and for accuracy when no
            mesh is given. Default: samples of ``reference_mesh``.
        n_samples, seed: samples drawn on a mesh, and the most points of a cloud used as query
            points (a random subset; distances are still measured to the whole other cloud).

    Returns:
        :class:`MapDistances`.
    """
    if reference_mesh is None and reference_points is None:
        raise InputError("evaluate_map: give a reference mesh or reference points")
    rec_pts, rec_mesh = _as_samples(reconstruction, n_samples, seed)
    if len(rec_pts) == 0:
        raise InputError("evaluate_map: the reconstruction is empty")
    if reference_points is not None:
        ref_all = np.asarray(reference_points, dtype=np.float64).reshape(-1, 3)
        ref_pts = _subsample(ref_all, n_samples, seed + 1)
    else:
        ref_all = None
        ref_pts = sample_mesh(reference_mesh, n_samples, seed + 1)
    if len(ref_pts) == 0:
        raise InputError("evaluate_map: the reference is empty")
    extent = scene_extent(reference_mesh.vertices if reference_mesh is not None else ref_all)

    if reference_mesh is not None:
        d_acc = point_to_mesh_distance(rec_pts, reference_mesh)
    else:  # nearest neighbours in the whole reference cloud (sub-sampling it would inflate distances)
        d_acc = nearest_distance(rec_pts, ref_all)
    if rec_mesh is not None:
        d_comp = point_to_mesh_distance(ref_pts, rec_mesh)
    else:
        rec_all = reconstruction.points if isinstance(reconstruction, Points) else np.asarray(reconstruction).reshape(-1, 3)
        d_comp = nearest_distance(ref_pts, rec_all)
    return MapDistances(d_acc, d_comp, extent)


def evaluate_map(
    reconstruction: Mesh | Points | np.ndarray,
    reference_mesh: Mesh | None = None,
    reference_points: np.ndarray | None = None,
    threshold: float | None = None,
    n_samples: int = DEFAULT_MESH_SAMPLES,
    seed: int = 0,
) -> MapMetrics:
    """Accuracy, completeness, Chamfer and precision/recall/F-score of a reconstruction.

    Args: as :func:`map_distances`, plus ``threshold``: the precision/recall distance (None:
    ``DEFAULT_THRESHOLD_FRACTION`` of the reference's bounding-box diagonal).

    Returns:
        :class:`MapMetrics`.
    """
    return map_distances(reconstruction, reference_mesh, reference_points, n_samples, seed).metrics(threshold)
