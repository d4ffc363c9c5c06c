"""Absolute pose (2D-3D): PnP inside RANSAC from OpenCV, then our nonlinear refinement.

Points are world coordinates X (N, 3); observations are normalised image points y (N, 2);
the pose is world-to-camera (R, t). Thresholds are in normalised units (pixels / focal).

    R, t, inliers = estimate_pose_ransac(X, y, threshold=8.0 / focal, seed=0)
    R, t = refine_pose(R, t, X[inliers], y[inliers], huber=1.0 / focal)
    # focal unknown: y normalised by a prior focal, the best scale of it found too
    R, t, inliers, scale = estimate_pose_and_focal_ransac(X, y, 8.0 / focal, seed=0)
"""

from __future__ import annotations

import cv2
import numpy as np

from .rotation import angle_axis_to_rotmat, skew


def estimate_pose_ransac(X: np.ndarray, y: np.ndarray, threshold: float, seed: int,
                         confidence: float = 0.9999, max_iterations: int = 10000,
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """P3P minimal samples in USAC with MSAC scoring, SPRT and local optimisation
    (``USAC_DEFAULT``); None when no pose is found.

    Not ``USAC_MAGSAC``: its noise scale is quantised for pixel units, and at the normalised
    thresholds used here (8 px / focal, ~3e-3) it misses the true pose. On 20 synthetic
    problems (60-1500 points, 20-85 % outliers, 1 px noise) it found a median of 57 % of the
    true inliers (0 % at worst) against 100 % for USAC_DEFAULT; on castle-P19 it registered
    view 0015 45 deg off with 172 of 688 inliers where the true pose has 627.
    """
    if len(X) < 6:
        return None
    cv2.setRNGSeed(seed)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        X.astype(np.float64), y.astype(np.float64), np.eye(3), None,
        iterationsCount=max_iterations, reprojectionError=threshold, confidence=confidence,
        flags=cv2.USAC_DEFAULT)
    if not ok or inliers is None or len(inliers) < 4:
        return None
    mask = np.zeros(len(X), dtype=bool)
    mask[inliers.ravel()] = True
    R = cv2.Rodrigues(rvec)[0]
    return R, tvec.ravel(), mask


# Focal scales of the prior tried when a camera's focal length is unknown: 1/4 to 4 times it
# in quarter octaves, then the best refined by eighth and sixteenth octaves (as COLMAP samples
# focal lengths for a camera without a prior, in a narrower range of 0.1 to 10).
FOCAL_SCALES = 2.0 ** (np.arange(-8, 9) / 4)
FOCAL_REFINEMENTS = (2.0 ** (1 / 8), 2.0 ** (1 / 16))
# The prior is kept unless another scale has this many times its inliers: counts of nearby
# scales differ by noise, and a prior from EXIF is usually right.
FOCAL_MIN_GAIN = 1.05


def estimate_pose_and_focal_ransac(X: np.ndarray, y: np.ndarray, threshold: float, seed: int
                                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
    """PnP-RANSAC when the focal length is only a prior f: ``y`` normalised by f, the pose
    and the scale s of f (focal s f) with the most inliers at ``threshold`` (normalised by
    f, so a fixed number of pixels). The pose is for points normalised by s f: ``y / s``."""
    def attempt(scale: float):
        result = estimate_pose_ransac(X, y / scale, threshold / scale, seed)
        return (0, scale, None) if result is None else (int(result[2].sum()), scale, result)

    def most_inliers():  # of equal counts, the scale nearest the prior
        return max(tried.values(), key=lambda a: (a[0], -abs(np.log(a[1]))))

    tried = {float(s): attempt(float(s)) for s in FOCAL_SCALES}
    for step in FOCAL_REFINEMENTS:
        centre = most_inliers()[1]
        for scale in (centre / step, centre * step):
            tried[scale] = attempt(scale)
    best = most_inliers()
    if tried[1.0][0] * FOCAL_MIN_GAIN >= best[0]:
        best = tried[1.0]
    if best[2] is None:
        return None
    R, t, inliers = best[2]
    return R, t, inliers, best[1]


def refine_pose(R: np.ndarray, t: np.ndarray, X: np.ndarray, y: np.ndarray, huber: float,
                iterations: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton with Huber weights on the reprojection error, over (rotation, t).

    The rotation is updated on the left, ``R <- exp([w]x) R``, so ``dXc/dw = -[R X]x``.
    """
    for _ in range(iterations):
        RX = X @ R.T
        Xc = RX + t
        z = np.where(Xc[:, 2] > 1e-9, Xc[:, 2], 1e-9)
        r = Xc[:, :2] / z[:, None] - y
        J_proj = np.zeros((len(X), 2, 3))
        J_proj[:, 0, 0] = 1 / z
        J_proj[:, 1, 1] = 1 / z
        J_proj[:, :, 2] = -Xc[:, :2] / (z**2)[:, None]
        J = np.concatenate([J_proj @ -skew(RX), J_proj], axis=2)  # (N, 2, 6)
        norm = np.linalg.norm(r, axis=1)
        w = np.where(norm <= huber, 1.0, huber / np.maximum(norm, 1e-300))
        H = np.einsum("n,nki,nkj->ij", w, J, J) + 1e-12 * np.eye(6)
        g = np.einsum("n,nki,nk->i", w, J, r)
        step = -np.linalg.solve(H, g)
        R = angle_axis_to_rotmat(step[:3]) @ R
        t = t + step[3:]
        if np.linalg.norm(step) < 1e-12:
            break
    return R, t
