"""Compiled loops of bundle adjustment's reduced camera system (numba), for the passes over
the observations that numpy would make a dozen times each: here once, on every core.

    RX, x_cam = camera_points(R, t, X, obs_point, image_start, RX, x_cam)
    U_blocks, g_blocks, V, g_points = normal_blocks(J_cams, r, RX, R, image_start,
                                                    obs_free_point, num_free_points, J_points)
    E, blocks = coupling(J_cams, J_points, L, obs_free_point, block_images, image_start,
                         pair_first, pair_second, group_start, E, blocks)
    rhs = coupling_times_points(E, h, obs_free_point, obs_cols, n_cols)
    E_dc = coupling_times_cameras(E, dc, obs_cols, E_dc)
    decrease = model_decrease(J_cams, J_points, r, dc, dp, obs_cols, obs_free_point, out)

The arrays are those of :mod:`sfm_cli.geometry.bundle_adjustment` (its docstring has the
algebra), observations sorted by image (``image_start``): J_cams (2, W, M) and J_points
(2, 3, M) the weighted Jacobians per pixel coordinate, E (M, 3, W) per observation its block
of B^T, ``blocks`` the blocks of B B^T in the order of its layout's ``block_index``. Every
output element is written by one thread, each sum in a fixed order: the result does not
depend on the number of threads.

Compiled on first use and cached beside this file (numba's ``cache=True``): the first run
after an install pays a few seconds, the others load the machine code in a fraction of one.
"""

from __future__ import annotations

import threading

import numba
import numpy as np

# numba's default thread pool takes one caller at a time; callers in several threads of one
# process wait for each other instead of aborting.
_LOCK = threading.Lock()


@numba.njit(cache=True, parallel=True)
def _camera_points(R, t, X, obs_point, image_start, RX, x_cam):  # pragma: no cover - compiled
    for i in numba.prange(len(image_start) - 1):
        for o in range(image_start[i], image_start[i + 1]):
            p = obs_point[o]
            for a in range(3):
                v = R[i, a, 0] * X[p, 0] + R[i, a, 1] * X[p, 1] + R[i, a, 2] * X[p, 2]
                RX[a, o] = v
                x_cam[a, o] = v + t[i, a]


@numba.njit(cache=True, parallel=True)
def _normal_blocks(J_cams, r, RX, R, image_start, obs_free_point, U_blocks, g_blocks,
                   J_points, V, g_points):  # pragma: no cover - compiled
    width, dummy = J_cams.shape[1], V.shape[1] - 1  # the dummy point: the fixed points' index
    for i in numba.prange(len(image_start) - 1):
        U_blocks[i] = 0.0
        g_blocks[i] = 0.0
        for o in range(image_start[i], image_start[i + 1]):
            for k in range(2):
                j0, j1, j2 = J_cams[k, 3, o], J_cams[k, 4, o], J_cams[k, 5, o]
                # x_cam = exp([dw]x) R X + t: d x_cam / d dw = -[R X]x, a row j -> (R X) x j
                J_cams[k, 0, o] = RX[1, o] * j2 - RX[2, o] * j1
                J_cams[k, 1, o] = RX[2, o] * j0 - RX[0, o] * j2
                J_cams[k, 2, o] = RX[0, o] * j1 - RX[1, o] * j0
                for a in range(3):  # d x_cam / d X = R: rows R^T j
                    J_points[k, a, o] = 0.0 if obs_free_point[o] == dummy else \
                        R[i, 0, a] * j0 + R[i, 1, a] * j1 + R[i, 2, a] * j2
                rk = r[k, o]
                for u in range(width):
                    ju = J_cams[k, u, o]
                    g_blocks[i, u] += ju * rk
                    for v in range(width):
                        U_blocks[i, u, v] += ju * J_cams[k, v, o]
    V[:] = 0.0
    g_points[:] = 0.0
    for o in range(J_cams.shape[2]):  # into the points: in observation order, one thread
        p = obs_free_point[o]
        for k in range(2):
            a0, a1, a2 = J_points[k, 0, o], J_points[k, 1, o], J_points[k, 2, o]
            V[0, p] += a0 * a0
            V[1, p] += a0 * a1
            V[2, p] += a0 * a2
            V[3, p] += a1 * a1
            V[4, p] += a1 * a2
            V[5, p] += a2 * a2
            rk = r[k, o]
            g_points[0, p] += a0 * rk
            g_points[1, p] += a1 * rk
            g_points[2, p] += a2 * rk


@numba.njit(cache=True)
def _coupling_times_points(E, h, obs_free_point, obs_cols, rhs):  # pragma: no cover
    for o in range(E.shape[0]):
        p = obs_free_point[o]
        for w in range(E.shape[2]):
            rhs[obs_cols[o, w]] += E[o, 0, w] * h[0, p] + E[o, 1, w] * h[1, p] \
                + E[o, 2, w] * h[2, p]


@numba.njit(cache=True, parallel=True)
def _coupling_times_cameras(E, dc, obs_cols, out):  # pragma: no cover - compiled
    for o in numba.prange(E.shape[0]):
        for b in range(3):
            acc = 0.0
            for w in range(E.shape[2]):
                acc += E[o, b, w] * dc[obs_cols[o, w]]
            out[b, o] = acc


@numba.njit(cache=True, parallel=True)
def _model_decrease(J_cams, J_points, r, dc, dp, obs_cols, obs_free_point, out):  # pragma: no cover
    for o in numba.prange(J_cams.shape[2]):
        p = obs_free_point[o]
        acc = 0.0
        for k in range(2):
            jd = J_points[k, 0, o] * dp[0, p] + J_points[k, 1, o] * dp[1, p] \
                + J_points[k, 2, o] * dp[2, p]
            for w in range(J_cams.shape[1]):
                jd += J_cams[k, w, o] * dc[obs_cols[o, w]]
            acc -= r[k, o] * jd + 0.5 * jd * jd
        out[o] = acc


@numba.njit(cache=True, parallel=True)
def _coupling(J_cams, J_points, L, obs_free_point, block_images, image_start, pair_first,
              pair_second, group_start, E, blocks):  # pragma: no cover - compiled
    width, m = J_cams.shape[1], J_cams.shape[2]
    # E_o = sum over the pixel's two rows k of (L_p^T J_p[k]^T) J_c[k]: (3, W).
    for o in numba.prange(m):
        p = obs_free_point[o]
        l00, l01, l02, l11, l12, l22 = L[0, p], L[1, p], L[2, p], L[3, p], L[4, p], L[5, p]
        E[o] = 0.0
        for k in range(2):
            a0, a1, a2 = J_points[k, 0, o], J_points[k, 1, o], J_points[k, 2, o]
            q0 = l00 * a0
            q1 = l01 * a0 + l11 * a1
            q2 = l02 * a0 + l12 * a1 + l22 * a2
            for w in range(width):
                c = J_cams[k, w, o]
                E[o, 0, w] += q0 * c
                E[o, 1, w] += q1 * c
                E[o, 2, w] += q2 * c
    n_own, n_groups = len(block_images), len(group_start) - 1
    # Each image of ``block_images``: its own block, the sum of E_o^T E_o over its observations.
    for k in numba.prange(n_own):
        i = block_images[k]
        blocks[k] = 0.0
        for o in range(image_start[i], image_start[i + 1]):
            for b in range(3):
                for u in range(width):
                    e = E[o, b, u]
                    for v in range(width):
                        blocks[k, u, v] += e * E[o, b, v]
    # Each group of co-visible pairs: the sum of E_first^T E_second, and its transpose.
    for g in numba.prange(n_groups):
        out = n_own + g
        blocks[out] = 0.0
        for q in range(group_start[g], group_start[g + 1]):
            f, s = pair_first[q], pair_second[q]
            for b in range(3):
                for u in range(width):
                    e = E[f, b, u]
                    for v in range(width):
                        blocks[out, u, v] += e * E[s, b, v]
        for u in range(width):
            for v in range(width):
                blocks[out + n_groups, v, u] = blocks[out, u, v]


def coupling(J_cams: np.ndarray, J_points: np.ndarray, L: np.ndarray,
             obs_free_point: np.ndarray, block_images: np.ndarray, image_start: np.ndarray,
             pair_first: np.ndarray, pair_second: np.ndarray, group_start: np.ndarray,
             E: np.ndarray, blocks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """E (M, 3, W) and the blocks ((I_b + 2 G), W, W) of B B^T, written into ``E`` and
    ``blocks``: the own block of each image of ``block_images``, then per group of co-visible
    observation pairs (pair_first[q], pair_second[q]) for q in [group_start[g],
    group_start[g + 1]) the sum of E_first^T E_second, then those transposed. L (6, P + 1):
    the points' factors."""
    with _LOCK:
        _coupling(J_cams, J_points, L, obs_free_point, block_images, image_start, pair_first,
                  pair_second, group_start, E, blocks)
    return E, blocks


def camera_points(R: np.ndarray, t: np.ndarray, X: np.ndarray, obs_point: np.ndarray,
                  image_start: np.ndarray, RX: np.ndarray, x_cam: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Per observation R X (3, M) and R X + t (3, M), into ``RX`` and ``x_cam``."""
    with _LOCK:
        _camera_points(R, t, X, obs_point, image_start, RX, x_cam)
    return RX, x_cam


def normal_blocks(J_cams: np.ndarray, r: np.ndarray, RX: np.ndarray, R: np.ndarray,
                  image_start: np.ndarray, obs_free_point: np.ndarray, num_free_points: int,
                  J_points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """From J_cams whose rows 3:6 hold d pixel / d x_cam (weighted), the rotation's rows
    0:3, J_points (zero for the fixed points, those of index ``num_free_points``), and the
    normal equations' parts: per image
    U_i = J_c^T J_c (I, W, W) and g_i = J_c^T r (I, W), per free point (and the dummy) the
    6 upper entries of J_p^T J_p and J_p^T r: (U_blocks, g_blocks, V, g_points)."""
    n_images, width = len(image_start) - 1, J_cams.shape[1]
    U_blocks, g_blocks = np.empty((n_images, width, width)), np.empty((n_images, width))
    V, g_points = np.empty((6, num_free_points + 1)), np.empty((3, num_free_points + 1))
    with _LOCK:
        _normal_blocks(J_cams, r, RX, R, image_start, obs_free_point, U_blocks, g_blocks,
                       J_points, V, g_points)
    return U_blocks, g_blocks, V, g_points


def coupling_times_points(E: np.ndarray, h: np.ndarray, obs_free_point: np.ndarray,
                          obs_cols: np.ndarray, num_cols: int) -> np.ndarray:
    """B h: per observation E_o^T h_p summed into its image's columns, (num_cols,)."""
    rhs = np.zeros(num_cols + 1)  # the last: the dummy column of held unknowns
    with _LOCK:
        _coupling_times_points(E, h, obs_free_point, obs_cols, rhs)
    return rhs[:-1]


def coupling_times_cameras(E: np.ndarray, dc: np.ndarray, obs_cols: np.ndarray,
                           out: np.ndarray) -> np.ndarray:
    """Per observation E_o dc_(its image's columns), (3, M) into ``out``; ``dc`` with the
    dummy column's 0 appended."""
    with _LOCK:
        _coupling_times_cameras(E, dc, obs_cols, out)
    return out


def model_decrease(J_cams: np.ndarray, J_points: np.ndarray, r: np.ndarray, dc: np.ndarray,
                   dp: np.ndarray, obs_cols: np.ndarray, obs_free_point: np.ndarray,
                   out: np.ndarray) -> float:
    """0.5 |r|^2 - 0.5 |r + J d|^2 for the step d = (dc with the dummy column's 0 appended,
    dp (3, P + 1)): per observation into ``out`` (M,), then summed in a fixed order."""
    with _LOCK:
        _model_decrease(J_cams, J_points, r, dc, dp, obs_cols, obs_free_point, out)
    return float(np.sum(out))


def compile_all() -> None:
    """Compile (or load from the cache) every kernel, with the argument types bundle
    adjustment passes: `scripts/setup.sh` runs it so that no command pays the compilation."""
    m, n_images, width = 4, 2, 6
    index = np.array([0, 1, 0, 1], np.int64)
    image_start = np.array([0, 2, 4], np.int64)
    R, t, X = np.tile(np.eye(3), (n_images, 1, 1)), np.zeros((n_images, 3)), np.ones((2, 3))
    RX, x_cam = camera_points(R, t, X, index, image_start, np.empty((3, m)), np.empty((3, m)))
    J_cams, r, J_points = np.ones((2, width, m)), np.ones((2, m)), np.empty((2, 3, m))
    normal_blocks(J_cams, r, RX, R, image_start, index, 2, J_points)
    L, E = np.ones((6, 3)), np.empty((m, 3, width))
    pairs = np.array([0, 1], np.int64)
    coupling(J_cams, J_points, L, index, np.arange(n_images), image_start, pairs, pairs + 2,
             np.array([0, 2], np.int64), E, np.empty((n_images + 2, width, width)))
    obs_cols = np.zeros((m, width), np.int32)
    coupling_times_points(E, np.ones((3, 3)), index, obs_cols, 1)
    coupling_times_cameras(E, np.zeros(2), obs_cols, np.empty((3, m)))
    model_decrease(J_cams, J_points, r, np.zeros(2), np.zeros((3, 3)), obs_cols, index,
                   np.empty(m))
