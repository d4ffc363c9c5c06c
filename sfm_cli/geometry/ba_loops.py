"""The loops of bundle adjustment's reduced camera system, in numba's subset of Python: see
:mod:`sfm_cli.geometry.ba_kernels`, which calls them, for what each computes.

Compiled two ways from this one source. Ahead of time, by ``build_ahead_of_time`` (numba's
``pycc``; `scripts/setup.sh` runs ``python -m sfm_cli.geometry.ba_loops``): an extension
module named after this file's hash, loaded without numba, its loops on one thread. Just in
time, by numba (``cache=True``, parallel over images, observations or image pairs): importing
numba and loading the cached machine code costs a process about 0.7 s, which only large
problems earn back. Every output element is written by one iteration and every sum runs in a
fixed order, so both give the same numbers, whatever the number of threads.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numba

from .ba_kernels import LOOPS, ahead_of_time_name


@numba.njit(cache=True, parallel=True)
def camera_points(R, t, X, obs_point, image_start, RX, x_cam):  # pragma: no cover - compiled
    for i in numba.prange(len(image_start) - 1):
        for o in range(image_start[i], image_start[i + 1]):
            p = obs_point[o]
            for a in range(3):
                v = R[i, a, 0] * X[p, 0] + R[i, a, 1] * X[p, 1] + R[i, a, 2] * X[p, 2]
                RX[a, o] = v
                x_cam[a, o] = v + t[i, a]


@numba.njit(cache=True, parallel=True)
def normal_blocks(J_cams, r, RX, R, image_start, obs_free_point, U_blocks, g_blocks,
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
def coupling_times_points(E, h, obs_free_point, obs_cols, rhs):  # pragma: no cover
    for o in range(E.shape[0]):
        p = obs_free_point[o]
        for w in range(E.shape[2]):
            rhs[obs_cols[o, w]] += E[o, 0, w] * h[0, p] + E[o, 1, w] * h[1, p] \
                + E[o, 2, w] * h[2, p]


@numba.njit(cache=True, parallel=True)
def coupling_times_cameras(E, dc, obs_cols, out):  # pragma: no cover - compiled
    for o in numba.prange(E.shape[0]):
        for b in range(3):
            acc = 0.0
            for w in range(E.shape[2]):
                acc += E[o, b, w] * dc[obs_cols[o, w]]
            out[b, o] = acc


@numba.njit(cache=True, parallel=True)
def model_decrease(J_cams, J_points, r, dc, dp, obs_cols, obs_free_point, out):  # pragma: no cover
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
def coupling(J_cams, J_points, L, obs_free_point, block_images, image_start, pair_first,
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


def build_ahead_of_time(output_dir: Path = Path(__file__).parent) -> Path:
    """Compile every loop ahead of time, with the argument types that the just-in-time
    loops got from ``ba_kernels.compile_all``, run before (C-contiguous arrays, one
    signature each)."""
    from . import ba_loops  # this module, also when it runs as __main__

    name = ahead_of_time_name()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pycc's pending deprecation
        from numba.pycc import CC

        cc = CC(name)
        cc.output_dir = str(output_dir)
        # pycc's default target, a generic CPU of the architecture: the build still runs
        # if the environment moves to an older CPU. Without fast-math neither build fuses
        # or reorders floating-point operations, so both give the same numbers.
        for loop_name in LOOPS:
            loop = getattr(ba_loops, loop_name)
            (signature,) = loop.signatures
            cc.export(loop_name, numba.types.void(*signature))(loop.py_func)
        cc.compile()
    for old in output_dir.glob("_ba_loops_*"):  # the builds of earlier sources
        if not old.name.startswith(name + "."):
            old.unlink()
    return output_dir


def main() -> int:
    """Set-up's step: numba's loops compiled into its cache (a failure is fatal), then the
    ahead-of-time build, without which every call takes numba's (said, not fatal)."""
    from . import ba_kernels

    ba_kernels.compile_all()
    try:
        build_ahead_of_time()
    except Exception as err:  # no C compiler, or a numba without pycc
        print(f"setup: no ahead-of-time build of the adjustment's loops ({err}); every "
              "adjustment imports numba", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
