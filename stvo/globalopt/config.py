"""Parameters of the global optimization (:mod:`stvo.globalopt`), with the origin of each value."""
from __future__ import annotations

from dataclasses import asdict, dataclass

from stvo.data.preprocess import DROID_PIXEL_BUDGET


@dataclass
class GlobalOptConfig:
    """Retrieval, geometric verification, pose graph and global bundle adjustment (package docstring)."""

    # Run the stage at all (``stvo-map run --no-global-opt`` turns it off).
    enabled: bool = True

    # --- local features (stvo.globalopt.features) ---
    # SIFT keypoints per keyframe (OpenCV; COLMAP extracts up to 8192 on full-size photos, the
    # keyframes here are at the VO's working size of about 0.2 Mpixel, where ~1000 cover the image).
    max_features: int = 1000
    # Lowe's ratio test (Lowe, IJCV 2004, section 7.1: 0.8 rejects 90 % of the false matches and
    # 5 % of the correct ones), applied in both directions (mutual nearest neighbours).
    ratio: float = 0.8

    # --- retrieval (stvo.globalopt.retrieval) ---
    # VLAD vocabulary size (Jegou et al., CVPR 2010, use 16-256; NetVLAD's 64), trained by k-means
    # (faiss) on the run's own keyframe descriptors; fewer when the run has too few descriptors
    # (at least VOCAB_POINTS_PER_CENTROID per centre).
    vocabulary: int = 64
    # Candidates retrieved per keyframe (MASt3R-SLAM retrieves 3; each is verified geometrically).
    top_k: int = 3
    # Loop candidates in the same segment must be at least this many keyframes apart: nearer ones
    # share the VO's sliding window (frontend_window = 25 keyframes of edges reach back, but the
    # motion between keyframes a few apart is already measured directly by the VO's dense BA).
    temporal_exclude: int = 8
    # ... and be a revisit (ORB-SLAM takes loop candidates only among keyframes not covisible with the
    # current one; the VO's chain stands in for covisibility): the path the VO walked between them is
    # more than revisit_path_ratio times their distance (the camera went away and came back at least
    # half-way; a camera turning on the spot walks a random path of small steps, whose length grows
    # faster than its distance). Forward motion (driving, turns included) has none: the keyframes a
    # few apart that see the same road ahead are measured by the VO already, and the stage costs
    # only the check.
    revisit_path_ratio: float = 2.0
    # ... and look the same way: SIFT matches between views up to about 50-60 degrees apart
    # (Mikolajczyk & Schmid, PAMI 2005; Morel & Yu, ASIFT 2009), so a pair whose VO orientations
    # differ by more (a street driven back the other way) cannot be verified and is not tried. The
    # VO's rotation drift is a few degrees; across a cut its rotation is not used.
    max_view_angle_deg: float = 60.0

    # --- geometric verification (stvo.globalopt.verify) ---
    # PnP RANSAC inlier distance in pixels at the working size (COLMAP's two-view and absolute pose
    # default max_error is 4 px at full size; SIFT at ~0.2 Mpixel localises to about a pixel).
    pnp_px: float = 3.0
    # A verified pair needs this many PnP inliers (ORB-SLAM accepts a loop with 40 matches after its
    # Sim3 guided search, 20 before it) and this share of the putative matches.
    min_inliers: int = 30
    min_inlier_ratio: float = 0.25
    # The pair is posed both ways (i's depths -> j's pixels and j's -> i's); the two estimates must
    # agree to these (degrees, and relative scale as |log|): a false match rarely agrees with itself
    # (correct pairs of the iPhone capture agree to 0.1-0.3 degrees; one 22 degrees off in its
    # translation direction, to 1.9).
    max_rotation_disagreement_deg: float = 1.0
    max_scale_disagreement: float = 0.1
    # Pixels whose VO confidence is at most this give no 3D point (0: the filled, unmeasured cells of
    # the sparse frontend's depth have confidence 0).
    min_depth_confidence: float = 0.0

    # --- pose graph (stvo.globalopt.pose_graph) ---
    # Standard deviations of an odometry edge (VO relative pose between consecutive keyframes):
    # rotation (rad), translation (as a fraction of the median keyframe step), log-scale.
    # ORB-SLAM's essential graph weights every edge alike; the VO's relative poses are measured by
    # hundreds of pixels each, so 0.01 (0.6 degrees, 1 % of a step) is their order of accuracy.
    odometry_sigma_rot: float = 0.01
    odometry_sigma_trans: float = 0.01
    odometry_sigma_scale: float = 0.01
    # A loop / relocalization edge from one PnP: twice the odometry sigmas in rotation and translation
    # (one image pair against the VO's many; Gaussian, stvo.globalopt.pose_graph says why). Its scale
    # is the ratio of two keyframes' depth maps, whose units differ from their poses' by several
    # percent where the VO saw a keyframe from few others (the window's ends: 7-10 % between the first
    # and the last keyframe of the iPhone capture, where the poses agree to 1 %): log-scale sigma 0.1.
    loop_sigma_factor: float = 2.0
    loop_sigma_scale: float = 0.1
    # An odometry edge across a lost frame (a cut) is kept only as a weak link (sigmas times this),
    # so that a segment no verified edge links keeps the VO's placement instead of floating.
    break_sigma_factor: float = 1000.0
    # Loop edges whose whitened error after the first solve exceeds this (chi-square, 7 degrees of
    # freedom at 99.9 %: 24.3) are dropped and the graph solved again.
    max_loop_chi2: float = 24.3

    # --- global bundle adjustment (stvo.globalopt.bundle) ---
    bundle_adjust: bool = True
    # Pixel budget of the frames the BA measures on (the input decoded again and resized to at most
    # this many pixels, the aspect ratio kept; never upscaled): four times DROID's working budget,
    # twice the VO's linear resolution, so keypoints localise twice as finely as the VO's pixels.
    ba_pixels: int = 4 * DROID_PIXEL_BUDGET
    # SIFT per keyframe at that size: at most COLMAP's max_num_features (8192), with COLMAP's
    # detection threshold (peak_threshold 0.02 / 3 octave layers; OpenCV's contrastThreshold is
    # divided by its 3 layers: 0.02 here is COLMAP's, OpenCV's default 0.04 keeps half as many).
    ba_max_features: int = 8192
    ba_contrast_threshold: float = 0.02
    # Keyframe pairs matched besides the kept loops and consecutive keyframes: views that share at
    # least this share of one keyframe's VO depth points (projected into the other, in front of it),
    # at most max_view_angle_deg apart (a quarter of the view: COLMAP's vocabulary-tree and spatial
    # matching likewise match images that see part of the same scene, not only neighbours).
    ba_min_overlap: float = 0.25
    # A match is kept where the current poses' epipolar geometry agrees to this Sampson distance
    # (px at the BA size: COLMAP's two-view geometry max_error, 4 px) and a pair with fewer such
    # matches than this is left out (COLMAP's min_num_inliers, 15).
    ba_epipolar_px: float = 4.0
    ba_min_matches: int = 15
    # Triangulation and BA filters (COLMAP's IncrementalTriangulator / mapper defaults):
    # reprojection error at most 4 px (filter_max_reproj_error), rays at least 1.5 degrees apart
    # (min_tri_angle).
    ba_max_reprojection_px: float = 4.0
    ba_min_triangulation_angle_deg: float = 1.5
    # Robust loss of the BA (COLMAP's local BA: soft-L1 with a 1 px scale) and its Ceres iterations
    # (COLMAP's global BA: 50).
    ba_loss: str = "soft_l1"
    ba_loss_scale_px: float = 1.0
    ba_iterations: int = 50
    # ... ended earlier when an iteration lowers the cost by less than this share (Ceres' own
    # default function_tolerance; COLMAP sets 0 and runs to the iteration bound).
    ba_function_tolerance: float = 1e-6
    # Every frame in the BA, not only the keyframes (stvo.globalopt.register): the keyframes' points
    # followed into the frames between them and each frame registered by PnP, as a full SfM
    # registers every image; the frames then take their own refined poses.
    ba_all_frames: bool = True
    # ... at most this many of the frames between two keyframes, evenly spaced (the frames left out
    # are carried from those in): the stage's cost grows with the BA's images, and a slow hand-held
    # video has 15 frames per keyframe step whose views nearly repeat; three split each step into
    # quarters and bound the BA at four images per keyframe, the factor of ba_pixels over the VO's.
    ba_frames_per_gap: int = 3

    def to_dict(self) -> dict:
        return asdict(self)


# faiss k-means: at least this many training descriptors per centre (faiss warns below 39).
VOCAB_POINTS_PER_CENTROID = 39
# k-means iterations (faiss' default is 25) and seed.
KMEANS_ITERATIONS = 20
KMEANS_SEED = 1234
