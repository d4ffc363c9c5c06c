"""Similarity transforms between point sets: Umeyama's closed form and a RANSAC around it.

Used to align a model to ground truth (evaluation) and two models to each other (merging).

    s, R, t, inliers = robust_align(src, dst)      # dst ~ s * R @ src + t
"""

from __future__ import annotations

import itertools
import math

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


def _similarities(src: np.ndarray, dst: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`align_similarity` of many small sets at once: src, dst (S, N, 3) -> s (S,),
    R (S, 3, 3), t (S, 3)."""
    mu_s, mu_d = src.mean(1), dst.mean(1)
    a, b = src - mu_s[:, None], dst - mu_d[:, None]
    U, S, Vt = np.linalg.svd(np.einsum("sni,snj->sij", b, a) / src.shape[1])
    sign = np.sign(np.linalg.det(U @ Vt))
    sign[sign == 0] = 1.0
    D = np.ones((len(src), 3))
    D[:, 2] = sign
    R = (U * D[:, None, :]) @ Vt
    var = (a**2).sum(axis=(1, 2)) / src.shape[1]
    scale = np.where(var > 0, (S * D).sum(1) / np.where(var > 0, var, 1.0), 1.0)
    return scale, R, mu_d - scale[:, None] * np.einsum("sij,sj->si", R, mu_s)


def _needed_samples(inlier_ratio: float, confidence: float) -> float:
    """Samples of 3 that include an all-inlier one with ``confidence``."""
    p_good = inlier_ratio**3
    if p_good >= 1.0:
        return 1.0
    return math.log(1.0 - confidence) / math.log1p(-p_good)


def robust_align(
    src: np.ndarray, dst: np.ndarray, threshold: float | None = None, seed: int = 0,
    confidence: float = 0.9999,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """RANSAC over 3-point similarities, then Umeyama on the inliers: (s, R, t, inlier mask).

    ``threshold`` is in dst units; by default 5% of the median distance of dst to its
    centroid. All triplets are tried when there are at most 2000; else random ones, until
    they include an all-inlier triplet with ``confidence`` at the best inlier ratio so far
    (at most 2000).
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    n = len(src)
    if n < 3:
        raise ValueError(f"a similarity needs at least 3 point pairs, got {n}")
    if threshold is None:
        threshold = 0.05 * float(np.median(np.linalg.norm(dst - dst.mean(0), axis=1)))
    max_samples = 2000
    exhaustive = n * (n - 1) * (n - 2) // 6 <= max_samples
    if exhaustive:
        samples = np.array(list(itertools.combinations(range(n), 3)), np.int64)
    else:
        rng = np.random.default_rng(seed)
        samples = np.array([rng.choice(n, 3, replace=False) for _ in range(max_samples)])

    def residuals(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.linalg.norm(dst - (s * src @ R.T + t), axis=1)

    # Samples scored in blocks (residuals n x block x 3), until enough were tried: the most
    # inliers, then the least truncated residual sum; the first sample on a tie.
    best, best_score = np.ones(n, bool), (-1, 0.0)
    block = max(1, min(64, 2**20 // (3 * n)))
    for start in range(0, len(samples), block):
        if not exhaustive and best_score[0] > 0 and start >= _needed_samples(
                best_score[0] / n, confidence):
            break
        idx = samples[start:start + block]
        s, R, t = _similarities(src[idx], dst[idx])
        rotated = (src @ R.reshape(-1, 3).T).reshape(n, len(idx), 3)  # one GEMM: (n, S, 3)
        r = np.linalg.norm(dst[:, None] - (s[:, None] * rotated + t), axis=2).T
        inl = r <= threshold
        counts, truncated = inl.sum(1), -np.minimum(r, threshold).sum(1)
        top = np.flatnonzero(counts == counts.max())
        k = top[np.argmax(truncated[top])]
        if (int(counts[k]), float(truncated[k])) > best_score:
            best, best_score = inl[k], (int(counts[k]), float(truncated[k]))
    if best.sum() < 3:  # nothing agrees: fall back to all points
        best = np.ones(n, bool)
    for _ in range(3):  # refit, re-select, until stable
        s, R, t = align_similarity(src[best], dst[best])
        new = residuals(s, R, t) <= threshold
        if new.sum() < 3 or np.array_equal(new, best):
            break
        best = new
    return s, R, t, best
