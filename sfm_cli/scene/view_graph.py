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
    evenly_spaced,
    fractions_fitting_rotations,
    fundamental_8point,
    rotations_from_essentials,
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
# The scales are judged together, as many as keep their samples of correspondences under
# this many: a few hundred MB of work arrays at most.
JUDGE_MAX_POINTS = 1_000_000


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
    F = np.full((P, 3, 3), np.nan)
    for k in np.flatnonzero(prior_pair):
        F_k = fundamental_8point(*pair_points[k])
        if F_k is not None:
            F[k] = F_k
    essential_pair = prior_pair & np.isfinite(F).reshape(P, -1).all(axis=1)
    judged &= ~prior_pair | essential_pair
    # The pairs' correspondences laid end to end; a sample of each for the cheirality test
    # (of the pairs whose rotation comes from F) and for counting the fitting matches.
    counts = np.array([len(y0) for y0, _ in pair_points], np.int64)
    y0_all = np.concatenate([y0 for y0, _ in pair_points]) if P else np.zeros((0, 2))
    y1_all = np.concatenate([y1 for _, y1 in pair_points]) if P else np.zeros((0, 2))
    cheirality_index, cheirality_pair = evenly_spaced(counts, CHEIRALITY_POINTS)
    from_F = essential_pair[cheirality_pair]
    cheirality_index = cheirality_index[from_F]
    cheirality_pair = (np.cumsum(essential_pair) - 1)[cheirality_pair[from_F]]
    fit_index, fit_pair = evenly_spaced(counts, FIT_POINTS)

    def judge(scales: list[float]) -> dict[float, tuple[float, np.ndarray, np.ndarray]]:
        """Per scale, with the prior focal lengths times it: how much of the graph the
        averaged rotations explain (the inlier-weighted fraction of every pair's matches
        that fit an epipolar geometry with its averaged rotation, within
        RECHECK_MAX_ERROR_PX), the rotations' residuals and those fractions. The scales are
        judged together, as many at a time as keep the samples under JUDGE_MAX_POINTS."""
        per_call = max(1, JUDGE_MAX_POINTS // max(1, len(fit_index) + len(cheirality_index)))
        out = {}
        for first in range(0, len(scales), per_call):
            chunk = np.array(scales[first:first + per_call], np.float64)
            out.update(zip(chunk.tolist(), zip(*_judge_scales(chunk))))
        return out

    def _judge_scales(scales: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        S = len(scales)
        # Coordinates normalised by the prior are scale times the true ones: per scale and
        # pair the focal scales d0, d1 of its images, and the essential matrix under the
        # scaled focal lengths D1 F D0, D = diag(d, d, 1).
        d = np.where(prior_image[edges], scales[:, None, None], 1.0)  # (S, P, 2)
        R = np.repeat(np.asarray(pair_R, np.float64)[None], S, axis=0)
        if essential_pair.any():
            D = np.concatenate([d[:, :, :, None].repeat(2, axis=3), np.ones((S, P, 2, 1))],
                               axis=3)  # (S, P, image, 3)
            E = F * D[:, :, 1, :, None] * D[:, :, 0, None, :]
            E = E[:, essential_pair].reshape(-1, 3, 3)
            n_essential = int(essential_pair.sum())
            k = (cheirality_pair + n_essential * np.arange(S)[:, None]).ravel()
            d_points = d[:, essential_pair].reshape(-1, 2)[k]
            R[:, essential_pair] = rotations_from_essentials(
                E, np.tile(y0_all[cheirality_index], (S, 1)) / d_points[:, :1],
                np.tile(y1_all[cheirality_index], (S, 1)) / d_points[:, 1:], k
            ).reshape(S, n_essential, 3, 3)
        residual = np.full((S, P), np.nan)
        global_R, _ = average_rotations(num_images, edges[judged], R[:, judged],
                                        pair_weights[judged])
        residual[:, judged] = rotation_residuals_deg(global_R, edges[judged], R[:, judged])
        threshold = RECHECK_MAX_ERROR_PX / (pair_focals * np.sqrt(d[:, :, 0] * d[:, :, 1]))
        k = (fit_pair + P * np.arange(S)[:, None]).ravel()
        d_points = d.reshape(-1, 2)[k]
        R_fit = global_R[:, edges[:, 1]] @ np.swapaxes(global_R[:, edges[:, 0]], -1, -2)
        fits = fractions_fitting_rotations(
            R_fit.reshape(-1, 3, 3), np.tile(y0_all[fit_index], (S, 1)) / d_points[:, :1],
            np.tile(y1_all[fit_index], (S, 1)) / d_points[:, 1:], k, threshold.ravel()
        ).reshape(S, P)
        fits[:, ~judged] = 0.0
        return np.sum(pair_weights * fits, axis=1), residual, fits

    # The scale under which the averaged rotations explain the most matches, measured in
    # pixels (not in the rotations' own residuals, which shrink towards small focal lengths
    # wherever the motion leaves the focal length free). A best scale at the end of the
    # range is no measurement (the truth is beyond it, or the graph cannot tell): the prior.
    # Of equal ones, the first judged.
    coarse = [float(s) for s in FOCAL_SCALES if s != 1.0] if prior_pair.any() else []
    results = judge([1.0, *coarse])
    if prior_pair.any():
        for step in FINE_STEPS:
            best = max(results, key=lambda s: results[s][0])
            if best in (FOCAL_SCALES[0], FOCAL_SCALES[-1]):
                break
            results.update(judge([s for s in (best / step, best * step) if s not in results]))
    scale = max(results, key=lambda s: results[s][0])
    if scale in (FOCAL_SCALES[0], FOCAL_SCALES[-1]):
        scale = 1.0
    _, residual, fits = results[scale]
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
