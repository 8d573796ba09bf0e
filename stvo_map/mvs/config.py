"""Settings of the multi-view keyframe depth stage (:func:`stvo_map.mvs.refine_keyframe_depths`).

Every constant names its origin; none was tuned on a benchmark sequence.
"""
from __future__ import annotations

from dataclasses import dataclass

# --- neighbour selection (MVSNet, Yao et al. ECCV 2018, view selection score) ------------------
# score(i, j) = sum over points of G(theta), theta the triangulation angle of the point seen from
# cameras i and j; G peaks at THETA0 and falls off with SIGMA1 below / SIGMA2 above it (degrees).
VIEW_THETA0_DEG = 5.0
VIEW_SIGMA1_DEG = 1.0
VIEW_SIGMA2_DEG = 10.0
# Scale term of the view score (Goesele et al., "Multi-View Stereo for Community Photo
# Collections", ICCV 2007): r = footprint of a pixel at the point in the reference / in the source
# view; weight r below 1 (the source sees it at a lower resolution), 1 up to 2, 2 / r beyond.
VIEW_SCALE_MAX = 2.0
# Views are chosen greedily for coverage (stvo_map.mvs.views.select_views_coverage): each point of
# the reference should be seen well by this many chosen views, the best half of NUM_VIEWS that the
# sweep's cost keeps per pixel (Kang et al. 2001, sweep.py).
VIEW_COVERAGE_PER_POINT = 2
VIEW_COVERAGE = True
# The points scored for the views include the ground plane (stvo_map.mvs.planes) where it is nearer
# than the BA depth or the BA depth has none (the near road of driving sequences).
VIEW_GROUND = True
# Source views per keyframe (MVSNet evaluates with N = 5: the reference plus 4 sources).
NUM_VIEWS = 4
# Points of the reference keyframe used for the score (a sub-sampled grid of its BA depth).
VIEW_SCORE_POINTS = 1024
# A source view must see at least this fraction of those points in front of it and inside its
# image (below that the planes would mostly project outside it).
MIN_VIEW_OVERLAP = 0.2

# --- plane sweep --------------------------------------------------------------------------------
# Fronto-parallel planes, uniform in inverse depth (Collins 1996; Gallup et al. CVPR 2007: uniform
# disparity steps give uniform image-space steps).
NUM_PLANES = 64
# Depth range: the BA depth's [DEPTH_PERCENTILE_LO, 100 - DEPTH_PERCENTILE_LO] percentiles, the
# near end divided by DEPTH_NEAR_MARGIN and the far end multiplied by DEPTH_RANGE_MARGIN: the
# 1/8-resolution BA depth blurs thin near structures into the background (near surfaces are where
# it errs most; on TartanAir P000 its 1st percentile was 2-5 x the true nearest depth).
DEPTH_PERCENTILE_LO = 1.0
DEPTH_NEAR_MARGIN = 4.0
DEPTH_RANGE_MARGIN = 2.0
# ZNCC window radius in pixels: 7 x 7 windows (COLMAP's PatchMatch default is window_radius 5 at
# full resolution; 320x240 keyframes are half of that or less).
NCC_RADIUS = 3
# Windows whose grey-level standard deviation is below this (grey levels of 255) carry no evidence:
# 8-bit quantisation plus sensor noise is ~1-2 levels, so ZNCC there correlates noise.
MIN_TEXTURE_STD = 2.0 / 255.0
# Cost of a plane no source view sees at a pixel: 1 - ZNCC of uncorrelated patches.
UNSEEN_COST = 1.0
# Guided-filter cost aggregation (He et al. 2010; Hosni et al. TPAMI 2013, cost-volume filtering):
# radius and regularisation eps (Hosni: r = 9, eps = 1e-4 on [0, 1] intensities at ~450x375; the
# ZNCC window already aggregates 7 x 7, so a smaller box).
GUIDED_RADIUS = 4
GUIDED_EPS = 1e-4
# Coarse-to-fine (the cascade of CasMVSNet, Gu et al. CVPR 2020, with plane sweeps): the planes are
# swept at half resolution (a quarter of the pixels), then every full-resolution pixel searches
# 2 FINE_BAND + 1 hypotheses FINE_STEP coarse plane steps apart around the up-sampled coarse
# inverse depth: +-2 coarse steps, the error of a coarse winner off by one plane plus the
# bilinear up-sampling, at twice the coarse sampling density (one plane step at half resolution
# is half the image motion of one at full resolution).
COARSE_TO_FINE = True
FINE_BAND = 4
FINE_STEP = 0.5
# Images smaller than 2 x this a side are swept at full resolution only (the half-resolution
# image must still hold a few ZNCC windows).
MIN_COARSE_SIZE = 32
# Sweep planes along the ground as well (Gallup et al., CVPR 2007, multiple sweeping directions;
# the ground from the gravity of an upright capture, else the BA depth's dominant slanted plane:
# stvo_map.mvs.planes): a road or floor seen at a grazing angle is sheared between views and
# fronto-parallel windows do not match on it.
SLANTED_SWEEP = True
# Planes of that second family, as a fraction of NUM_PLANES, spaced as the fronto-parallel ones
# (at the family's median ray) and centred on the ground's height: half of them reach +-16 plane
# steps around it, half as many hypotheses as the full sweep (the ground planes were 0.22 of 0.93
# CPU s per 320x240 keyframe with as many planes as the fronto-parallel sweep).
FAMILY_PLANE_FRACTION = 0.5
# Planes swept per chunk (bounds the memory of the warped images: V x chunk x H x W floats).
PLANE_CHUNK = 16

# --- confidence ---------------------------------------------------------------------------------
# Pixels whose best aggregated ZNCC is below this are unreliable (COLMAP filter_min_ncc = 0.1).
MIN_NCC = 0.1
# Peak-ratio confidence (Hu & Mordohai TPAMI 2012): the second minimum is searched outside this many
# planes around the best one (its own basin).
PEAK_EXCLUDE = 2

# --- geometric consistency (MVSNet / COLMAP: reprojection error and relative depth error) -------
GEO_MAX_REPROJ_PX = 1.0  # MVSNet: forward-backward reprojection error < 1 pixel
GEO_MAX_REL_DEPTH = 0.01  # MVSNet: relative depth difference < 1 %
# Views that must confirm a pixel. COLMAP's filter_min_num_consistent is 2 with ~20 source images;
# with NUM_VIEWS sources of a sparse keyframe set a surface is often in only one of them, and
# fusion's own consistency filter asks for 2 agreeing keyframes again.
GEO_MIN_VIEWS = 1

# Agreeing neighbour keyframes that fusion's consistency filter asks of MVS depth (``fuse --depth
# mvs`` without --min-views): the MVS stage has already cross-checked its confident pixels against
# its source views (GEO_MIN_VIEWS), so one more agreeing keyframe is the same evidence that
# fusion's default of 2 (MIN_CONSISTENT, made for the single-view BA depth) asks for.
FUSION_MIN_CONSISTENT = 1

# --- edge-aware depth filter -------------------------------------------------------------------
# Neighbours whose inverse depth differs by more than this (relative) are on the other side of a
# depth edge and are not averaged (a range test of a joint bilateral filter).
EDGE_REL_TOL = 0.05
# A pixel is a flying pixel when the second difference of inverse depth across it (exactly 0 on
# any plane, at any angle) exceeds this fraction of its inverse depth in some direction.
FLYING_REL_TOL = 0.1



@dataclass
class MVSConfig:
    """Settings of :func:`stvo_map.mvs.refine_keyframe_depths` (see the constants for origins).

    Attributes:
        num_views: source keyframes per keyframe.
        view_coverage: choose them greedily for coverage (False: the best by total score).
        view_ground: score the ground plane's points too (with ``view_coverage``).
        num_planes: depth hypotheses (uniform in inverse depth).
        depth_margin, near_margin: the BA depth range is widened by these factors (far, near).
        ncc_radius: ZNCC window radius (pixels).
        min_texture_std: windows with a lower grey std have no evidence (confidence 0).
        guided_radius, guided_eps: guided-filter aggregation (radius 0: none).
        plane_chunk: planes per chunk (memory bound).
        coarse_to_fine: sweep at half resolution, then a narrow band at full resolution.
        slanted_sweep: also sweep planes along the ground (or the dominant slanted plane).
        min_ncc: minimum best ZNCC.
        geo_max_reproj_px, geo_max_rel_depth, geo_min_views: geometric consistency test.
        edge_rel_tol, flying_rel_tol: edge-aware filter.
        fill: fill pixels without evidence (interpolation, then the BA prior; :mod:`.prior`).
        device: torch device (None: CUDA when present).
        progress: tqdm bar per keyframe.
    """

    num_views: int = NUM_VIEWS
    view_coverage: bool = VIEW_COVERAGE
    view_ground: bool = VIEW_GROUND
    num_planes: int = NUM_PLANES
    depth_margin: float = DEPTH_RANGE_MARGIN
    near_margin: float = DEPTH_NEAR_MARGIN
    ncc_radius: int = NCC_RADIUS
    min_texture_std: float = MIN_TEXTURE_STD
    guided_radius: int = GUIDED_RADIUS
    guided_eps: float = GUIDED_EPS
    plane_chunk: int = PLANE_CHUNK
    coarse_to_fine: bool = COARSE_TO_FINE
    slanted_sweep: bool = SLANTED_SWEEP
    min_ncc: float = MIN_NCC
    geo_max_reproj_px: float = GEO_MAX_REPROJ_PX
    geo_max_rel_depth: float = GEO_MAX_REL_DEPTH
    geo_min_views: int = GEO_MIN_VIEWS
    edge_rel_tol: float = EDGE_REL_TOL
    flying_rel_tol: float = FLYING_REL_TOL
    fill: bool = True
    device: str | None = None
    progress: bool = True
