"""Two-view verification of a pair's putative matches: estimate, choose the model, pose.

    pm = verify_pair(kp0, kp1, putative, cam0, cam1, VerifyOptions(), seed, name0, name1)

1. :func:`estimate` (OpenCV's USAC, methods in ``ESTIMATORS``): keypoints are converted to
   normalised camera coordinates with the camera priors (pinhole part; distortion removed with
   cv2.undistortPoints when the prior has any, by the camera-model table for the fisheye and
   rational models, whose F and H are fitted to the prior's undistorted pixels: a fisheye
   image's own pixels fit no F). Both cameras ``known``: E (threshold
   ``max_error / focal``), and F from E and the priors; otherwise F in pixels (threshold
   ``max_error``), and E on the F inliers with the focal priors, for a pose. H (threshold
   ``max_error`` pixels) on all putative matches.
2. :func:`choose_model`: E ("calibrated") or F ("uncalibrated") with at least ``min_inliers``
   inliers, unless H's inliers exceed ``max_h_ratio`` (0.8, COLMAP's default) of them: then H
   ("planar_or_panoramic"). Neither: model "none", config "degenerate", no inliers (the pair is
   still written, so it is not recomputed).
3. :func:`relative_pose`: cv2.recoverPose on the E inliers, with points closer than 1000
   baselines (COLMAP's cheirality check; OpenCV's default of 50 would leave out the far points
   of small baselines and overestimate their angle); for a planar_or_panoramic pair the
   homography decomposition's pose when more inliers fit it (a plane allows two essential
   matrices; see :func:`sfm_cli.geometry.two_view.prefer_homography_pose`). The median
   triangulation angle is that of the inliers in front of both cameras.

Every RANSAC is seeded from ``seed`` (``cv2.setRNGSeed`` before each estimation; OpenCV's USAC
also starts from a fixed generator state, and its generator is per thread), so a pair's result
depends on its own data only.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from ..geometry import camera_models
from ..geometry.two_view import essential_from_pose, prefer_homography_pose
from ..io.matches import PairMatches
from ..scene.camera_prior import CameraPrior

MAX_H_INLIER_RATIO = 0.8  # H inliers / E-or-F inliers above this: planar or panoramic
MAX_RANSAC_ITERATIONS = 10000
# The OpenCV USAC method of each model, by its cv2 name. For E, USAC_DEFAULT (MSAC + SPRT +
# local optimisation) is the more accurate and the faster on scenes with ground truth poses;
# for F and H, USAC_MAGSAC (MAGSAC++) is the faster and as accurate.
ESTIMATORS = {"E": "USAC_DEFAULT", "F": "USAC_MAGSAC", "H": "USAC_MAGSAC"}
USAC_E, USAC_F, USAC_H = (getattr(cv2, ESTIMATORS[model]) for model in ("E", "F", "H"))
MAX_DEPTH_BASELINES = 1000.0  # cheirality: points farther than this (x baseline) are left out


@dataclasses.dataclass
class VerifyOptions:
    max_error: float = 4.0
    confidence: float = 0.9999
    min_inliers: int = 15
    max_h_ratio: float = MAX_H_INLIER_RATIO
    max_iterations: int = MAX_RANSAC_ITERATIONS


@dataclasses.dataclass
class PairPoints:
    """A pair's putative matches in pixels (p0, p1) and normalised coordinates (y0, y1)."""

    p0: np.ndarray
    p1: np.ndarray
    y0: np.ndarray
    y1: np.ndarray
    threshold: float  # max_error in normalised units


@dataclasses.dataclass
class Estimates:
    """The models RANSAC found (None: not found) and the indices of the putative matches that
    fit each; ``calibrated``: E is the main model (both cameras known), else F."""

    calibrated: bool
    E: np.ndarray | None
    F: np.ndarray | None
    H: np.ndarray | None
    e_inliers: np.ndarray
    f_inliers: np.ndarray
    h_inliers: np.ndarray


@dataclasses.dataclass
class RelativePose:
    """The pose of camera 1 relative to camera 0 (unit t), the essential matrix it comes from
    and the indices of the putative matches in front of both cameras."""

    R: np.ndarray
    t: np.ndarray
    E: np.ndarray
    in_front: np.ndarray


def ransac_iterations(num_matches: int, min_inliers: int, sample_size: int,
                      opts: VerifyOptions) -> int:
    """RANSAC iterations that find, with ``opts.confidence``, a model of ``min_inliers`` of
    ``num_matches`` if there is one: beyond them a pair with no such model is junk (few
    putative matches, most of them wrong), and OpenCV would otherwise run all
    ``max_iterations`` to learn that."""
    ratio = min(1.0, min_inliers / max(num_matches, 1))
    p_good = ratio**sample_size
    if p_good >= 1.0:
        return 1
    needed = math.log(1.0 - opts.confidence) / math.log1p(-p_good)
    return int(max(1, min(opts.max_iterations, math.ceil(needed))))


def normalized_points(points: np.ndarray, cam: CameraPrior) -> np.ndarray:
    """COLMAP pixels (N, 2) -> normalised camera coordinates (N, 2), distortion removed."""
    points = np.asarray(points, np.float64).reshape(-1, 2)
    if not camera_models.CAMERA_MODELS[cam.model].opencv_compatible:  # fisheye, FULL_OPENCV
        y = camera_models.pixel_to_normalized(cam.model, cam.params, points)
        # a fisheye ray 90 degrees or more off the axis has no such point: far away, it is an
        # outlier of every model instead of a NaN inside OpenCV's RANSAC
        y[~np.isfinite(y).all(axis=1)] = 1e6
        return y
    dist = cam.distortion()
    if np.any(dist != 0) and len(points):
        return cv2.undistortPoints(points[:, None, :], cam.calibration_matrix(),
                                   dist)[:, 0, :].astype(np.float64)
    (fx, fy), (cx, cy) = cam.focal, cam.principal_point
    return np.column_stack([(points[:, 0] - cx) / fx, (points[:, 1] - cy) / fy])


def pair_points(kp0: np.ndarray, kp1: np.ndarray, putative: np.ndarray, cam0: CameraPrior,
                cam1: CameraPrior, max_error: float) -> PairPoints:
    """The putative matches' keypoints, in pixels and normalised by the camera priors."""
    p0 = np.ascontiguousarray(kp0[putative[:, 0], :2], np.float64)
    p1 = np.ascontiguousarray(kp1[putative[:, 1], :2], np.float64)
    focal = (sum(cam0.focal) + sum(cam1.focal)) / 4.0
    y0, y1 = normalized_points(p0, cam0), normalized_points(p1, cam1)
    return PairPoints(_fitted_pixels(p0, y0, cam0), _fitted_pixels(p1, y1, cam1), y0, y1,
                      max_error / focal)


def _fitted_pixels(p: np.ndarray, y: np.ndarray, cam: CameraPrior) -> np.ndarray:
    """The pixels F and H are fitted to: the image's own, or for a fisheye camera those of
    its prior's pinhole (K y), where lines are straight as F and H need them."""
    if not camera_models.CAMERA_MODELS[cam.model].fisheye:
        return p
    (fx, fy), (cx, cy) = cam.focal, cam.principal_point
    return np.column_stack([fx * y[:, 0] + cx, fy * y[:, 1] + cy])


def _mask(mask: np.ndarray | None, n: int) -> np.ndarray:
    if mask is None:
        return np.zeros(n, bool)
    return np.asarray(mask).reshape(-1).astype(bool)[:n]


def _ransac(fn: Callable[[], tuple[Any, Any]], n: int) -> tuple[np.ndarray | None, np.ndarray]:
    """An OpenCV estimator's 3x3 model (None when it failed) and its inlier mask over n."""
    try:
        M, mask = fn()
    except cv2.error:
        return None, np.zeros(n, bool)
    if M is None or np.asarray(M).size < 9 or not np.all(np.isfinite(M)):
        return None, np.zeros(n, bool)
    return np.asarray(M, np.float64)[:3, :3], _mask(mask, n)


def essential_matrix(y0: np.ndarray, y1: np.ndarray, threshold: float, opts: VerifyOptions
                     ) -> tuple[np.ndarray | None, np.ndarray]:
    """E of normalised points by USAC (the generator seeded by the caller) and its inliers."""
    n = len(y0)
    return _ransac(lambda: cv2.findEssentialMat(
        y0, y1, np.eye(3), USAC_E, opts.confidence, threshold,
        ransac_iterations(n, opts.min_inliers, 5, opts)), n)


def fundamental_from_essential(E: np.ndarray, cam0: CameraPrior, cam1: CameraPrior
                               ) -> np.ndarray:
    """F of unit Frobenius norm in pixels, from E and the two calibration matrices."""
    K0i = np.linalg.inv(cam0.calibration_matrix())
    K1i = np.linalg.inv(cam1.calibration_matrix())
    F = K1i.T @ E @ K0i
    return F / (np.linalg.norm(F) or 1.0)


def estimate(points: PairPoints, cam0: CameraPrior, cam1: CameraPrior, opts: VerifyOptions,
             seed: int) -> Estimates:
    """E, F and H of the putative matches by RANSAC, each seeded from ``seed``."""
    n = len(points.p0)
    no_inliers = np.zeros(0, np.int64)
    cv2.setRNGSeed(seed)
    if cam0.known and cam1.known:
        E, mask_e = essential_matrix(points.y0, points.y1, points.threshold, opts)
        F = None if E is None else fundamental_from_essential(E, cam0, cam1)
        e_inliers, f_inliers = np.flatnonzero(mask_e), no_inliers
    else:
        F, mask_f = _ransac(lambda: cv2.findFundamentalMat(
            points.p0, points.p1, USAC_F, opts.max_error, opts.confidence,
            ransac_iterations(n, opts.min_inliers, 7, opts)), n)
        f_inliers = np.flatnonzero(mask_f)
        E, e_inliers = None, no_inliers
        if F is not None and len(f_inliers) >= max(opts.min_inliers, 6):
            cv2.setRNGSeed(seed + 1)  # E with the focal priors, for a pose
            E, mask_e = essential_matrix(points.y0[f_inliers], points.y1[f_inliers],
                                         points.threshold, opts)
            if E is not None:
                e_inliers = f_inliers[mask_e]
    cv2.setRNGSeed(seed + 2)
    H, mask_h = _ransac(lambda: cv2.findHomography(
        points.p0, points.p1, USAC_H, opts.max_error,
        maxIters=ransac_iterations(n, opts.min_inliers, 4, opts), confidence=opts.confidence), n)
    return Estimates(cam0.known and cam1.known, E, F, H, e_inliers, f_inliers,
                     np.flatnonzero(mask_h))


def choose_model(est: Estimates, opts: VerifyOptions
                 ) -> tuple[str, str, np.ndarray, np.ndarray] | None:
    """(model, config, matrix, inlier indices) of the pair, None when it is degenerate."""
    if est.calibrated:
        model, config, matrix, inliers = "E", "calibrated", est.E, est.e_inliers
    else:
        model, config, matrix, inliers = "F", "uncalibrated", est.F, est.f_inliers
    n_main, n_h = len(inliers), len(est.h_inliers)
    if matrix is not None and n_main >= opts.min_inliers and (
            n_h <= opts.max_h_ratio * n_main or n_h < opts.min_inliers):
        return model, config, matrix, inliers
    if est.H is not None and n_h >= opts.min_inliers:
        return "H", "planar_or_panoramic", est.H, est.h_inliers
    return None


def relative_pose(E: np.ndarray, e_inliers: np.ndarray, points: PairPoints, planar: bool,
                  seed: int) -> RelativePose | None:
    """The pose from E and its inliers (None with fewer than 5); for a ``planar`` pair the
    homography's pose when more inliers fit it."""
    if len(e_inliers) < 5:
        return None
    y0, y1 = points.y0[e_inliers], points.y1[e_inliers]
    try:
        _, R, t, mask_pose, _ = cv2.recoverPose(E, y0, y1, np.eye(3),
                                                distanceThresh=MAX_DEPTH_BASELINES)
    except cv2.error:
        return None
    if R is None:
        return None
    t = t.reshape(3) / (np.linalg.norm(t) or 1.0)
    in_front = _mask(mask_pose, len(e_inliers))
    if planar:
        # A plane allows two essential matrices and the five-point RANSAC may return the wrong
        # one, whose best candidate has only about half of the points in front: take the pose
        # from the homography's decompositions when more points fit it. A pure rotation keeps
        # a near-zero triangulation angle whichever pose is taken (the angle depends on R only).
        R_h, t_h, in_front_h = prefer_homography_pose(R, t, in_front, y0, y1, points.threshold,
                                                      seed + 3)
        if R_h is not R:
            R, t, in_front = R_h, t_h, in_front_h
            E = essential_from_pose(R, t)
    return RelativePose(R, t, E, e_inliers[in_front])


def triangulation_angles(y0: np.ndarray, y1: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Angles (deg) between the bearing rays of normalised points y0, y1 given rotation R."""
    b0 = np.column_stack([y0, np.ones(len(y0))])
    b1 = np.column_stack([y1, np.ones(len(y1))]) @ R  # rows R^T b1: the ray in camera 0
    cos = np.einsum("ij,ij->i", b0, b1) / (np.linalg.norm(b0, axis=1) * np.linalg.norm(b1, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def verify_pair(kp0: np.ndarray, kp1: np.ndarray, putative: np.ndarray, cam0: CameraPrior,
                cam1: CameraPrior, opts: VerifyOptions, seed: int, name0: str = "",
                name1: str = "") -> PairMatches:
    """Geometric verification of the putative matches (K, 2) of keypoints kp0, kp1 (N, >=2)."""
    pm = PairMatches(name0, name1, putative=putative)
    if len(putative) < max(opts.min_inliers, 8):
        return pm
    points = pair_points(kp0, kp1, putative, cam0, cam1, opts.max_error)
    est = estimate(points, cam0, cam1, opts, seed)
    pm.num_e_inliers, pm.num_f_inliers = len(est.e_inliers), len(est.f_inliers)
    pm.num_h_inliers = len(est.h_inliers)
    for name in ("E", "F", "H"):
        if getattr(est, name) is not None:
            setattr(pm, name, getattr(est, name))
    chosen = choose_model(est, opts)
    if chosen is None:  # degenerate: the counts and matrices are kept, no inliers
        return pm
    pm.model, pm.config, pm.matrix, inliers = chosen
    pm.inliers = putative[inliers]
    pose = relative_pose(pm.E, est.e_inliers, points, pm.model == "H", seed)
    if pose is None:
        return pm
    if pose.E is not pm.E:  # the homography's pose: its essential matrix, and F if known
        pm.E = pose.E
        if est.calibrated:
            pm.F = fundamental_from_essential(pose.E, cam0, cam1)
    pm.R, pm.t = pose.R, pose.t
    if len(pose.in_front):
        angles = triangulation_angles(points.y0[pose.in_front], points.y1[pose.in_front], pose.R)
        pm.median_tri_angle_deg = float(np.median(angles))
    return pm

