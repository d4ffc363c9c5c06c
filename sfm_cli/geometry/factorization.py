"""Tomasi-Kanade factorization: motion and structure of points tracked through every frame of
a window, under an affine camera, from one SVD.

    fac = factorize(W)             # W (2F, P): rows x_f, y_f of frame f, a column per point
    fac.R, fac.scale, fac.offset   # (F, 3, 3), (F,), (F, 2): x_f = scale_f R_f[:2] X + offset_f
    fac.points                     # (P, 3), centred at the origin
    fac.rmse                       # reprojection error of the affine model, in W's units
    R, t = perspective_poses(fac)  # world-to-camera poses, depth 1 / scale (W normalised)

The steps (Tomasi and Kanade 1992; the metric upgrade of Poelman and Kanade's scaled
orthography, so each frame keeps its own scale):

1. Centring: each row of W minus its mean, the image of the points' centroid (the affine
   camera's translation).
2. Rank 3: the centred W is M S with M (2F, 3), S (3, P); the SVD's three largest singular
   values give M = U sqrt(s), S = sqrt(s) V^T, up to any invertible A: (M A, A^-1 S).
   ``s_3`` at the level of the noise (``s_4``), or zero, means the points span less than 3D
   (a plane): :class:`DegenerateInput`.
3. Metric upgrade: A is fixed up to a rotation by the orthonormality of each frame's camera
   rows i_f, j_f = rows of M A: |i_f| = |j_f| and i_f . j_f = 0, with |i_1| = 1 for the scale.
   Linear in the 6 unknowns of the symmetric Q = A A^T, solved by least squares; A is the
   Cholesky factor of Q, or of the nearest positive definite matrix (eigenvalues clipped)
   when noise makes Q indefinite.
4. Cameras: R_f from i_f, j_f (normalised, orthogonalised, r3 = r1 x r2). The gauge is the
   first camera's frame: every rotation is multiplied by R_1^T so that R_1 = I, and the
   points by R_1. What remains is the reflection of the affine camera (the Necker reversal:
   D R_f D with D = diag(1, 1, -1) and D X project the same), which the affine data cannot
   decide: :func:`mirrored` gives the other solution, and a perspective adjustment of both
   (the caller's) decides.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

MIN_FRAMES = 4  # fewer frames leave Q's 6 unknowns underdetermined (with the scale) or barely
MIN_POINTS = 4  # rank 3 of the centred W needs 4 points in general position
RANK_TOLERANCE = 1e-9  # s_3 / s_1 below this: no third dimension at all
NOISE_FACTOR = 3.0  # s_3 less than this times s_4: the third dimension is the noise's
MIN_EIGENVALUE = 1e-9  # the nearest positive definite Q: eigenvalues at least this x the largest


class DegenerateInput(ValueError):
    """Too few frames or points, or a structure of rank below 3 (a plane)."""


@dataclass(frozen=True)
class Factorization:
    R: np.ndarray  # (F, 3, 3) rotation of each frame, R[0] = I
    scale: np.ndarray  # (F,) scale of each frame's affine camera
    offset: np.ndarray  # (F, 2) the image of the points' centroid
    points: np.ndarray  # (P, 3), centroid at the origin
    singular_values: np.ndarray  # of the centred W
    rmse: float  # of the metric affine model, in W's units

    def project(self) -> np.ndarray:
        """W as the affine model predicts it, (2F, P)."""
        rows = self.scale[:, None, None] * self.R[:, :2, :]  # (F, 2, 3)
        proj = np.einsum("fij,pj->fip", rows, self.points) + self.offset[:, :, None]
        return proj.reshape(-1, self.points.shape[0])


def centred_rank3(W: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(offsets (F, 2), M (2F, 3), S (3, P), singular values) of W; DegenerateInput for too
    few frames or points or a rank below 3."""
    W = np.asarray(W, np.float64)
    if W.ndim != 2 or W.shape[0] % 2:
        raise DegenerateInput(f"the measurement matrix must be (2F, P), got {W.shape}")
    frames, points = W.shape[0] // 2, W.shape[1]
    if frames < MIN_FRAMES or points < MIN_POINTS:
        raise DegenerateInput(f"factorization needs at least {MIN_FRAMES} frames and "
                              f"{MIN_POINTS} points seen in all of them, got {frames} frames "
                              f"and {points} points")
    if not np.all(np.isfinite(W)):
        raise DegenerateInput("the measurement matrix has non-finite values")
    centre = W.mean(axis=1)
    U, s, Vt = np.linalg.svd(W - centre[:, None], full_matrices=False)
    noise = s[3] if len(s) > 3 else 0.0
    if len(s) < 3 or s[2] <= RANK_TOLERANCE * s[0] or s[2] < NOISE_FACTOR * noise:
        ratio = s[2] / s[0] if len(s) >= 3 and s[0] > 0 else 0.0
        raise DegenerateInput(
            f"the tracks span less than three dimensions (singular values s3/s1 = {ratio:.2e}"
            + (f", s3/s4 = {s[2] / noise:.2f}" if noise > 0 else "")
            + "): a planar scene, or no motion; factorization needs depth")
    root = np.sqrt(s[:3])
    return centre.reshape(frames, 2), U[:, :3] * root, root[:, None] * Vt[:3], s


def _sym_coefficients(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rows c with c . q = a^T Q b for q = (Q00, Q01, Q02, Q11, Q12, Q22), a and b (N, 3)."""
    return np.column_stack([a[:, 0] * b[:, 0], a[:, 0] * b[:, 1] + a[:, 1] * b[:, 0],
                            a[:, 0] * b[:, 2] + a[:, 2] * b[:, 0], a[:, 1] * b[:, 1],
                            a[:, 1] * b[:, 2] + a[:, 2] * b[:, 1], a[:, 2] * b[:, 2]])


def metric_upgrade(M: np.ndarray) -> np.ndarray:
    """The A (3, 3) that makes each frame's rows of ``M @ A`` orthogonal and of equal norm,
    the first frame's of norm 1: Q = A A^T by linear least squares, A its Cholesky factor
    (of the nearest positive definite Q when noise makes it indefinite)."""
    i, j = M[0::2], M[1::2]
    rows = np.vstack([_sym_coefficients(i, i) - _sym_coefficients(j, j),
                      _sym_coefficients(i, j), _sym_coefficients(i[:1], i[:1])])
    rhs = np.zeros(len(rows))
    rhs[-1] = 1.0
    # The scale equation weighted like all the others together: it only sets the gauge.
    weight = np.ones(len(rows))
    weight[-1] = np.sqrt(len(rows))
    q, *_ = np.linalg.lstsq(rows * weight[:, None], rhs * weight, rcond=None)
    Q = np.array([[q[0], q[1], q[2]], [q[1], q[3], q[4]], [q[2], q[4], q[5]]])
    values, vectors = np.linalg.eigh(Q)
    if values[-1] <= 0:
        raise DegenerateInput("the orthonormality constraints have no positive solution: "
                              "the tracks do not fit an affine camera")
    values = np.maximum(values, MIN_EIGENVALUE * values[-1])
    return np.linalg.cholesky((vectors * values) @ vectors.T)


def rotations_of(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (F, 3, 3), scale (F,)) of the metric camera rows M (2F, 3)."""
    i, j = M[0::2], M[1::2]
    ni, nj = np.linalg.norm(i, axis=1), np.linalg.norm(j, axis=1)
    # i and j are orthogonal up to noise: the nearest orthonormal pair of rows (from the SVD
    # of the 2x3 block) splits the correction between them rather than keep i exact.
    blocks = np.stack([i / ni[:, None], j / nj[:, None]], axis=1)  # (F, 2, 3)
    U, _, Vt = np.linalg.svd(blocks, full_matrices=False)
    rows = U @ Vt
    r1, r2 = rows[:, 0], rows[:, 1]
    R = np.stack([r1, r2, np.cross(r1, r2)], axis=1)
    return R, (ni + nj) / 2.0


def factorize(W: np.ndarray) -> Factorization:
    """Motion and structure of W (2F, P) under a scaled orthographic camera (see the
    module's docstring); raises DegenerateInput."""
    offset, M, _, s = centred_rank3(W)
    A = metric_upgrade(M)
    R, scale = rotations_of(M @ A)
    # Points from the rotations and scales (least squares per point) rather than A^-1 S:
    # the same up to noise, and consistent with the cameras as they are used.
    rows = (scale[:, None, None] * R[:, :2, :]).reshape(-1, 3)
    centred = np.asarray(W, np.float64) - offset.reshape(-1)[:, None]
    X, *_ = np.linalg.lstsq(rows, centred, rcond=None)
    X = X.T
    first = R[0]
    R = R @ first.T
    X = X @ first.T
    fac = Factorization(R, scale, offset, X, s, 0.0)
    residual = fac.project() - np.asarray(W, np.float64)
    rmse = float(np.sqrt(np.mean(np.sum(residual.reshape(-1, 2, residual.shape[1]) ** 2,
                                        axis=1))))
    return replace(fac, rmse=rmse)


def mirrored(fac: Factorization) -> Factorization:
    """The other solution of the affine reflection: D R_f D and D X, D = diag(1, 1, -1)."""
    D = np.diag([1.0, 1.0, -1.0])
    return replace(fac, R=D @ fac.R @ D, points=fac.points @ D)


def perspective_poses(fac: Factorization) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R (F, 3, 3), t (F, 3)) of a perspective camera that the affine one
    approximates, for W in normalised coordinates: the points' centroid (the origin) at
    depth 1 / scale_f on the ray through offset_f."""
    depth = 1.0 / fac.scale
    t = np.column_stack([fac.offset * depth[:, None], depth])
    return fac.R.copy(), t
