"""The order of an unordered image folder (``stvo-map run --order retrieval``): the images chained so
that neighbours in the chain see the same part of the scene, before the odometry, which matches each
frame against the previous ones only.

Steps:

1. SIFT with RootSIFT descriptors per image (:mod:`stvo.globalopt.features`; no depth needed).
2. Retrieval: VLAD over a vocabulary trained on the folder's own descriptors, and each image's
   ``top_k`` most similar others by faiss (:mod:`stvo.globalopt.retrieval`), as COLMAP's and hloc's
   retrieval-based matching do instead of matching every pair.
3. Verification: each retrieved pair's mutual ratio-test matches, a fundamental matrix by RANSAC
   (OpenCV; no camera needed, so the order is known before the calibration); the pair holds with
   enough inliers. The verified pairs are the edges of a view graph weighted by their inliers.
4. The connected components of that graph are the parts of the folder that can become one model;
   each is ordered as an open path of small image motion: a step from image ``a`` to ``b`` costs the
   median displacement of the pair's inlier matches over the image diagonal (what an odometry must
   follow from one frame to the next; a pair not verified costs 1, a whole diagonal), so that the
   chain goes through the nearest views rather than around them (the inlier count saturates among
   close views and does not tell them apart). The path: greedy nearest neighbour from an end of the
   longest path of the minimum spanning tree, then 2-opt and or-opt moves (Lin, 1965; Or, 1976) while
   one lowers the cost. The path is turned so that it starts at its lower-numbered end
   (an ordered folder keeps its order); components follow each other, the largest first; images in
   no verified pair come last, each alone (the odometry loses track there: reported, never dropped).

The verified pairs are handed to the global optimization as extra candidate pairs
(:func:`stvo.globalopt.stage.global_optimize` ``extra_pairs``), so that images seen from nearby but
not adjacent in the chain are tied too. The odometry tracks the frames in the chosen order; its
result is put back in the frames' own order for the run folder (:func:`in_own_order`), and the
global optimization takes it to the stream's order and back (:func:`to_stream`, :func:`to_own`).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from stvo.globalopt.features import Features, extract, match
from stvo.globalopt.retrieval import candidates, train_vocabulary, vlad
from stvo.globalopt.segments import UnionFind


@dataclass
class OrderConfig:
    """Parameters of :func:`order_frames`, with their origin."""

    # SIFT keypoints per image and Lowe's ratio: as the global optimization's (GlobalOptConfig:
    # ~1000 cover a 0.2 Mpixel working-size image; Lowe 2004's 0.8).
    max_features: int = 1000
    ratio: float = 0.8
    # VLAD vocabulary size (GlobalOptConfig.vocabulary: Jegou et al. 2010 use 16-256).
    vocabulary: int = 64
    # Images retrieved per image for verification (hloc's SfM pipelines retrieve 20 to 50 per image;
    # the fewer, the more a weak retrieval can leave an image's true neighbours out).
    top_k: int = 20
    # Fundamental-matrix RANSAC: inlier distance to the epipolar line in pixels at the working size
    # (COLMAP's two-view max_error is 4 px at full size; GlobalOptConfig.pnp_px's 3 px at ~0.2 Mpixel),
    # and confidence (OpenCV's default 0.99, raised: a missed pair breaks the chain).
    epipolar_px: float = 3.0
    ransac_confidence: float = 0.999
    # A pair holds with this many inliers (COLMAP's TwoViewGeometryOptions.min_num_inliers, 15: views
    # of little texture keep only ~100 SIFT keypoints at the working size, and their true neighbours
    # 15-30 inliers) and this share of its matches (GlobalOptConfig.min_inlier_ratio).
    min_inliers: int = 15
    min_inlier_ratio: float = 0.25

    def to_dict(self) -> dict:
        return asdict(self)


# Cost of a step between two images no verified pair links (in image diagonals: the farthest any
# match can move).
UNVERIFIED_COST = 1.0
# The cost of a verified pair is at least this (two identical images would cost 0, a tie with the
# image itself).
MIN_COST = 1e-6
# Local search: improving moves tried at most this many times the number of images (each move lowers
# the cost, so the search ends anyway; the cap bounds a pathological case).
MAX_MOVES_PER_IMAGE = 50
# Or-opt moves segments of up to this many images (Or, 1976: 1, 2 and 3).
OR_OPT_MAX_SEGMENT = 3
# A move must lower the cost by more than this (floating-point ties are no improvement).
MOVE_EPS = 1e-12


@dataclass
class FrameOrder:
    """Result of :func:`order_frames`.

    Attributes:
        order: (N,) the images' positions (0 .. N - 1, in the order given) in the chosen order.
        pairs: (P, 2) verified pairs, positions in the order given, ``i < j``.
        inliers: (P,) their fundamental-matrix inliers.
        motion: (P,) their inliers' median displacement over the image diagonal (the step's cost).
        components: lists of positions (given order), one per component in the chosen order; an image
            in no verified pair is a component of its own.
        candidates: retrieved pairs tried. seconds: per step.
    """

    order: np.ndarray
    pairs: np.ndarray
    inliers: np.ndarray
    motion: np.ndarray
    components: list[list[int]]
    candidates: int
    seconds: dict = field(default_factory=dict)

    def breaks(self) -> list[int]:
        """Positions ``k`` in the chosen order where images ``order[k - 1]`` and ``order[k]`` are no
        verified pair (the odometry is likely to lose track there)."""
        ok = {(int(i), int(j)) for i, j in self.pairs}
        o = self.order
        return [k for k in range(1, len(o)) if (min(o[k - 1], o[k]), max(o[k - 1], o[k])) not in ok]

    def record(self, names: list[str] | None = None) -> dict:
        """``run.json`` ``frame_order``: ``order`` (positions in the order given, in the chosen order),
        ``pairs`` (the verified pairs, positions in the order given), ``components`` (sizes),
        ``unmatched`` (images in no verified pair), ``breaks`` (:meth:`breaks`), ``names`` (``names``:
        the images' names in the order given, listed in the chosen order)."""
        unmatched = [c[0] for c in self.components if len(c) == 1 and not np.isin(c[0], self.pairs)]
        rec = {"method": "retrieval", "frames": int(len(self.order)), "order": self.order.tolist(),
               "candidates": self.candidates, "verified": int(len(self.pairs)), "pairs": self.pairs.tolist(),
               "components": [len(c) for c in self.components], "unmatched": [int(u) for u in unmatched],
               "breaks": self.breaks(), "seconds": {k: round(v, 4) for k, v in self.seconds.items()}}
        if names is not None:
            rec["names"] = [names[i] for i in self.order]
        return rec


def verify_fundamental(fa: Features, fb: Features, cfg: OrderConfig) -> tuple[int, float]:
    """``(inliers, median displacement in pixels of the inliers)`` of a fundamental matrix fitted
    to two images' mutual ratio-test matches; ``(0, inf)`` when the pair does not hold (fewer than
    ``min_inliers`` or ``min_inlier_ratio`` of the matches)."""
    import cv2

    m = match(fa, fb, cfg.ratio)
    if len(m) < max(cfg.min_inliers, 8):
        return 0, np.inf
    pa = np.ascontiguousarray(fa.uv[m[:, 0]], np.float64)
    pb = np.ascontiguousarray(fb.uv[m[:, 1]], np.float64)
    F, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, cfg.epipolar_px, cfg.ransac_confidence)
    if F is None or mask is None:
        return 0, np.inf
    inl = mask.ravel().astype(bool)
    n = int(inl.sum())
    if n < cfg.min_inliers or n < cfg.min_inlier_ratio * len(m):
        return 0, np.inf
    return n, float(np.median(np.linalg.norm(pb[inl] - pa[inl], axis=1)))


def _tour_cost(C: np.ndarray, p: np.ndarray) -> float:
    return float(C[p, np.roll(p, -1)].sum())


def _two_opt(C: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray | None]:
    """The best 2-opt move of the closed tour ``p``: ``(gain < 0, new tour)`` or ``(0, None)``."""
    m = len(p)
    if m < 4:
        return 0.0, None
    q = np.roll(p, -1)
    d = C[p, q]  # (m,) edge k: p[k] -> p[k+1]
    delta = C[p[:, None], p[None]] + C[q[:, None], q[None]] - d[:, None] - d[None]  # (m, m) edges i, j swapped
    delta[np.tril_indices(m, 1)] = 0.0  # i < j - 1 only
    delta[0, m - 1] = 0.0  # adjacent through the wrap
    k = int(np.argmin(delta))
    i, j = divmod(k, m)
    if delta[i, j] >= -MOVE_EPS:
        return 0.0, None
    return float(delta[i, j]), np.concatenate([p[:i + 1], p[i + 1:j + 1][::-1], p[j + 1:]])


def _or_opt(C: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray | None]:
    """The best or-opt move of the closed tour ``p`` (a run of 1..3 images moved elsewhere, either
    way round): ``(gain < 0, new tour)`` or ``(0, None)``."""
    m = len(p)
    best, best_p = -MOVE_EPS, None
    for L in range(1, min(OR_OPT_MAX_SEGMENT, m - 3) + 1):
        for s in range(m):  # segment p[s .. s+L-1] (cyclic), removed and put between p[k] and p[k+1]
            seg = np.roll(p, -s)[:L]
            rest = np.roll(p, -s)[L:]  # the tour without the segment, starting after it
            prev, nxt = rest[-1], rest[0]
            gain_remove = C[prev, nxt] - C[prev, seg[0]] - C[seg[-1], nxt]
            a, b = rest[:-1], rest[1:]  # insertion edges a -> b of the rest (not prev -> nxt: where it was)
            fwd = C[a, seg[0]] + C[seg[-1], b] - C[a, b]
            bwd = C[a, seg[-1]] + C[seg[0], b] - C[a, b]
            ins = np.minimum(fwd, bwd)
            k = int(np.argmin(ins))
            delta = gain_remove + ins[k]
            if delta < best:
                piece = seg if fwd[k] <= bwd[k] else seg[::-1]
                best, best_p = float(delta), np.concatenate([rest[:k + 1], piece, rest[k + 1:]])
    return (best, best_p) if best_p is not None else (0.0, None)


def _longest_tree_path_end(n: int, tree: list[tuple[int, int]], start: int) -> tuple[int, int]:
    """An end of the longest path (in edges) of a tree over ``0 .. n - 1`` and that path's other end
    (two breadth-first searches)."""
    adj: list[list[int]] = [[] for _ in range(n)]
    for a, b in tree:
        adj[a].append(b)
        adj[b].append(a)

    def farthest(s):
        dist = np.full(n, -1)
        dist[s], frontier = 0, [s]
        while frontier:
            nxt = []
            for u in frontier:
                for v in adj[u]:
                    if dist[v] < 0:
                        dist[v] = dist[u] + 1
                        nxt.append(v)
            frontier = nxt
        return int(np.argmax(dist))

    a = farthest(start)
    return a, farthest(a)


def order_component(D: np.ndarray) -> np.ndarray:
    """An open path through every image of one component (module docstring, step 4).

    Args:
        D: (n, n) symmetric step costs of the verified pairs (inf: not verified).
    Returns:
        (n,) the path, starting at its lower-numbered end.
    """
    n = len(D)
    if n <= 2:
        return np.arange(n)
    verified = np.isfinite(D)
    np.fill_diagonal(verified, False)
    C = np.where(verified, np.maximum(D, MIN_COST), UNVERIFIED_COST)
    np.fill_diagonal(C, 0.0)
    # minimum spanning tree of the verified pairs (Kruskal), then an end of its longest path
    iu, ju = np.nonzero(np.triu(verified, 1))
    uf, tree = UnionFind(n), []
    for e in np.argsort(C[iu, ju], kind="stable"):
        if uf.union(int(iu[e]), int(ju[e])):
            tree.append((int(iu[e]), int(ju[e])))
    start, _ = _longest_tree_path_end(n, tree, 0)
    # greedy nearest neighbour from there
    path, seen = [start], np.zeros(n, bool)
    seen[start] = True
    for _ in range(n - 1):
        c = np.where(seen, np.inf, C[path[-1]])
        nxt = int(np.argmin(c))
        path.append(nxt)
        seen[nxt] = True
    # closed tour with a dummy image (index n) that costs nothing to reach: cut there, an open path
    Cd = np.zeros((n + 1, n + 1))
    Cd[:n, :n] = C
    p = np.array([n] + path, np.int64)
    for _ in range(MAX_MOVES_PER_IMAGE * n):
        gain, q = _two_opt(Cd, p)
        if q is None:
            gain, q = _or_opt(Cd, p)
        if q is None:
            break
        p = q
    k = int(np.nonzero(p == n)[0][0])
    out = np.concatenate([p[k + 1:], p[:k]])
    return out if out[0] <= out[-1] else out[::-1]


def order_frames(images, config: OrderConfig | None = None, progress=None) -> FrameOrder:
    """Order a folder's images (module docstring).

    Args:
        images: iterable of (H, W, 3) uint8 BGR (or (H, W) grey) images, in the folder's order; each
            is read once (its features are kept: ``max_features`` x 128 float32, 0.5 MB per image).
        config: :class:`OrderConfig`.
        progress: optional ``progress(step_name, done, total)``.
    """
    cfg = config or OrderConfig()
    say = progress or (lambda *a: None)
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    feats: list[Features] = []
    H = W = 1
    for im in images:
        H, W = im.shape[:2]
        none = np.zeros((H, W), np.float32)
        feats.append(extract(im, none, none, cfg.max_features))
        say("features", len(feats), None)
    seconds["features"] = time.perf_counter() - t
    N = len(feats)

    t = time.perf_counter()
    centres = train_vocabulary([f.desc for f in feats], cfg.vocabulary)
    vec = np.stack([vlad(f.desc, centres) for f in feats]) if N else np.zeros((0, centres.size), np.float32)
    cand = [(i, j) for i, j, _ in candidates(vec, cfg.top_k, lambda i, j: True)]
    seconds["retrieval"] = time.perf_counter() - t

    t = time.perf_counter()
    Wm, Dm = np.zeros((N, N)), np.full((N, N), np.inf)
    diagonal = float(np.hypot(H, W))
    for n, (i, j) in enumerate(sorted(cand)):
        inl, disp = verify_fundamental(feats[i], feats[j], cfg)
        Wm[i, j] = Wm[j, i] = inl
        Dm[i, j] = Dm[j, i] = disp / diagonal
        say("verification", n + 1, len(cand))
    seconds["verification"] = time.perf_counter() - t

    t = time.perf_counter()
    iu, ju = np.nonzero(np.triu(Wm, 1))
    uf = UnionFind(N)
    for i, j in zip(iu, ju):
        uf.union(int(i), int(j))
    comp = uf.components() if N else np.zeros(0, np.int64)
    groups = [np.nonzero(comp == g)[0] for g in range(int(comp.max()) + 1 if N else 0)]
    groups.sort(key=lambda g: (len(g) == 1, -len(g), int(g[0])))  # largest first, lone images last
    order, components = [], []
    for g in groups:
        path = g[order_component(Dm[np.ix_(g, g)])]
        order.extend(path.tolist())
        components.append([int(v) for v in path])
    seconds["ordering"] = time.perf_counter() - t
    seconds["total"] = sum(seconds.values())
    return FrameOrder(np.array(order, np.int64), np.stack([iu, ju], 1).astype(np.int64).reshape(-1, 2),
                      Wm[iu, ju].astype(np.int64), Dm[iu, ju], components, len(cand), seconds)


def in_own_order(result, own_timestamps: np.ndarray, T_wc_vo: np.ndarray | None = None):
    """The VO's result on a reordered stream (:meth:`stvo.data.frame.FrameSource.reorder`) put back in
    the frames' own time order: ``(result, T_wc_vo)``.

    Args:
        result: a :class:`~stvo.vo.result.VOResult` over the first ``n`` frames of the stream.
        own_timestamps: (N >= n,) each stream position's own timestamp (the source's ``timestamps``).
        T_wc_vo: optional (n, 4, 4) poses in stream order (the VO's before the global optimization),
            put in the same order.
    Returns:
        the result with ``timestamps`` the frames' own, sorted, ``T_wc`` and ``is_keyframe`` with them,
        and keyframes sorted by their own time (``timestamps`` their own, ``frame_index`` their row in
        the new trajectory).
    """
    from dataclasses import replace

    n = len(result.T_wc)
    own = np.asarray(own_timestamps, np.float64)[:n]
    perm = np.argsort(own, kind="stable")
    row = np.empty(n, np.int64)
    row[perm] = np.arange(n)
    kf = result.keyframes
    kf = kf.select(np.argsort(own[kf.frame_index], kind="stable"))
    kf = replace(kf, timestamps=own[kf.frame_index], frame_index=row[kf.frame_index])
    out = replace(result, timestamps=own[perm], T_wc=np.asarray(result.T_wc)[perm],
                  is_keyframe=np.asarray(result.is_keyframe)[perm], keyframes=kf)
    return out, (None if T_wc_vo is None else np.asarray(T_wc_vo)[perm])


def stream_rows(order: np.ndarray, n: int) -> np.ndarray:
    """(n,) the row of each of the first ``n`` stream positions in the trajectory put back in the
    frames' own order (:func:`in_own_order`), from ``order`` (run.json ``frame_order`` ``order``: the
    selection positions in stream order; an image folder's own times increase with the position)."""
    o = np.asarray(order, np.int64)[:n]
    rows = np.empty(len(o), np.int64)
    rows[np.argsort(o, kind="stable")] = np.arange(len(o))
    return rows


def to_stream(keyframes, T_wc: np.ndarray, rows: np.ndarray):
    """Keyframes and poses in own time order (a run folder's) taken to the odometry's stream order:
    ``(keyframes, T_wc)``, the keyframes sorted by stream position (``frame_index``), ``T_wc`` (n, 4, 4)
    row ``i`` the pose of stream position ``i``; ``rows`` (n,) the row of each stream position
    (:func:`stream_rows`). Timestamps are kept; :func:`to_own` undoes it."""
    from dataclasses import replace

    rows = np.asarray(rows, np.int64)
    pos = np.empty(len(rows), np.int64)
    pos[rows] = np.arange(len(rows))  # stream position of each row
    kpos = pos[np.asarray(keyframes.frame_index, np.int64)]
    sel = np.argsort(kpos, kind="stable")
    return replace(keyframes.select(sel), frame_index=kpos[sel]), np.asarray(T_wc)[rows]


def to_own(keyframes, T_wc: np.ndarray, rows: np.ndarray):
    """:func:`to_stream` undone: ``(keyframes, T_wc)`` in own time order."""
    from dataclasses import replace

    rows = np.asarray(rows, np.int64)
    krow = rows[np.asarray(keyframes.frame_index, np.int64)]
    sel = np.argsort(krow, kind="stable")
    T = np.empty_like(np.asarray(T_wc))
    T[rows] = T_wc
    return replace(keyframes.select(sel), frame_index=krow[sel]), T


def stream_pairs(pairs, order, n: int) -> np.ndarray:
    """(P', 2) the verified pairs (run.json ``frame_order`` ``pairs``: selection positions) as stream
    positions, those among the first ``n`` stream frames."""
    o = np.asarray(order, np.int64)
    pos = np.full(len(o), -1, np.int64)
    pos[o[:n]] = np.arange(min(n, len(o)))
    p = pos[np.asarray(pairs, np.int64).reshape(-1, 2)]
    return p[(p >= 0).all(1)]
