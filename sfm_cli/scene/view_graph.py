"""The view graph's wrong two-view geometries, found before any track is built.

Look-alike structure (four facades of a courtyard, the two sides of a symmetric building)
gives verified pairs between views that share no scene point: their matches fit an epipolar
geometry, but of the wrong pose. Tracks through such pairs join different walls, and the
mapper then splits the scene or bends it. Such a pair disagrees with the loops of the view
graph around it: its relative rotation does not compose with the chains of other pairs
between the same two views. So the relative rotations are averaged robustly (GLOMAP's
rotation averaging and relative-pose filter take the same view) and a pair whose rotation
the average does not reproduce within ``max_rotation_error`` is dropped.

A relative rotation needs the focal lengths. For cameras whose intrinsics are known the
verified pairs' rotations are used as they are. For cameras with only a prior (1.2 x the
image size, or EXIF) the rotations are wrong by an amount that grows with the prior's error,
and the true pairs' loops do not close either; so the rotations are recomputed under a range
of scales of the priors' focal lengths and the scale under which most of the graph agrees is
kept (a narrow field of view, insensitive to the focal, agrees under all of them).

    result = find_inconsistent_pairs(graph_inputs..., max_rotation_error=5.0)
    pairs = [p for p, keep in zip(pairs, result.kept) if keep]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import camera_models
from ..geometry.rotation_averaging import average_rotations, rotation_residuals_deg
from ..geometry.two_view import decompose_essential

# Scales of the prior focal lengths tried: 2^(k/8) for k in -8..8, from half to twice the
# prior in steps of 9 %, then halfway to the best one's neighbours.
FOCAL_SCALES = 2.0 ** (np.arange(-8, 9) / 8.0)
FINE_STEP = 2.0 ** (1 / 16)
# Scales whose cost is within this factor of the least fit as well as the best.
ALMOST_BEST = 1.05


@dataclass(frozen=True)
class PairVerdict:
    """The view graph's verdict on every verified pair."""

    kept: np.ndarray          # (P,) bool
    residual_deg: np.ndarray  # (P,) the rotation's disagreement with the average; NaN: unjudged
    focal_scale: float        # the prior cameras' focal scale under which the loops close best


def fundamental_8point(y0: np.ndarray, y1: np.ndarray) -> np.ndarray | None:
    """The rank-2 matrix F with y1^T F y0 = 0 that fits the correspondences best in the
    algebraic sense (Hartley's normalised 8-point algorithm); None with fewer than 8."""
    if len(y0) < 8:
        return None

    def normalizer(y: np.ndarray) -> np.ndarray:
        c = y.mean(axis=0)
        s = np.sqrt(2) / max(np.mean(np.linalg.norm(y - c, axis=1)), 1e-12)
        return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1]])

    T0, T1 = normalizer(y0), normalizer(y1)
    h0 = np.c_[y0, np.ones(len(y0))] @ T0.T
    h1 = np.c_[y1, np.ones(len(y1))] @ T1.T
    A = (h1[:, :, None] * h0[:, None, :]).reshape(-1, 9)
    F = np.linalg.eigh(A.T @ A)[1][:, 0].reshape(3, 3)
    U, S, Vt = np.linalg.svd(F)
    F = U @ np.diag([S[0], S[1], 0.0]) @ Vt
    return T1.T @ F @ T0


def rotation_from_essential(E: np.ndarray, y0: np.ndarray, y1: np.ndarray) -> np.ndarray:
    """The rotation of the pose of E that puts most correspondences in front of both
    cameras. Depths from the two rays' least-squares intersection: the same choice as
    ``pose_from_essential`` at a fraction of the cost (no refined triangulation)."""
    h0, h1 = np.c_[y0, np.ones(len(y0))], np.c_[y1, np.ones(len(y1))]
    best, best_count = None, -1
    for R, t in decompose_essential(E):
        # z0 R h0 - z1 h1 = -t for the depths z0, z1, in the least-squares sense.
        a, b = h0 @ R.T, -h1
        aa, ab, bb = (a * a).sum(1), (a * b).sum(1), (b * b).sum(1)
        ra, rb = -a @ t, -b @ t
        det = aa * bb - ab * ab
        z0, z1 = (bb * ra - ab * rb) / det, (aa * rb - ab * ra) / det
        count = int(((z0 > 0) & (z1 > 0)).sum())
        if count > best_count:
            best, best_count = R, count
    return best


def find_inconsistent_pairs(pair_images: np.ndarray, pair_R: np.ndarray,
                            pair_weights: np.ndarray, pair_points: list[tuple[np.ndarray,
                                                                              np.ndarray]],
                            prior_image: np.ndarray, num_images: int,
                            max_rotation_error: float) -> PairVerdict:
    """Which pairs to keep. ``pair_images`` (P, 2), ``pair_R`` (P, 3, 3) the verified relative
    rotations (NaN where none), ``pair_weights`` their inlier counts, ``pair_points`` the
    inliers' normalised coordinates under the current intrinsics in both images, and
    ``prior_image`` (I,) whether an image's camera has a prior, not known, intrinsics."""
    P = len(pair_images)
    judged = np.isfinite(pair_R).reshape(P, -1).all(axis=1) if P else np.zeros(0, bool)
    edges = np.asarray(pair_images, np.int64).reshape(-1, 2)
    if max_rotation_error <= 0 or not judged.any():
        return PairVerdict(np.ones(P, bool), np.full(P, np.nan), 1.0)
    prior_pair = prior_image[edges].any(axis=1) & judged
    F = [fundamental_8point(*pair_points[k]) if prior_pair[k] else None for k in range(P)]

    def judge(scale: float) -> tuple[float, float, np.ndarray]:
        """The cost of the graph's disagreement with the prior focal lengths times ``scale``
        (a truncated quadratic of the residuals, weighted by inliers), its part from the
        pairs that agree, and the residuals."""
        R = np.array(pair_R, np.float64)
        ok = judged.copy()
        for k in np.flatnonzero(prior_pair):
            if F[k] is None:
                ok[k] = False
                continue
            # Coordinates normalised by the prior are scale times the true ones: the
            # essential matrix under the scaled focal is D1 F D0, D = diag(s, s, 1).
            d0, d1 = np.where(prior_image[edges[k]], scale, 1.0)
            E = np.diag([d1, d1, 1.0]) @ F[k] @ np.diag([d0, d0, 1.0])
            y0, y1 = pair_points[k]
            R[k] = rotation_from_essential(E, y0 / d0, y1 / d1)
        residual = np.full(P, np.nan)
        global_R, _ = average_rotations(num_images, edges[ok], R[ok], pair_weights[ok])
        residual[ok] = rotation_residuals_deg(global_R, edges[ok], R[ok])
        truncated = np.minimum(np.nan_to_num(residual, nan=max_rotation_error),
                               max_rotation_error)
        cost = pair_weights * truncated**2
        return float(cost.sum()), float(cost[truncated < max_rotation_error].sum()), residual

    results = {1.0: judge(1.0)}
    if prior_pair.any():
        for s in FOCAL_SCALES:
            results.setdefault(float(s), judge(float(s)))
        best = min(results, key=lambda s: results[s][0])
        for s in (best / FINE_STEP, best * FINE_STEP):
            results[s] = judge(s)
    # The scale nearest the prior among those that fit about as well as the best (their
    # agreeing pairs' cost within ALMOST_BEST of the best's): where the graph cannot tell the
    # focal (a narrow field of view), the prior stays.
    best = min(results, key=lambda s: results[s][0])
    least, least_agreeing, _ = results[best]
    margin = (ALMOST_BEST - 1.0) * least_agreeing + 1e-12
    scale = min((s for s, (cost, _, _) in results.items() if cost <= least + margin),
                key=lambda s: abs(np.log(s)))
    residual = results[scale][2]
    return PairVerdict(~(residual > max_rotation_error), residual, scale)


def normalized_inliers(keypoints: list[np.ndarray], cameras: dict, image_camera: np.ndarray,
                       pair_images: np.ndarray, pair_inliers: list[np.ndarray]
                       ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per pair, its inliers' normalised coordinates in both images under ``cameras``."""
    out = []
    for (i, j), m in zip(pair_images, pair_inliers):
        ci, cj = cameras[int(image_camera[i])], cameras[int(image_camera[j])]
        out.append((camera_models.pixel_to_normalized(ci.model, ci.params, keypoints[i][m[:, 0]]),
                    camera_models.pixel_to_normalized(cj.model, cj.params, keypoints[j][m[:, 1]])))
    return out
