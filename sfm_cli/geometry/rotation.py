"""Rotation helpers, vectorised over leading dimensions.

An angle-axis vector ``w`` is the rotation by ``|w|`` radians about ``w / |w|``; matrices
are proper rotations (``R.T @ R = I``, ``det R = 1``). Every function accepts arrays of
shape (..., 3) or (..., 3, 3) and keeps the leading dimensions. Quaternions are COLMAP's
(w, x, y, z), (..., 4), and are read and written only at the COLMAP file boundary.

    R = angle_axis_to_rotmat(np.array([0.0, 0.0, np.pi / 2]))    # 90 degrees about z
    w = rotmat_to_angle_axis(R)                                   # back to [0, 0, pi/2]
    rotation_angle_deg(R, np.eye(3))                              # 90.0
    skew(v) @ x == np.cross(v, x)
    q = rotmat_to_quaternion(R)                                   # (w, x, y, z), w >= 0
"""

from __future__ import annotations

import numpy as np

# Below this angle (radians) the Rodrigues coefficients use their Taylor series: the closed
# forms divide by the angle and lose precision as it goes to 0.
_SMALL_ANGLE = 1e-4


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix of v: ``skew(v) @ x == cross(v, x)``; (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=np.float64)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -z, y
    out[..., 1, 0], out[..., 1, 2] = z, -x
    out[..., 2, 0], out[..., 2, 1] = -y, x
    return out


def _vee(A: np.ndarray) -> np.ndarray:
    """The vector of the antisymmetric part, times 2: (A - A.T) as a vector; (..., 3)."""
    return np.stack([A[..., 2, 1] - A[..., 1, 2],
                     A[..., 0, 2] - A[..., 2, 0],
                     A[..., 1, 0] - A[..., 0, 1]], axis=-1)


def angle_axis_to_rotmat(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: angle-axis vectors (..., 3) to rotation matrices (..., 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    theta2 = np.sum(w * w, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    # R = cos(t) I + sin(t)/t [w]x + (1 - cos t)/t^2 w w^T; (1 - cos t) = 2 sin^2(t/2) keeps
    # the last coefficient accurate for small t.
    sin_over = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    one_minus_cos_over = np.where(small, 0.5 - theta2 / 24.0,
                                  2.0 * (np.sin(0.5 * safe) / safe) ** 2)
    R = sin_over[..., None, None] * skew(w)
    R += one_minus_cos_over[..., None, None] * (w[..., :, None] * w[..., None, :])
    R += np.cos(theta)[..., None, None] * np.eye(3)
    return R


def rotmat_to_angle_axis(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to angle-axis vectors (..., 3), angle in [0, pi].

    The angle is atan2(sin, cos), accurate everywhere. Up to 90 degrees the axis comes from
    the antisymmetric part (2 sin(t) n); beyond, where sin(t) vanishes towards pi, from the
    symmetric part (cos(t) I + (1 - cos t) n n^T), its sign from the antisymmetric part.
    """
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip(0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    vee = _vee(R)
    sin = 0.5 * np.linalg.norm(vee, axis=-1)
    theta = np.arctan2(sin, cos)

    # theta / (2 sin theta), with its Taylor series near 0.
    small = sin < _SMALL_ANGLE
    factor = np.where(small, 0.5 * (1.0 + theta**2 / 6.0), 0.5 * theta / np.where(small, 1.0, sin))
    w_near_zero = factor[..., None] * vee

    sym = 0.5 * (R + np.swapaxes(R, -1, -2))
    diag = np.diagonal(sym, axis1=-2, axis2=-1)
    k = np.argmax(diag, axis=-1)
    row = np.take_along_axis(sym, k[..., None, None], axis=-2)[..., 0, :]
    # sym[k, :] - cos e_k = (1 - cos) n_k n: normalized, it is +-n. Taking the row of the
    # largest diagonal entry makes n_k^2 >= 1/3, so the row is far from 0.
    axis = row - cos[..., None] * (np.arange(3) == k[..., None])
    axis /= np.maximum(np.linalg.norm(axis, axis=-1), 1e-300)[..., None]
    axis *= np.where(np.sum(axis * vee, axis=-1) < 0.0, -1.0, 1.0)[..., None]
    w_near_pi = theta[..., None] * axis

    return np.where((cos < 0.0)[..., None], w_near_pi, w_near_zero)


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """The angle of R_a R_b^T in degrees, (..., 3, 3) x (..., 3, 3) -> (...).

    atan2 of the sine and cosine, so that small angles are as accurate as large ones (the
    arccos of the trace loses half the digits near 0).
    """
    R = np.asarray(R_a, dtype=np.float64) @ np.swapaxes(np.asarray(R_b, dtype=np.float64), -1, -2)
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    sin = 0.5 * np.linalg.norm(_vee(R), axis=-1)
    return np.degrees(np.arctan2(sin, cos))


def quaternion_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) as (w, x, y, z), normalised first."""
    q = np.asarray(q, np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    R = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    return np.moveaxis(np.array(R), (0, 1), (-2, -1))


def rotmat_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4), (w, x, y, z) with w >= 0, of rotation matrices (..., 3, 3)."""
    R = np.asarray(R, np.float64)
    r = R.reshape(*R.shape[:-2], 9)
    xx, xy, xz, yx, yy, yz, zx, zy, zz = np.moveaxis(r, -1, 0)
    # Bar-Itzhack: the quaternion is the top eigenvector of this symmetric matrix; unlike
    # branchy formulas it is vectorised, stable near 180 degrees and tolerates a not quite
    # orthonormal R (it returns the nearest rotation).
    K = np.array([[xx - yy - zz, yx + xy, zx + xz, zy - yz],
                  [yx + xy, yy - xx - zz, zy + yz, xz - zx],
                  [zx + xz, zy + yz, zz - xx - yy, yx - xy],
                  [zy - yz, xz - zx, yx - xy, xx + yy + zz]]) / 3.0
    _, vecs = np.linalg.eigh(np.moveaxis(K, (0, 1), (-2, -1)))
    q = vecs[..., [3, 0, 1, 2], -1]  # eigh sorts ascending; (x, y, z, w) -> (w, x, y, z)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)
