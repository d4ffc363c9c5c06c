"""Similarity transforms between point sets: Umeyama's closed form and a RANSAC around it.

Used to align a model to ground truth (evaluation) and two models to each other (merging).

    s, R, t, inliers = robust_align(src, dst)      # dst ~ s * R @ src + t
"""

from __future__ import annotations

import itertools

import numpy as np


def align_similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: the (s, R, t) minimising ``sum |dst - (s R src + t)|^2`` over (N, 3) points."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    var = (a**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def robust_align(
    src: np.ndarray, dst: np.ndarray, threshold: float | None = None, seed: int = 0
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """RANSAC over 3-point similarities, then Umeyama on the inliers: (s, R, t, inlier mask).

    ``threshold`` is in dst units; by default 5% of the median distance of dst to its
    centroid. All triplets are tried when there are at most 2000, else 2000 random ones.
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    n = len(src)
    if n < 3:
        raise ValueError(f"a similarity needs at least 3 point pairs, got {n}")
    if threshold is None:
        threshold = 0.05 * float(np.median(np.linalg.norm(dst - dst.mean(0), axis=1)))
    max_samples = 2000
    if n * (n - 1) * (n - 2) // 6 <= max_samples:
        samples = list(itertools.combinations(range(n), 3))
    else:
        rng = np.random.default_rng(seed)
        samples = [rng.choice(n, 3, replace=False) for _ in range(max_samples)]

    def residuals(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.linalg.norm(dst - (s * src @ R.T + t), axis=1)

    best, best_score = np.ones(n, bool), (-1, 0.0)
    for idx in samples:
        idx = list(idx)
        r = residuals(*align_similarity(src[idx], dst[idx]))
        inl = r <= threshold
        score = (int(inl.sum()), -float(np.minimum(r, threshold).sum()))
        if score > best_score:
            best, best_score = inl, score
    if best.sum() < 3:  # nothing agrees: fall back to all points
        best = np.ones(n, bool)
    for _ in range(3):  # refit, re-select, until stable
        s, R, t = align_similarity(src[best], dst[best])
        new = residuals(s, R, t) <= threshold
        if new.sum() < 3 or np.array_equal(new, best):
            break
        best = new
    return s, R, t, best
