"""Two-view geometry: the essential matrix, its four poses and the cheirality test.

Convention: the relative pose (R, t) maps camera-0 coordinates to camera-1 coordinates,
``x1 = R x0 + t``, so with camera 0 at the origin camera 1 has the world-to-camera pose
(R, t). The essential matrix is ``E = [t]x R`` and satisfies ``y1^T E y0 = 0`` for normalised
image points y (z = 1).

    E, inliers = estimate_essential(y0, y1, threshold=2.0 / focal, seed=0)
    R, t, in_front = pose_from_essential(E, y0[inliers], y1[inliers])
    R, t = refine_relative_pose(R, t, y0[inliers][in_front], y1[inliers][in_front])
    F = fundamental_8point(y0, y1)                  # rank 2, algebraic fit
    # for many pairs at once, their correspondences laid end to end (pair: index of each)
    R = rotations_from_essentials(E, y0, y1, pair)    # the cheirality choice, cheaply
    fractions_fitting_rotations(R, y0, y1, pair, thr) # how many fit E = [t]x R, some t
"""

from __future__ import annotations

import cv2
import numpy as np

from .rotation import angle_axis_to_rotmat, skew
from .triangulation import triangulate_two_view


def essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return skew(np.asarray(t, dtype=np.float64)) @ R


def decompose_essential(E: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The four (R, t) candidates of an essential matrix; t has unit length."""
    U, _, Vt = np.linalg.svd(E)
    # An SVD may return reflections; E is only defined up to sign, so flip to rotations.
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R1 = U @ W @ Vt
    R2 = U @ W.T @ Vt
    t = U[:, 2] / np.linalg.norm(U[:, 2])
    return [(R1, t), (R1, -t), (R2, t), (R2, -t)]


def cheirality_mask(R: np.ndarray, t: np.ndarray, y0: np.ndarray, y1: np.ndarray,
                    max_depth: float = 1000.0) -> np.ndarray:
    """Which correspondences triangulate in front of both cameras (and not at infinity).

    ``max_depth`` is relative to the unit baseline: points farther away are too close to
    parallel rays to decide which side they lie on.
    """
    X = triangulate_two_view(np.eye(3), np.zeros(3), R, t, y0, y1)
    z0 = X[:, 2]
    z1 = (X @ R.T + t)[:, 2]
    return (z0 > 0) & (z1 > 0) & (z0 < max_depth) & (z1 < max_depth)


def pose_from_essential(E: np.ndarray, y0: np.ndarray, y1: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The candidate pose with most points in front of both cameras, and that mask."""
    best = None
    for R, t in decompose_essential(E):
        mask = cheirality_mask(R, t, y0, y1)
        if best is None or mask.sum() > best[2].sum():
            best = (R, t, mask)
    assert best is not None
    return best


def estimate_essential(y0: np.ndarray, y1: np.ndarray, threshold: float, seed: int,
                       confidence: float = 0.9999) -> tuple[np.ndarray | None, np.ndarray]:
    """E by 5-point USAC (MSAC scoring, SPRT, local optimisation: ``USAC_DEFAULT``, as the
    match stage's verification) on normalised points; ``threshold`` in normalised units.
    (MAGSAC's noise scale assumes pixel units: at normalised thresholds of ~1e-3 it loses
    inliers, see ``absolute_pose``.)

    Returns (E, inlier mask); E is None when RANSAC found no model.
    """
    n = len(y0)
    if n < 5:
        return None, np.zeros(n, dtype=bool)
    cv2.setRNGSeed(seed)
    E, mask = cv2.findEssentialMat(
        y0.astype(np.float64), y1.astype(np.float64), np.eye(3),
        method=cv2.USAC_DEFAULT, prob=confidence, threshold=threshold, maxIters=10000)
    if E is None or E.shape[0] < 3:
        return None, np.zeros(n, dtype=bool)
    # findEssentialMat may stack several solutions; the first is the one its inliers belong to.
    return E[:3], mask.ravel().astype(bool)


def sampson_error(E: np.ndarray, y0: np.ndarray, y1: np.ndarray) -> np.ndarray:
    """First-order geometric error of each correspondence (normalised units), under one E
    (3, 3) or one per correspondence (N, 3, 3)."""
    h0 = np.column_stack([y0, np.ones(len(y0))])
    h1 = np.column_stack([y1, np.ones(len(y1))])
    if E.ndim == 2:
        Ey0, Ety1 = h0 @ E.T, h1 @ E
    else:
        Ey0, Ety1 = np.einsum("nab,nb->na", E, h0), np.einsum("nab,na->nb", E, h1)
    num = np.einsum("ij,ij->i", h1, Ey0) ** 2
    den = Ey0[:, 0] ** 2 + Ey0[:, 1] ** 2 + Ety1[:, 0] ** 2 + Ety1[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300))


def refine_relative_pose(R: np.ndarray, t: np.ndarray, y0: np.ndarray, y1: np.ndarray,
                         huber: float = 1e-3, iterations: int = 10
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton with Huber weights on the Sampson error over the 5 degrees of freedom
    of a relative pose: R <- exp([w]x) R, and t moved in the tangent plane of the unit
    sphere. The Jacobian is by central differences: 5 columns, cheap next to RANSAC."""
    t = t / np.linalg.norm(t)

    def apply(step: np.ndarray, R: np.ndarray, t: np.ndarray, basis: np.ndarray):
        t_new = t + basis @ step[3:]
        return angle_axis_to_rotmat(step[:3]) @ R, t_new / np.linalg.norm(t_new)

    def residual(R: np.ndarray, t: np.ndarray) -> np.ndarray:
        return sampson_error(essential_from_pose(R, t), y0, y1)

    for _ in range(iterations):
        # Two unit vectors orthogonal to t span the directions t can move in.
        basis = np.linalg.svd(t[None, :])[2][1:].T
        r = residual(R, t)
        eps = 1e-7
        J = np.empty((len(r), 5))
        for k in range(5):
            d = np.zeros(5)
            d[k] = eps
            J[:, k] = (residual(*apply(d, R, t, basis)) - residual(*apply(-d, R, t, basis))) \
                / (2 * eps)
        w = np.where(r <= huber, 1.0, huber / np.maximum(r, 1e-300))
        H = (J * w[:, None]).T @ J + 1e-12 * np.eye(5)
        step = -np.linalg.solve(H, (J * w[:, None]).T @ r)
        R_new, t_new = apply(step, R, t, basis)
        if np.sum(w * residual(R_new, t_new) ** 2) > np.sum(w * r**2):
            break
        R, t = R_new, t_new
        if np.linalg.norm(step) < 1e-10:
            break
    return R, t


def poses_from_homography(H: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (R, t) candidates (t of unit length) of a homography between normalised points,
    ``y1 ~ H y0``; none for a homography of a pure rotation (no translation)."""
    try:
        _, Rs, ts, _ = cv2.decomposeHomographyMat(np.asarray(H, np.float64), np.eye(3))
    except cv2.error:
        return []
    out = []
    for R, t in zip(Rs, ts):
        t = np.asarray(t, np.float64).reshape(3)
        norm = np.linalg.norm(t)
        if norm > 1e-9 and np.all(np.isfinite(R)):
            out.append((np.asarray(R, np.float64), t / norm))
    return out


def prefer_homography_pose(R: np.ndarray, t: np.ndarray, in_front: np.ndarray, y0: np.ndarray,
                           y1: np.ndarray, threshold: float, seed: int
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pose of an E's candidates, or a homography's when more correspondences fit it.

    ``R, t`` is the pose chosen among the four candidates of an essential matrix and
    ``in_front`` its cheirality mask over the (E inlier) normalised points ``y0, y1``. When
    the points lie on a plane, the five-point RANSAC returns either of the two essential
    matrices the plane allows (both fit every point, as [t]x H = [t]x R for both
    decompositions of H), and the wrong one's best candidate still has 40-60 % of the points
    in front: its four candidates do not contain the true pose. The decompositions of a
    homography fitted to the same points do, and cheirality tells them apart (COLMAP takes
    the pose of planar pairs from H for this reason). A homography candidate replaces the E
    pose only when strictly more points satisfy its epipolar constraint (Sampson error <=
    ``threshold``) and lie in front of both cameras, so a pose from a non-planar scene, which
    no homography explains, is kept as it is.
    """
    best = (R, t, in_front)
    if len(y0) < 8:
        return best
    cv2.setRNGSeed(seed)
    try:
        # USAC_DEFAULT: MAGSAC's noise scale assumes pixels (see estimate_essential).
        H, _ = cv2.findHomography(y0.astype(np.float64), y1.astype(np.float64),
                                  cv2.USAC_DEFAULT, threshold, maxIters=10000,
                                  confidence=0.9999)
    except cv2.error:
        return best
    if H is None or H.shape != (3, 3) or not np.all(np.isfinite(H)):
        return best
    for R_h, t_h in poses_from_homography(H):
        mask = cheirality_mask(R_h, t_h, y0, y1) & \
            (sampson_error(essential_from_pose(R_h, t_h), y0, y1) <= threshold)
        if mask.sum() > best[2].sum():
            best = (R_h, t_h, mask)
    return best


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


def evenly_spaced(counts: np.ndarray, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """For pairs of ``counts`` correspondences laid end to end, about ``max_points`` of each
    (every k-th, k = count // max_points): their indices in the whole and their pair's."""
    counts = np.asarray(counts, np.int64)
    steps = np.maximum(1, counts // max_points)
    taken = -(-counts // steps)  # ceil: indices 0, k, 2k, ... below the count
    pair = np.repeat(np.arange(len(counts)), taken)
    first = np.cumsum(taken) - taken
    index = (np.cumsum(counts) - counts)[pair] + (np.arange(len(pair)) - first[pair]) * steps[pair]
    return index, pair


def rotations_from_essentials(E: np.ndarray, y0: np.ndarray, y1: np.ndarray,
                              pair: np.ndarray) -> np.ndarray:
    """Per essential matrix E (P, 3, 3), the rotation of its pose that puts most of its
    correspondences (those of ``pair`` index k, in y0 and y1) in front of both cameras; the
    first such pose of ``decompose_essential``'s order. Depths from the two rays'
    least-squares intersection: the same choice as ``pose_from_essential`` at a fraction of
    the cost, for callers with many essential matrices."""
    U, _, Vt = np.linalg.svd(E)
    # An SVD may return reflections; E is only defined up to sign, so flip to rotations.
    U = U * np.sign(np.linalg.det(U))[:, None, None]
    Vt = Vt * np.sign(np.linalg.det(Vt))[:, None, None]
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R1, R2 = U @ W @ Vt, U @ W.T @ Vt
    t = U[:, :, 2] / np.linalg.norm(U[:, :, 2], axis=1, keepdims=True)
    R = np.stack([R1, R1, R2, R2], axis=1)  # (P, 4, 3, 3): decompose_essential's order
    t = np.stack([t, -t, t, -t], axis=1)
    h0, h1 = np.c_[y0, np.ones(len(y0))], np.c_[y1, np.ones(len(y1))]
    # z0 R h0 - z1 h1 = -t for the depths z0, z1, in the least-squares sense.
    a, b = np.einsum("nkab,nb->nka", R[pair], h0), -h1[:, None, :]
    aa, ab, bb = (a * a).sum(2), (a * b).sum(2), (b * b).sum(2)
    ra, rb = -(a * t[pair]).sum(2), -(b * t[pair]).sum(2)
    det = aa * bb - ab * ab
    with np.errstate(divide="ignore", invalid="ignore"):
        in_front = ((bb * ra - ab * rb) / det > 0) & ((aa * rb - ab * ra) / det > 0)
    counts = np.stack([np.bincount(pair, in_front[:, k], minlength=len(E)) for k in range(4)],
                      axis=1)
    return R[np.arange(len(E)), np.argmax(counts, axis=1)]


def fractions_fitting_rotations(R: np.ndarray, y0: np.ndarray, y1: np.ndarray,
                                pair: np.ndarray, threshold: np.ndarray) -> np.ndarray:
    """Per rotation R (P, 3, 3), the fraction of its correspondences (those of ``pair`` index
    k) within ``threshold[k]`` (Sampson error, normalised units) of the best epipolar
    geometry with that rotation: E = [t]x R, t the least-squares null vector of the
    constraints (R y0 x y1) . t = 0, refitted once on those that fit. 0 for a pair with
    fewer than 3 correspondences that fit."""
    n_pairs = len(R)
    h0, h1 = np.c_[y0, np.ones(len(y0))], np.c_[y1, np.ones(len(y1))]
    A = np.cross(np.einsum("nab,nb->na", R[pair], h0), h1)
    fit = np.ones(len(A), bool)
    alive = np.ones(n_pairs, bool)
    for _ in range(2):
        alive &= np.bincount(pair, fit, minlength=n_pairs) >= 3
        products = (A[:, :, None] * A[:, None, :]).reshape(-1, 9) * fit[:, None]
        AtA = np.stack([np.bincount(pair, column, minlength=n_pairs) for column in products.T],
                       axis=1).reshape(n_pairs, 3, 3)
        t = np.linalg.eigh(AtA)[1][:, :, 0]
        E = skew(t) @ R
        fit = sampson_error(E[pair], y0, y1) <= threshold[pair]
    fraction = np.bincount(pair, fit, minlength=n_pairs) / np.maximum(
        np.bincount(pair, minlength=n_pairs), 1)
    return np.where(alive, fraction, 0.0)

