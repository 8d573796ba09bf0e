"""Configuration of the sparse frontend: :class:`SparseConfig` (the ``sparse`` section of a preset)."""
from __future__ import annotations

from dataclasses import dataclass

from stvo.errors import InputError


@dataclass
class SparseConfig:
    """The ``sparse`` frontend (:mod:`stvo.vo.sparse.odometry`, ``frontend: sparse``): Shi-Tomasi
    corners tracked by pyramidal Lucas-Kanade at the working resolution, every frame posed by PnP
    against the triangulated map, a windowed point bundle adjustment per keyframe, a final BA over
    the recent keyframes (the classical keyframe VO of PTAM / ORB-SLAM's tracking and local
    mapping, with online relocalization of lost frames; no loop closure). How it works: docs/vo_sparse.md; what it
    measured: docs/experiments.md.
    """

    # Corners kept per frame (new ones detected up to this number) and the Shi-Tomasi quality level:
    # 0.001 of the strongest response (OpenCV's 0.01 leaves ~200 corners on KITTI's 616x184 road
    # scenes, too few to survive the forward motion; measured in docs/experiments.md).
    max_corners: int = 1000
    corner_quality: float = 0.001
    # Minimum corner spacing as a fraction of max(W, H): 1/80 = 8 px at 640, 4 px at 320.
    corner_spacing: float = 1.0 / 80.0
    # Track each frame in a second thread while the frame before it is posed and mapped (the tracker
    # needs nothing from the poses, so the results are the same either way; the two cores overlap).
    pipeline: bool = True
    # Search by projection at each keyframe (stvo.vo.sparse.reobserve): the window's map points its tracks
    # lost, aligned where its pose projects them, and the new points searched in the window's
    # earlier keyframes (ORB-SLAM's search by projection, with LK). KITTI 06, five 51-frame clips:
    # median ATE 0.080 -> 0.046 m (docs/experiments.md).
    reobserve: bool = True
    # New keyframe when the median track displacement since the last keyframe exceeds this fraction
    # of max(W, H) (3 %: 19 px at 640, the parallax ORB-SLAM-style systems wait for), or when
    # fewer than keyframe_track_ratio of the map points tracked in the last keyframe remain.
    keyframe_parallax: float = 0.03
    keyframe_track_ratio: float = 0.5
    # Initialisation (two-view, essential matrix): wait until the median displacement from the
    # first frame reaches this fraction of max(W, H) (1.5 %: 10 px at 640), and at least 8 px
    # (stvo.vo.sparse.odometry.MIN_INIT_PARALLAX_PX).
    init_parallax: float = 0.015
    # Triangulate a point only when two of its rays meet at this angle or more (degrees). COLMAP
    # (Schoenberger & Frahm 2016; pycolmap 4.2 defaults) triangulates at 1.5 (IncrementalTriangulator
    # min_angle, and filter_min_tri_angle after its BAs; 16 for the initial pair); 1.5 here measured
    # the same as 1.0 within the KITTI runs' spread (docs/experiments.md, 2026-12-24), so 1.0 stays.
    min_triangulation_angle: float = 1.0
    # Windowed BA: this many newest keyframes free, the n_fixed before them held (gauge and scale).
    window: int = 10
    n_fixed: int = 2
    ba_iterations: int = 8
    # The window BA stops early when an LM step lowers the cost by less than this fraction (the point
    # BA's own default, 1e-6, is for the final BA): it runs again at the next keyframe, measured in docs/experiments.md.
    ba_rel_tol: float = 1e-2
    # Final BA when the stream ends over at most this many newest keyframes (older ones held; it also
    # bounds the observations kept in memory), and its iterations; 0 keyframes turns it off. 100: the
    # benchmark clips (<= 80 keyframes) are adjusted whole; on a 2000-frame video a 200-keyframe span
    # made the final BA 50 s (docs/experiments.md).
    final_keyframes: int = 100
    final_iterations: int = 30
    # PnP RANSAC inlier threshold and the outlier gate of triangulation and BA (pixels): KLT corners
    # are accurate to a few tenths of a pixel (forward-backward checked at 0.5 px).
    pnp_px: float = 2.0
    outlier_px: float = 3.0
    # Fewest PnP inliers for a trusted pose; below it the frame is posed from the essential matrix
    # against the last keyframe (rotation, direction; the step length of the last motion).
    min_pnp_inliers: int = 15
    # Online relocalization (project decision, as the dense frontend's `relocalize`): a frame the
    # tracking-quality monitor calls lost is looked up among the earlier keyframes (stvo.vo.reloc:
    # SIFT, VLAD retrieval, PnP RANSAC); on a verified match tracking resumes at its pose in the same
    # map, the PnP inliers its first map points. Off: such a frame is posed as any other (a cut that
    # the global optimization after the VO relocalizes, when it can).
    relocalize: bool = True

    def validate(self) -> None:
        """Check value ranges; raises :class:`InputError`."""
        sp = self
        if int(sp.max_corners) != sp.max_corners or sp.max_corners < 32 or sp.window < 2 or sp.n_fixed < 1 \
                or sp.ba_iterations < 1 or sp.final_keyframes < 0 or sp.final_iterations < 1 \
                or sp.min_pnp_inliers < 6 or not (sp.pnp_px > 0 and sp.outlier_px > 0 and sp.keyframe_parallax > 0
                                                    and sp.init_parallax > 0 and sp.corner_spacing > 0
                                                    and 0 < sp.corner_quality < 1
                                                    and 0 <= sp.keyframe_track_ratio < 1
                                                    and 0 <= sp.min_triangulation_angle < 90):
            raise InputError("config: sparse needs max_corners >= 32, window >= 2, n_fixed >= 1, ba_iterations >= 1, "
                             "final_keyframes >= 0, final_iterations >= 1, min_pnp_inliers >= 6, positive pixel "
                             "thresholds and parallaxes, corner_quality in (0, 1), keyframe_track_ratio in [0, 1), "
                             "min_triangulation_angle in [0, 90)")
