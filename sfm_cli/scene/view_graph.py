"""The view graph's wrong two-view geometries, found before any track is built.

Look-alike structure (four facades of a courtyard, the two sides of a symmetric building)
gives verified pairs between views that share no scene point: their matches fit an epipolar
geometry, but of the wrong pose. Tracks through such pairs join different walls, and the
mapper then splits the scene or bends it. Such a pair disagrees with the loops of the view
graph around it: its relative rotation does not compose with the chains of other pairs
between the same two views. So the relative rotations are averaged robustly (GLOMAP's
rotation averaging and relative-pose filter take the same view) and a pair whose rotation
the average does not reproduce within ``max_rotation_error`` is dropped.

A pair whose rotation disagrees may still have the right matches and only a poor pose of
its own (a plane allows two, a short baseline fixes it badly): it is kept when most of its
inliers fit an epipolar geometry with the averaged rotation. Look-alike matches fit none.

A relative rotation needs the focal lengths. For cameras whose intrinsics are known the
verified pairs' rotations are used as they are. For a camera with only a prior (1.2 x the
image size, or EXIF) they are off by an amount that grows with the prior's error, and the
true pairs' loops do not close either: with one such camera (one camera for all images, the
usual case) the rotations are recomputed under focal lengths from 0.5 to 2.8 times the prior,
and the pairs are judged under the one whose averaged rotations explain the most matches in
pixels (sample_data: 0.805, the truth 0.781; templeSparseRing 2.0, the truth 1.98; castle-P19
0.738, the truth 0.749). The rotations' own residuals would not do: they shrink towards small
focal lengths wherever the motion leaves the focal free, and picked 0.48 for all three of
sample_data, the temple and the dino. A best at the end of the range (the dino's truth, 4.3,
is beyond it) keeps the prior. The scale is reported, not used further. With several such
cameras one scale does not fit them all (three focal lengths of 420, 560 and 760 px under one
768 px prior: the best common scale dropped 14 of 66 true pairs), so the pairs of those
cameras are not judged.

    verdict = find_inconsistent_pairs(images, R, weights, points, focals, prior_camera, n, 5.0)
    pairs = [p for p, keep in zip(pairs, verdict.kept) if keep]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import camera_models
from ..geometry.rotation_averaging import average_rotations, rotation_residuals_deg
from ..geometry.two_view import (
    fraction_fitting_rotation,
    fundamental_8point,
    rotation_from_essential,
)

# Scales of the prior focal lengths tried: 2^(k/4) for k in -4..6, from half to 2.8 times
# the prior in steps of 19 %, then around the best at steps of 9 % and 4 %.
FOCAL_SCALES = 2.0 ** (np.arange(-4, 7) / 4.0)
FINE_STEPS = (2.0 ** (1 / 8), 2.0 ** (1 / 16))

# A pair whose rotation disagrees is kept when this fraction of its inliers fit the averaged
# rotation within the match stage's default epipolar threshold: then its matches are right
# and only its own pose estimate was off.
RECHECK_MAX_ERROR_PX = 4.0
RECHECK_MIN_FRACTION = 0.8
# Of a pair's inliers, about this many (evenly spaced) choose among the four poses of E ...
CHEIRALITY_POINTS = 100
# ... and about this many tell how many of them fit a rotation.
FIT_POINTS = 200


@dataclass(frozen=True)
class PairVerdict:
    """The view graph's verdict on every verified pair."""

    kept: np.ndarray          # (P,) bool
    residual_deg: np.ndarray  # (P,) the rotation's disagreement with the average; NaN: unjudged
    focal_scale: float        # the prior's focal scale that explains the most matches


def find_inconsistent_pairs(pair_images: np.ndarray, pair_R: np.ndarray,
                            pair_weights: np.ndarray, pair_points: list[tuple[np.ndarray,
                                                                              np.ndarray]],
                            pair_focals: np.ndarray, prior_camera: np.ndarray, num_images: int,
                            max_rotation_error: float) -> PairVerdict:
    """Which pairs to keep. ``pair_images`` (P, 2), ``pair_R`` (P, 3, 3) the verified relative
    rotations (NaN where none), ``pair_weights`` their inlier counts, ``pair_points`` the
    inliers' normalised coordinates under the current intrinsics in both images,
    ``pair_focals`` the geometric mean of the two focal lengths (px), and ``prior_camera``
    (I,) an image's camera id when it has a prior, not known, intrinsics (-1 when known)."""
    P = len(pair_images)
    judged = np.isfinite(pair_R).reshape(P, -1).all(axis=1) if P else np.zeros(0, bool)
    edges = np.asarray(pair_images, np.int64).reshape(-1, 2)
    keep_all = PairVerdict(np.ones(P, bool), np.full(P, np.nan), 1.0)
    if max_rotation_error <= 0 or not judged.any():
        return keep_all
    prior_image = prior_camera >= 0
    prior_pair = prior_image[edges].any(axis=1) & judged
    if len(np.unique(prior_camera[prior_image])) > 1:
        judged &= ~prior_pair
        prior_pair[:] = False
        if not judged.any():
            return keep_all
    F = [fundamental_8point(*pair_points[k]) if prior_pair[k] else None for k in range(P)]

    def scales_of(k: int, scale: float) -> np.ndarray:
        return np.where(prior_image[edges[k]], scale, 1.0)

    def judge(scale: float) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """With the prior focal lengths times ``scale``: how much of the graph the averaged
        rotations explain (the inlier-weighted fraction of every pair's matches that fit an
        epipolar geometry with its averaged rotation, within RECHECK_MAX_ERROR_PX), the
        rotations' residuals, those fractions and the averaged rotations."""
        R = np.array(pair_R, np.float64)
        ok = judged.copy()
        for k in np.flatnonzero(prior_pair):
            if F[k] is None:
                ok[k] = False
                continue
            # Coordinates normalised by the prior are scale times the true ones: the
            # essential matrix under the scaled focal is D1 F D0, D = diag(s, s, 1).
            d0, d1 = scales_of(k, scale)
            E = np.diag([d1, d1, 1.0]) @ F[k] @ np.diag([d0, d0, 1.0])
            y0, y1 = pair_points[k]
            R[k] = rotation_from_essential(E, y0 / d0, y1 / d1, CHEIRALITY_POINTS)
        residual = np.full(P, np.nan)
        global_R, _ = average_rotations(num_images, edges[ok], R[ok], pair_weights[ok])
        residual[ok] = rotation_residuals_deg(global_R, edges[ok], R[ok])
        fits = np.zeros(P)
        for k in np.flatnonzero(ok):
            i, j = edges[k]
            d0, d1 = scales_of(k, scale)
            y0, y1 = pair_points[k]
            threshold = RECHECK_MAX_ERROR_PX / (pair_focals[k] * np.sqrt(d0 * d1))
            fits[k] = fraction_fitting_rotation(global_R[j] @ global_R[i].T, y0 / d0,
                                                y1 / d1, threshold, FIT_POINTS)
        return float(np.sum(pair_weights * fits)), residual, fits, global_R

    # The scale under which the averaged rotations explain the most matches, measured in
    # pixels (not in the rotations' own residuals, which shrink towards small focal lengths
    # wherever the motion leaves the focal length free). A best scale at the end of the
    # range is no measurement (the truth is beyond it, or the graph cannot tell): the prior.
    results = {1.0: judge(1.0)}
    if prior_pair.any():
        for s in FOCAL_SCALES:
            results.setdefault(float(s), judge(float(s)))
        for step in FINE_STEPS:
            best = max(results, key=lambda s: results[s][0])
            if best in (FOCAL_SCALES[0], FOCAL_SCALES[-1]):
                break
            for s in (best / step, best * step):
                results.setdefault(s, judge(s))
    scale = max(results, key=lambda s: results[s][0])
    if scale in (FOCAL_SCALES[0], FOCAL_SCALES[-1]):
        scale = 1.0
    _, residual, fits, _ = results[scale]
    # A pair may disagree for its pose alone, its matches being right (a plane that allows
    # two poses, a short baseline): it stays when its matches fit the averaged rotation.
    kept = ~(residual > max_rotation_error) | (fits >= RECHECK_MIN_FRACTION)
    return PairVerdict(kept, residual, float(scale))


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
