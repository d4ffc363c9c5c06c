"""Descriptor matching: nearest neighbours of unit-norm descriptors, Lowe's ratio test and
the mutual nearest neighbour check.

    f0, f1 = normalized_descriptors(desc0), normalized_descriptors(desc1)
    putative = match_descriptors(f0, f1, ratio=0.8, mutual=True)     # (K, 2) int32

The RootSIFT descriptors are normalised to unit L2 and compared with float32 matrix products
(BLAS), in blocks of rows; the distance of unit vectors is ``sqrt(2 - 2 dot)``. Per row the
best and second best (the argmax, then the max once the argmax is masked: the same result as
an argpartition, without its cost) give the ratio test, and the column maxima the mutual
check. No Python loop over keypoints.
"""

from __future__ import annotations

import numpy as np

BLOCK_ROWS = 512  # rows of the descriptor similarity matrix computed at once
MATCHER = "l2-ratio-mutual-v1"


def normalized_descriptors(desc: np.ndarray) -> np.ndarray:
    """uint8 (N, 128) -> float32 rows of unit L2 norm (zero rows stay zero)."""
    f = np.asarray(desc, dtype=np.float32).reshape(-1, 128)
    norm = np.linalg.norm(f, axis=1, keepdims=True)
    return f / np.maximum(norm, 1e-12)


def nearest_two(f0: np.ndarray, f1T: np.ndarray, block: int, buffer: np.ndarray,
                column_max: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Per row of ``f0``: the column of the best similarity to ``f1T``'s columns, the best and
    the second best similarity; and, with ``column_max``, every column's best similarity.

    The similarities are computed ``block`` rows at a time into ``buffer`` (>= block x N1).
    """
    n0, n1 = len(f0), f1T.shape[1]
    flat = buffer.reshape(-1)
    best = np.empty(n0, np.int64)
    s1 = np.empty(n0, np.float32)
    s2 = np.empty(n0, np.float32)
    colmax = np.full(n1, -np.inf, np.float32) if column_max else None
    for start in range(0, n0, block):
        stop = min(start + block, n0)
        rows = np.arange(stop - start)
        sim = flat[:(stop - start) * n1].reshape(stop - start, n1)
        np.matmul(f0[start:stop], f1T, out=sim)
        j = sim.argmax(axis=1)
        best[start:stop] = j
        s1[start:stop] = sim[rows, j]
        if colmax is not None:
            np.maximum(colmax, sim.max(axis=0), out=colmax)
        sim[rows, j] = -np.inf
        s2[start:stop] = sim.max(axis=1)
    return best, s1, s2, colmax


def largest_scale(keypoints: np.ndarray, count: int) -> np.ndarray:
    """Indices of the ``count`` keypoints (N, >= 3: x, y, scale) of largest scale, largest
    first (ties in index order); all of them when there are fewer."""
    return np.argsort(-np.asarray(keypoints)[:, 2], kind="stable")[:count]


def unit_distance(similarity: np.ndarray) -> np.ndarray:
    """L2 distance of unit vectors from their dot product: ``sqrt(2 - 2 dot)``."""
    return np.sqrt(np.maximum(2.0 - 2.0 * similarity, 0.0))


def first_per_column(i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Matches (i, j) with one per column j, the first row of each (ties of the column
    maximum), in the order of ``i``."""
    _, first = np.unique(j, return_index=True)
    first.sort()
    return i[first], j[first]


def match_descriptors(f0: np.ndarray, f1: np.ndarray, ratio: float = 0.8, mutual: bool = True,
                      f1T: np.ndarray | None = None, block: int = BLOCK_ROWS,
                      buffer: np.ndarray | None = None) -> np.ndarray:
    """Putative matches (K, 2) int32 of unit-norm float32 descriptors ``f0`` (N0,128), ``f1``.

    Keeps row i's nearest neighbour j when ``d(i, j) < ratio * d(i, second nearest)`` and, with
    ``mutual``, i is also j's nearest neighbour. Rows sorted by i. ``f1T`` (f1.T contiguous)
    and ``buffer`` (>= block x N1 float32) can be passed to avoid recomputing/reallocating.
    """
    n0, n1 = len(f0), len(f1)
    if n0 == 0 or n1 < 2:
        return np.zeros((0, 2), np.int32)
    if f1T is None:
        f1T = np.ascontiguousarray(f1.T)
    block = max(1, min(block, n0))
    if buffer is None or buffer.size < block * n1:
        buffer = np.empty(block * n1, np.float32)
    best, s1, s2, colmax = nearest_two(f0, f1T, block, buffer, mutual)
    keep = unit_distance(s1) < ratio * unit_distance(s2)
    if colmax is not None:
        keep &= s1 >= colmax[best]
    i = np.flatnonzero(keep)
    j = best[i]
    if mutual and len(j):
        i, j = first_per_column(i, j)
    return np.stack([i, j], axis=1).astype(np.int32)
