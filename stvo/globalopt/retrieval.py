"""Image retrieval over the keyframes: VLAD global descriptors indexed with faiss.

VLAD (Jegou et al., "Aggregating local descriptors into a compact image representation", CVPR
2010): a k-means vocabulary of the local descriptors; per image, the sum of each descriptor's
residual to its nearest centre, per centre; intra-normalised (Arandjelovic & Zisserman, "All about
VLAD", CVPR 2013), signed square root, L2-normalised. The vocabulary is trained at run time on the
run's own keyframes (faiss k-means), so nothing is shipped and any scene works. The index is an
exact inner-product index (``faiss.IndexFlatIP``: cosine similarity of the unit descriptors).
"""
from __future__ import annotations

from contextlib import contextmanager

import numpy as np

from stvo.globalopt.config import KMEANS_ITERATIONS, KMEANS_SEED, VOCAB_POINTS_PER_CENTROID


@contextmanager
def _one_thread():
    """faiss on one OpenMP thread: the vocabulary and the index are small (well under a second on
    one core), and on a busy machine OpenMP's waiting threads made k-means 10 times slower (0.7 s on
    one thread, 7.6 s on two, 11,000 descriptors, 64 centres, load 20 on 2 cores)."""
    import faiss

    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)


def train_vocabulary(descriptors: list[np.ndarray], k: int) -> np.ndarray:
    """k-means centres ``(k', 128)`` float32 of the stacked descriptors (k' <= k: at least
    :data:`VOCAB_POINTS_PER_CENTROID` descriptors per centre; at least 1)."""
    import faiss

    X = np.ascontiguousarray(np.concatenate([d for d in descriptors if len(d)] or [np.zeros((0, 128), np.float32)]),
                             dtype=np.float32)
    if len(X) == 0:
        return np.zeros((1, 128), np.float32)
    k = int(max(1, min(k, len(X) // VOCAB_POINTS_PER_CENTROID)))
    km = faiss.Kmeans(X.shape[1], k, niter=KMEANS_ITERATIONS, seed=KMEANS_SEED, verbose=False)
    with _one_thread():
        km.train(X)
    return np.ascontiguousarray(km.centroids, dtype=np.float32)


def vlad(desc: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """One image's VLAD vector ``(k * D,)`` float32 (unit norm; zeros without descriptors)."""
    k, D = centres.shape
    if len(desc) == 0:
        return np.zeros(k * D, np.float32)
    d2 = (desc ** 2).sum(1)[:, None] - 2.0 * desc @ centres.T + (centres ** 2).sum(1)[None]
    a = np.argmin(d2, 1)
    v = np.zeros((k, D), np.float64)
    np.add.at(v, a, desc - centres[a])
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)  # intra-normalisation
    v = np.sign(v) * np.sqrt(np.abs(v))  # signed square root (power normalisation, alpha 0.5)
    v = v.ravel()
    return (v / max(np.linalg.norm(v), 1e-12)).astype(np.float32)


def candidates(vectors: np.ndarray, top_k: int, allowed) -> list[tuple[int, int, float]]:
    """Retrieval: for every keyframe its ``top_k`` most similar others that ``allowed(i, j)`` lets
    through (searched among the ``top_k`` + excluded ones). Returns unique pairs ``(i, j, similarity)``
    with ``i < j``, most similar first.

    Args:
        vectors: (K, D) unit global descriptors.
        allowed: ``allowed(i, j) -> bool`` (e.g. not temporal neighbours).
    """
    import faiss

    K = len(vectors)
    if K < 2:
        return []
    index = faiss.IndexFlatIP(vectors.shape[1])
    with _one_thread():
        index.add(np.ascontiguousarray(vectors, np.float32))
        sim, nn = index.search(np.ascontiguousarray(vectors, np.float32), K)  # K is small: every neighbour
    pairs: dict[tuple[int, int], float] = {}
    for i in range(K):
        taken = 0
        for s, j in zip(sim[i], nn[i]):
            if j < 0 or j == i or not allowed(i, int(j)):
                continue
            key = (min(i, int(j)), max(i, int(j)))
            pairs[key] = max(pairs.get(key, -1.0), float(s))
            taken += 1
            if taken >= top_k:
                break
    return sorted(((i, j, s) for (i, j), s in pairs.items()), key=lambda p: -p[2])
