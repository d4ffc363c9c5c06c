"""Triangulation of points from posed views, vectorised over many points at once.

Observations are normalised image points y (undistorted, z = 1) of world-to-camera poses
(R, t). Multi-view problems are given as flat observation arrays grouped by point:

    X = triangulate_dlt(obs_point, R[obs_img], t[obs_img], y, num_points)
    X = refine_points(X, obs_point, R[obs_img], t[obs_img], y)       # least reprojection error
    angle = max_triangulation_angle(X, obs_point, centers[obs_img])   # degrees
"""

from __future__ import annotations

import numpy as np


def triangulate_two_view(R0: np.ndarray, t0: np.ndarray, R1: np.ndarray, t1: np.ndarray,
                         y0: np.ndarray, y1: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of correspondences y0 <-> y1 between two poses."""
    n = len(y0)
    obs_point = np.repeat(np.arange(n), 2)
    R = np.stack([R0, R1])[np.tile([0, 1], n)]
    t = np.stack([t0, t1])[np.tile([0, 1], n)]
    y = np.stack([y0, y1], axis=1).reshape(-1, 2)
    return triangulate_dlt(obs_point, R, t, y, n)


def triangulate_dlt(obs_point: np.ndarray, R: np.ndarray, t: np.ndarray, y: np.ndarray,
                    num_points: int) -> np.ndarray:
    """Homogeneous DLT per point: the smallest eigenvector of the summed A^T A (4x4).

    Each observation contributes the rows ``y_x P_3 - P_1`` and ``y_y P_3 - P_2`` of
    ``P = [R | t]``; rows are not reweighted, which is adequate as a start for refinement.
    """
    P = np.concatenate([R, t[:, :, None]], axis=2)  # (M, 3, 4)
    rows = np.stack([y[:, 0:1] * P[:, 2] - P[:, 0], y[:, 1:2] * P[:, 2] - P[:, 1]], axis=1)
    AtA = np.einsum("mki,mkj->mij", rows, rows)
    normal = np.zeros((num_points, 4, 4))
    np.add.at(normal, obs_point, AtA)
    _, vecs = np.linalg.eigh(normal)
    Xh = vecs[:, :, 0]
    w = Xh[:, 3]
    w = np.where(np.abs(w) < 1e-12, np.copysign(1e-12, w + 1e-300), w)
    return Xh[:, :3] / w[:, None]


def refine_points(X: np.ndarray, obs_point: np.ndarray, R: np.ndarray, t: np.ndarray,
                  y: np.ndarray, iterations: int = 5) -> np.ndarray:
    """Gauss-Newton on the normalised reprojection error of each point, poses fixed."""
    X = X.copy()
    num_points = len(X)
    for _ in range(iterations):
        Xc = np.einsum("mij,mj->mi", R, X[obs_point]) + t
        z = np.where(np.abs(Xc[:, 2]) < 1e-9, 1e-9, Xc[:, 2])
        r = Xc[:, :2] / z[:, None] - y
        # d(x/z, y/z)/dXc, then chain with dXc/dX = R.
        J_proj = np.zeros((len(z), 2, 3))
        J_proj[:, 0, 0] = 1 / z
        J_proj[:, 1, 1] = 1 / z
        J_proj[:, :, 2] = -Xc[:, :2] / (z**2)[:, None]
        J = J_proj @ R
        JtJ = np.zeros((num_points, 3, 3))
        Jtr = np.zeros((num_points, 3))
        np.add.at(JtJ, obs_point, np.einsum("mki,mkj->mij", J, J))
        np.add.at(Jtr, obs_point, np.einsum("mki,mk->mi", J, r))
        JtJ += 1e-12 * np.eye(3)
        ok = np.linalg.cond(JtJ) < 1e12
        step = np.zeros_like(X)
        step[ok] = np.linalg.solve(JtJ[ok], -Jtr[ok][:, :, None])[:, :, 0]
        X += step
        if np.abs(step).max(initial=0.0) < 1e-12:
            break
    return X


def point_depths(X: np.ndarray, obs_point: np.ndarray, R: np.ndarray, t: np.ndarray
                 ) -> np.ndarray:
    """Depth of each observation's point in its camera."""
    return np.einsum("mj,mj->m", R[:, 2], X[obs_point]) + t[:, 2]


def max_triangulation_angle(X: np.ndarray, obs_point: np.ndarray, centers: np.ndarray
                            ) -> np.ndarray:
    """Per point, the largest angle (deg) between two of its viewing rays."""
    order = np.argsort(obs_point, kind="stable")
    point_sorted = obs_point[order]
    rays = centers[order] - X[point_sorted]
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-300)
    first, second = pairs_within_groups(point_sorted)
    cos = np.einsum("ij,ij->i", rays[first], rays[second])
    min_cos = np.ones(len(X))
    np.minimum.at(min_cos, point_sorted[first], cos)
    return np.degrees(np.arccos(np.clip(min_cos, -1.0, 1.0)))


def pairs_within_groups(sorted_groups: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All index pairs (i < j) of equal values in a sorted array, without a Python loop."""
    n = len(sorted_groups)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    starts = np.flatnonzero(np.r_[True, sorted_groups[1:] != sorted_groups[:-1]])
    lengths = np.diff(np.r_[starts, n])
    group_of = np.repeat(np.arange(len(starts)), lengths)
    # Element i pairs with the elements after it in its group.
    after = starts[group_of] + lengths[group_of] - np.arange(n) - 1
    first = np.repeat(np.arange(n), after)
    offsets = np.arange(len(first)) - np.repeat(np.cumsum(after) - after, after)
    second = first + 1 + offsets
    return first, second
