"""The global-optimization stage: VO keyframes and trajectory in, corrected ones out.

Steps (package docstring): features per keyframe, VLAD retrieval of candidate pairs (not temporal
neighbours of one segment; across a cut every pair is a candidate, and the keyframes on both sides
of each cut are always tried), geometric verification, segments placed by their relocalization
edges, the Sim(3) pose graph, the optional global bundle adjustment, then the keyframes take the
optimised poses (their inverse depths divided by the node's scale) and every ordinary frame keeps
its VO pose relative to its reference keyframe (the last keyframe at or before it in its segment,
else the first after it).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from stvo.globalopt import sim3
from stvo.globalopt.config import GlobalOptConfig
from stvo.globalopt.features import extract, parallel_map
from stvo.globalopt.pose_graph import Edge, optimize
from stvo.globalopt.retrieval import candidates, train_vocabulary, vlad
from stvo.globalopt.segments import UnionFind, segment_of
from stvo.globalopt.verify import PairEstimate, verify_pair

# Keyframes on each side of a cut that are always tried against each other (besides retrieval).
CUT_NEIGHBOURS = 2


@dataclass
class GlobalOptResult:
    """Output of :func:`global_optimize`.

    Attributes:
        keyframes: the corrected :class:`~stvo.vo.keyframe_set.KeyframeSet` (poses, inverse depths).
        T_wc: (N, 4, 4) camera-to-world pose of every frame.
        record: ``run.json`` ``global_opt`` (seconds, counts, segments, verified edges).
        warnings: what the user should know (segments left apart).
    """

    keyframes: object
    T_wc: np.ndarray
    record: dict
    warnings: list[str] = field(default_factory=list)


def _odometry_sigmas(cfg: GlobalOptConfig, step: float) -> np.ndarray:
    r, t, s = cfg.odometry_sigma_rot, cfg.odometry_sigma_trans * step, cfg.odometry_sigma_scale
    return np.array([r, r, r, t, t, t, s], np.float64)


def _place_segments(X: np.ndarray, seg: np.ndarray, pairs: list[PairEstimate]):
    """Initial guess: each segment linked to an earlier-placed one moved rigidly (a similarity) so
    that its strongest such edge holds exactly. Returns ``(X, UnionFind over segments)``."""
    n_seg = int(seg.max()) + 1 if len(seg) else 0
    uf = UnionFind(n_seg)
    X = X.copy()
    for g in range(1, n_seg):
        links = [p for p in pairs if (seg[p.i] == g) != (seg[p.j] == g) and max(seg[p.i], seg[p.j]) == g]
        if not links:
            continue
        best = max(links, key=lambda p: p.inliers)
        a, b = (best.i, best.j) if seg[best.i] < g else (best.j, best.i)  # a earlier, b in g
        S_ab = sim3.inverse(best.S_ji) if a == best.i else best.S_ji  # b's points -> a's points
        C = X[a] @ S_ab @ sim3.inverse(X[b])  # world correction of segment g
        X[seg == g] = C @ X[seg == g]
        for p in links:
            uf.union(int(seg[p.i]), int(seg[p.j]))
    return X, uf


def _reference_keyframes(n_frames: int, frame_index: np.ndarray, frame_seg: np.ndarray, kf_seg: np.ndarray) -> np.ndarray:
    """(N,) the reference keyframe of every frame (class docstring)."""
    ref = np.empty(n_frames, np.int64)
    order = np.argsort(frame_index, kind="stable")
    fi = frame_index[order]
    for f in range(n_frames):
        same = order[kf_seg[order] == frame_seg[f]]
        if len(same) == 0:  # a segment without keyframes: the last keyframe before it (or the first)
            ref[f] = order[max(int(np.searchsorted(fi, f, side="right")) - 1, 0)]
            continue
        before = same[frame_index[same] <= f]
        ref[f] = before[-1] if len(before) else same[0]
    return ref


def carry_frames(T_wc: np.ndarray, fidx: np.ndarray, cuts: np.ndarray, new_T: np.ndarray, s_kf: np.ndarray) -> np.ndarray:
    """(N, 4, 4) every frame's corrected pose: its VO pose relative to its reference keyframe
    (:func:`_reference_keyframes`), the translation in that keyframe's corrected units (``s_kf``).
    A frame between two keyframes ``a < b`` of its segment takes the two keyframes' predictions
    blended by its place between them (rotations along the geodesic, translations linearly), its
    relative translations scaled as the step from ``a`` to ``b`` was (corrected over VO length), so
    the correction changes smoothly from one keyframe to the next instead of jumping at each.

    ``T_wc`` (N, 4, 4) the VO's poses, ``fidx`` (K,) the keyframes' frames, ``new_T`` (K, 4, 4)
    their corrected poses, ``s_kf`` (K,) their scales."""
    from scipy.spatial.transform import Rotation

    N, K = len(T_wc), len(fidx)
    kf_raw = np.searchsorted(cuts, fidx, side="right")
    f_raw = np.searchsorted(cuts, np.arange(N), side="right")
    ref = _reference_keyframes(N, fidx, f_raw, kf_raw)

    def predict(k, scale):  # (N, 4, 4) each frame posed from keyframe k[n], translations times scale (N,)
        rel = np.einsum("nij,njk->nik", sim3.inverse(T_wc[fidx][k]), T_wc)
        rel[:, :3, 3] *= scale[:, None]
        return np.einsum("nij,njk->nik", new_T[k], rel)

    out = predict(ref, s_kf[ref])
    n = np.arange(N)
    nxt = np.minimum(np.searchsorted(fidx, n, side="right"), K - 1)
    between = (fidx[ref] < n) & (fidx[nxt] > n) & (kf_raw[nxt] == f_raw) & (kf_raw[ref] == f_raw)
    if between.any():
        a_k, b_k = ref[between], nxt[between]
        vo_step = np.linalg.norm(T_wc[fidx[b_k], :3, 3] - T_wc[fidx[a_k], :3, 3], axis=1)
        new_step = np.linalg.norm(new_T[b_k, :3, 3] - new_T[a_k, :3, 3], axis=1)
        scale = np.where(vo_step > 0, new_step / np.where(vo_step > 0, vo_step, 1.0), s_kf[a_k])
        full = np.ones(N)
        full[between] = scale
        a = predict(ref, full)[between]
        b = predict(nxt, full)[between]
        w = ((n - fidx[ref]) / np.maximum(fidx[nxt] - fidx[ref], 1))[between]
        dR = np.einsum("nji,njk->nik", a[:, :3, :3], b[:, :3, :3])  # a's rotation to b's
        step = Rotation.from_rotvec(Rotation.from_matrix(dR).as_rotvec() * w[:, None]).as_matrix()
        a[:, :3, :3] = a[:, :3, :3] @ step
        a[:, :3, 3] = (1.0 - w)[:, None] * a[:, :3, 3] + w[:, None] * b[:, :3, 3]
        out[between] = a
    out[fidx] = new_T
    return out


def stream_source_index(frame_index: np.ndarray, source_index: np.ndarray, n_frames: int) -> np.ndarray | None:
    """(N,) the raw input frame number of every tracked frame, from the keyframes' ``frame_index``
    (K,) and ``source_index`` (K,) when they lie on one line ``source = a + stride * frame`` (a
    start and a stride, as ``run --start --stride`` select); None when they do not (a stream in
    another order than the input's, ``--order retrieval``) or there is a single keyframe."""
    f = np.asarray(frame_index, np.int64)
    s = np.asarray(source_index, np.int64)
    if len(f) < 2 or f[-1] == f[0]:
        return None
    stride = (s[-1] - s[0]) // (f[-1] - f[0])
    a = s[0] - stride * f[0]
    if stride < 1 or not np.array_equal(a + stride * f, s):
        return None
    return a + stride * np.arange(n_frames, dtype=np.int64)


def ba_frame_selection(fidx: np.ndarray, n_frames: int, cuts: np.ndarray, per_gap: int) -> np.ndarray:
    """(M,) the ordinary frames the BA takes (stream indices, increasing): in each span of a segment
    between two keyframes (or before its first / after its last keyframe) at most ``per_gap``
    frames, evenly spaced (the ones that split the span into ``per_gap + 1`` equal parts)."""
    fidx = np.asarray(fidx, np.int64)
    if per_gap <= 0:
        return np.zeros(0, np.int64)
    others = np.setdiff1d(np.arange(n_frames), fidx)
    seg = np.searchsorted(cuts, others, side="right")
    span = np.searchsorted(fidx, others, side="right")  # the keyframes before each frame
    key = seg * (len(fidx) + 1) + span
    out = []
    for k in np.unique(key):
        members = others[key == k]
        n = min(per_gap, len(members))
        out.append(members[(np.arange(1, n + 1) * len(members)) // (n + 1)])
    return np.sort(np.concatenate(out)) if out else np.zeros(0, np.int64)


def _ba_inputs(keyframes, T_wc: np.ndarray, cuts: np.ndarray, new_T: np.ndarray, s_kf: np.ndarray, frames,
               cfg: GlobalOptConfig):
    """The global BA's images: ``(BAFrames of the keyframes or None, OtherFrames or None, (M,) the
    ordinary frames' stream indices)``. The ordinary frames come when ``cfg.ba_all_frames``, the
    input's frames can be read (``frames``) and every frame's raw number is known
    (:func:`stream_source_index`); their poses the pose graph's keyframes carried to them
    (:func:`carry_frames`)."""
    from stvo.globalopt.bundle import BAFrames
    from stvo.globalopt.register import OtherFrames

    none = np.zeros(0, np.int64)
    if frames is None:
        return None, None, none
    fidx = np.asarray(keyframes.frame_index, np.int64)
    N = len(T_wc)
    source = stream_source_index(fidx, keyframes.source_index, N) if cfg.ba_all_frames else None
    if source is None or N == len(fidx):
        return frames(keyframes.source_index), None, none
    raw_kf = np.searchsorted(cuts, fidx, side="right")  # the VO's segments: no chain crosses a lost frame
    idx = ba_frame_selection(fidx, N, cuts, cfg.ba_frames_per_gap)
    if len(idx) == 0:
        return frames(keyframes.source_index), None, none
    raw_fr = np.searchsorted(cuts, idx, side="right")
    allf = frames(np.concatenate([keyframes.source_index, source[idx]]))
    K = len(fidx)
    carried = carry_frames(T_wc, fidx, cuts, new_T, s_kf)[idx]
    others = OtherFrames(allf.images[K:], carried, idx, raw_fr, raw_kf)
    return BAFrames(allf.images[:K], allf.intrinsics), others, idx


def revisit_pairs(X: np.ndarray, seg: np.ndarray, cfg: GlobalOptConfig) -> np.ndarray:
    """(K, K) bool: the keyframe pairs that may be loops (:class:`GlobalOptConfig` ``temporal_exclude``,
    ``revisit_path_ratio``, ``max_view_angle_deg``; ``X`` (K, 4, 4) camera-to-world) or relocalizations (different
    segments)."""
    K = len(X)
    c = X[:, :3, 3]
    step = np.linalg.norm(np.diff(c, axis=0), axis=1)
    R = sim3.rotation(X)
    cum_p = np.concatenate([[0.0], np.cumsum(step)])
    path = np.abs(cum_p[:, None] - cum_p[None])
    dist = np.linalg.norm(c[:, None] - c[None], axis=2)
    direct = sim3.angle_deg(np.einsum("aji,bjk->abik", R, R))  # (K, K) angle of R_a^T R_b
    idx = np.arange(K)
    far = np.abs(idx[:, None] - idx[None]) >= cfg.temporal_exclude
    revisit = path > cfg.revisit_path_ratio * dist
    return (seg[:, None] != seg[None]) | (far & revisit & (direct <= cfg.max_view_angle_deg))


def extra_keyframe_pairs(frame_index: np.ndarray, pairs: np.ndarray | None, min_apart: int) -> set[tuple[int, int]]:
    """Keyframe pairs ``(a, b)``, ``a < b``, of given frame pairs ``(P, 2)`` (tracked-stream indices):
    each frame taken by its nearest keyframe in the stream; pairs fewer than ``min_apart`` keyframes
    apart are left out (the VO's window measures them already)."""
    if pairs is None or len(pairs) == 0 or len(frame_index) == 0:
        return set()
    f = np.asarray(frame_index, np.int64)
    p = np.asarray(pairs, np.int64).reshape(-1, 2)
    k = np.searchsorted(f, p)  # (P, 2) the first keyframe at or after each frame
    lo, hi = np.clip(k - 1, 0, len(f) - 1), np.clip(k, 0, len(f) - 1)
    near = np.where(np.abs(f[lo] - p) <= np.abs(f[hi] - p), lo, hi)
    a, b = near.min(1), near.max(1)
    keep = b - a >= min_apart
    return set(zip(a[keep].tolist(), b[keep].tolist()))


def global_optimize(keyframes, T_wc: np.ndarray, cuts: np.ndarray | None = None,
                    config: GlobalOptConfig | None = None, progress=None,
                    extra_pairs: np.ndarray | None = None, frames=None, refine_focal: bool = False) -> GlobalOptResult:
    """Loop closure, relocalization and global optimization of one VO run.

    Args:
        keyframes: the VO's :class:`~stvo.vo.keyframe_set.KeyframeSet`.
        T_wc: (N, 4, 4) camera-to-world pose of every tracked frame (``keyframes.frame_index`` index it).
        cuts: tracked-stream indices of the lost frames (:func:`stvo.globalopt.segments.cut_frames`).
        config: :class:`GlobalOptConfig`.
        progress: optional ``progress(step_name, done, total)`` callback.
        extra_pairs: (P, 2) frame pairs (tracked-stream indices) known to see the same scene (an
            image folder's verified pairs, :mod:`stvo.globalopt.ordering`): their keyframes are
            candidates whatever the VO's poses say (:func:`extra_keyframe_pairs`, at least
            ``temporal_exclude`` keyframes apart).
        frames: ``frames(source_index (K,)) -> stvo.globalopt.bundle.BAFrames``: the keyframes' frames
            at the bundle adjustment's size (``GlobalOptConfig.ba_pixels``), asked for only when the
            BA runs; None: the BA measures on the keyframes' own images.
        refine_focal: the BA refines the focal length (a calibration that was estimated, not given);
            the keyframes' intrinsics then take it.
    Returns:
        :class:`GlobalOptResult` (when there is nothing to do, the inputs unchanged).
    """
    cfg = config or GlobalOptConfig()
    t0 = time.perf_counter()
    T_wc = np.asarray(T_wc, np.float64)
    cuts = np.zeros(0, np.int64) if cuts is None else np.asarray(cuts, np.int64)
    K, N = len(keyframes), len(T_wc)
    fidx = np.asarray(keyframes.frame_index, np.int64)
    seg = segment_of(fidx, cuts)
    n_seg = int(seg.max()) + 1
    seconds: dict[str, float] = {}
    record = {"keyframes": K, "frames": N, "cuts": cuts.tolist(), "segments_vo": n_seg}
    say = progress or (lambda *a: None)

    X0 = T_wc[fidx].copy()  # (K, 4, 4) camera-to-world, scale 1
    eligible = revisit_pairs(X0, seg, cfg)
    record["eligible_pairs"] = int(np.triu(eligible, 1).sum())
    extra = extra_keyframe_pairs(fidx, extra_pairs, cfg.temporal_exclude)
    if extra_pairs is not None:
        record["extra_pairs"] = len(extra)
    if not eligible.any() and not extra:  # no revisit, no cut: nothing to close
        record.update({"seconds": {"total": round(time.perf_counter() - t0, 4)}, "candidates": 0, "verified": 0,
                       "loops": 0, "relocalizations": 0, "rejected": 0, "segments": 1, "merged": 0,
                       "segment_spans": [{"keyframes": K, "first_frame": int(fidx.min()), "last_frame": int(fidx.max())}],
                       "edges": [], "bundle_adjustment": None})
        return GlobalOptResult(keyframes, T_wc.copy(), record, [])

    t = time.perf_counter()
    feats = parallel_map(lambda k: extract(keyframes.images[k], keyframes.disps_up[k], keyframes.confidence[k],
                                           cfg.max_features, cfg.min_depth_confidence), list(range(K)))
    say("features", K, K)
    seconds["features"] = time.perf_counter() - t

    t = time.perf_counter()
    centres = train_vocabulary([f.desc for f in feats], cfg.vocabulary)
    vec = np.stack([vlad(f.desc, centres) for f in feats])
    cand = {(i, j): s for i, j, s in candidates(vec, cfg.top_k, lambda i, j: bool(eligible[i, j]))}
    for c in cuts:  # the keyframes on both sides of each cut
        before = np.nonzero(fidx < c)[0][-CUT_NEIGHBOURS:]
        after = np.nonzero(fidx >= c)[0][:CUT_NEIGHBOURS]
        for i in before:
            for j in after:
                if seg[i] != seg[j]:
                    cand.setdefault((int(i), int(j)), float(vec[i] @ vec[j]))
    for i, j in extra:
        cand.setdefault((i, j), float(vec[i] @ vec[j]))
    seconds["retrieval"] = time.perf_counter() - t
    record["vocabulary"] = int(len(centres))
    record["candidates"] = len(cand)

    t = time.perf_counter()
    size = keyframes.image_size
    pairs: list[PairEstimate] = []
    for n, (i, j) in enumerate(sorted(cand)):
        p = verify_pair(i, j, feats[i], feats[j], keyframes.intrinsics[i], keyframes.intrinsics[j], size, cfg)
        if p is not None:
            pairs.append(p)
        say("verification", n + 1, len(cand))
    seconds["verification"] = time.perf_counter() - t

    t = time.perf_counter()
    steps = np.linalg.norm(np.diff(X0[:, :3, 3], axis=0), axis=1)
    step = float(np.median(steps[steps > 0])) if np.any(steps > 0) else 1.0
    sig = _odometry_sigmas(cfg, step)
    edges: list[Edge] = []
    for k in range(K - 1):
        S = sim3.inverse(X0[k]) @ X0[k + 1]
        cut = seg[k] != seg[k + 1]
        edges.append(Edge(k, k + 1, S, sig * (cfg.break_sigma_factor if cut else 1.0),
                          "break" if cut else "odometry"))
    loop_start = len(edges)
    for p in pairs:
        loop_sig = sig * cfg.loop_sigma_factor
        loop_sig[6] = cfg.loop_sigma_scale
        edges.append(Edge(p.i, p.j, sim3.inverse(p.S_ji), loop_sig, "loop"))
    X_init, uf = _place_segments(X0, seg, pairs)
    if len(pairs):
        res = optimize(X_init, edges, cfg.max_loop_chi2)
        X = res.X
        kept = [pairs[n - loop_start] for n in res.kept]
        removed = [pairs[n - loop_start] for n in res.removed]
        graph_error = res.error
    else:
        X, kept, removed, graph_error = X_init, [], [], (0.0, 0.0)
    seconds["pose_graph"] = time.perf_counter() - t
    uf = UnionFind(n_seg)  # the segments joined by the edges that were kept
    for p in kept:
        uf.union(int(seg[p.i]), int(seg[p.j]))
    comp = uf.components()

    new_T = X.copy()
    s_kf = sim3.scale(X)
    new_T[:, :3, :3] = sim3.rotation(X)
    ba_record, focal_ratio, ba = None, 1.0, None
    if cfg.bundle_adjust and kept:
        from stvo.globalopt.bundle import global_bundle_adjust

        t = time.perf_counter()
        ba_frames, others, other_idx = _ba_inputs(keyframes, T_wc, cuts, new_T, s_kf, frames, cfg)
        ba = global_bundle_adjust(keyframes, new_T, s_kf, comp[seg], kept, cfg, ba_frames, refine_focal, others)
        new_T, s_kf, focal_ratio, ba_record = ba.T_wc, ba.s_kf, ba.focal_ratio, ba.record
        seconds["bundle_adjustment"] = time.perf_counter() - t

    if ba is not None and ba.registered is not None and ba.registered.any():
        # the frames the BA posed carry the others as the keyframes do (their scale: the keyframe before)
        reg = other_idx[ba.registered]
        anchors = np.concatenate([fidx, reg])
        order = np.argsort(anchors, kind="stable")
        ref = np.maximum(np.searchsorted(fidx, reg, side="right") - 1, 0)
        poses = np.concatenate([new_T, ba.other_T_wc[ba.registered]])[order]
        out_T = carry_frames(T_wc, anchors[order], cuts, poses, np.concatenate([s_kf, s_kf[ref]])[order])
    else:
        out_T = carry_frames(T_wc, fidx, cuts, new_T, s_kf)

    if kept:
        intr = np.asarray(keyframes.intrinsics, np.float64).copy()
        intr[:, :2] *= focal_ratio  # the BA's refined focal length (1: not refined)
        kf = replace(keyframes, T_wc=new_T, disps=(keyframes.disps / s_kf[:, None, None]).astype(np.float32),
                     disps_up=(keyframes.disps_up / s_kf[:, None, None]).astype(np.float32), intrinsics=intr)
        if focal_ratio != 1.0:
            record["intrinsics"] = [round(float(v), 4) for v in intr[0]]
    else:  # nothing verified: the VO's poses and depths exactly as they came (no float round trip)
        kf, out_T, s_kf = keyframes, T_wc.copy(), np.ones(K)
    seconds["total"] = time.perf_counter() - t0
    n_final = int(comp.max()) + 1
    loops = [p for p in kept if seg[p.i] == seg[p.j]]
    relocs = [p for p in kept if seg[p.i] != seg[p.j]]
    spans = []
    for g in range(n_final):
        members = np.nonzero(comp[seg] == g)[0]
        spans.append({"keyframes": int(len(members)), "first_frame": int(fidx[members].min()),
                      "last_frame": int(fidx[members].max())})
    record.update({
        "seconds": {k: round(v, 4) for k, v in seconds.items()},
        "verified": len(pairs), "loops": len(loops), "relocalizations": len(relocs), "rejected": len(removed),
        "segments": n_final, "merged": n_seg - n_final, "segment_spans": spans,
        "graph_error": [round(e, 6) for e in graph_error],
        "scale_range": [round(float(s_kf.min()), 6), round(float(s_kf.max()), 6)],
        "edges": [p.record() | {"kind": "loop" if seg[p.i] == seg[p.j] else "relocalization"} for p in kept],
        "bundle_adjustment": ba_record,
    })
    warnings = []
    if n_final > 1:
        warnings.append(f"the trajectory is {n_final} segments that no verified match links (frames "
                        + ", ".join(f"{s['first_frame']}-{s['last_frame']}" for s in spans)
                        + "): their relative placement is the VO's, across a lost frame")
    return GlobalOptResult(kf, out_T, record, warnings)
