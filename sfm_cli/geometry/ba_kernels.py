"""Compiled loops of bundle adjustment's reduced camera system, for the passes over the
observations that numpy would make a dozen times each: here once.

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
of B^T, ``blocks`` the blocks of B B^T in the order of its layout's ``block_index``.

The loops themselves are :mod:`sfm_cli.geometry.ba_loops`, compiled two ways: a process
runs them from their ahead-of-time build (one thread, no numba to import) until the time
this has cost over numba's threads (modelled, ``extra_seconds``) reaches what loading numba
costs, then just in time by numba on every core. The load, about 0.7 s once (numba's import
and its cached machine code), is what a scene of a dozen images would not earn back. Without
the ahead-of-time build (no C compiler at set-up, or a changed ba_loops.py) every call takes
numba's. The choice depends on the calls' sizes only, and both give the same numbers.
"""

from __future__ import annotations

import hashlib
import importlib
import threading
from pathlib import Path
from types import ModuleType

import numpy as np

LOOPS = ("camera_points", "normal_blocks", "coupling", "coupling_times_points",
         "coupling_times_cameras", "model_decrease")
LOOPS_SOURCE = Path(__file__).with_name("ba_loops.py")
# Ski rental: the ahead-of-time loops run on one thread until what that has cost over
# numba's threads would pay numba's load (its import and cached machine code, about 0.7 s);
# then numba's, for good. A process that does little never imports numba, one that does much
# pays at most about twice the load. The extra cost of one thread grows with a call's size
# (parallel loops pay their start-up on each call): modelled as 56 ns per observation at
# 100,000 observations a call and more, in proportion below (docs/DECISIONS.md: 56 ns at
# 100,000 and 37 ns at 20,000 in whole adjustments on 2 cores; whole runs of up to 73 million
# observation passes, their calls under 41,000, were no slower on one thread).
NUMBA_LOAD_SECONDS = 0.7
EXTRA_SECONDS_PER_OBSERVATION = 56e-9
FULLY_PARALLEL_OBSERVATIONS = 100_000

# numba's default thread pool takes one caller at a time; callers in several threads of one
# process wait for each other instead of aborting.
_LOCK = threading.Lock()


def ahead_of_time_name() -> str:
    """The module name of ba_loops.py's ahead-of-time build: a changed source has none."""
    return "_ba_loops_" + hashlib.sha256(LOOPS_SOURCE.read_bytes()).hexdigest()[:16]


def _ahead_of_time() -> ModuleType | None:
    try:
        return importlib.import_module(f".{ahead_of_time_name()}", __package__)
    except ImportError:
        return None


_AHEAD_OF_TIME = _ahead_of_time()
_ahead_of_time_extra = 0.0  # the seconds one thread has cost so far over numba's, modelled
_just_in_time = False  # numba's loops from now on (loaded, or compile_all's)


def extra_seconds(num_observations: int) -> float:
    """What a call over this many observations costs on one thread over numba's threads."""
    share = min(1.0, num_observations / FULLY_PARALLEL_OBSERVATIONS)
    return num_observations * EXTRA_SECONDS_PER_OBSERVATION * share


def _loops(num_observations: int) -> ModuleType:
    """The compiled loops for a call over this many observations (under ``_LOCK``)."""
    global _ahead_of_time_extra, _just_in_time
    extra = extra_seconds(num_observations)
    if _AHEAD_OF_TIME is not None and not _just_in_time \
            and _ahead_of_time_extra + extra <= NUMBA_LOAD_SECONDS:
        _ahead_of_time_extra += extra
        return _AHEAD_OF_TIME
    _just_in_time = True
    from . import ba_loops  # numba's import and its cached code: about 0.7 s, once

    return ba_loops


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
        _loops(J_cams.shape[2]).coupling(J_cams, J_points, L, obs_free_point, block_images,
                                         image_start, pair_first, pair_second, group_start,
                                         E, blocks)
    return E, blocks


def camera_points(R: np.ndarray, t: np.ndarray, X: np.ndarray, obs_point: np.ndarray,
                  image_start: np.ndarray, RX: np.ndarray, x_cam: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Per observation R X (3, M) and R X + t (3, M), into ``RX`` and ``x_cam``."""
    with _LOCK:
        _loops(len(obs_point)).camera_points(R, t, X, obs_point, image_start, RX, x_cam)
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
        _loops(J_cams.shape[2]).normal_blocks(J_cams, r, RX, R, image_start, obs_free_point,
                                              U_blocks, g_blocks, J_points, V, g_points)
    return U_blocks, g_blocks, V, g_points


def coupling_times_points(E: np.ndarray, h: np.ndarray, obs_free_point: np.ndarray,
                          obs_cols: np.ndarray, num_cols: int) -> np.ndarray:
    """B h: per observation E_o^T h_p summed into its image's columns, (num_cols,)."""
    rhs = np.zeros(num_cols + 1)  # the last: the dummy column of held unknowns
    with _LOCK:
        _loops(len(E)).coupling_times_points(E, h, obs_free_point, obs_cols, rhs)
    return rhs[:-1]


def coupling_times_cameras(E: np.ndarray, dc: np.ndarray, obs_cols: np.ndarray,
                           out: np.ndarray) -> np.ndarray:
    """Per observation E_o dc_(its image's columns), (3, M) into ``out``; ``dc`` with the
    dummy column's 0 appended."""
    with _LOCK:
        _loops(len(E)).coupling_times_cameras(E, dc, obs_cols, out)
    return out


def model_decrease(J_cams: np.ndarray, J_points: np.ndarray, r: np.ndarray, dc: np.ndarray,
                   dp: np.ndarray, obs_cols: np.ndarray, obs_free_point: np.ndarray,
                   out: np.ndarray) -> float:
    """0.5 |r|^2 - 0.5 |r + J d|^2 for the step d = (dc with the dummy column's 0 appended,
    dp (3, P + 1)): per observation into ``out`` (M,), then summed in a fixed order."""
    with _LOCK:
        _loops(J_cams.shape[2]).model_decrease(J_cams, J_points, r, dc, dp, obs_cols,
                                               obs_free_point, out)
    return float(np.sum(out))


def compile_all() -> None:
    """Compile (or load from numba's cache) every loop just in time, with the argument types
    bundle adjustment passes: `scripts/setup.sh` runs it (``python -m
    sfm_cli.geometry.ba_loops``) so that no command pays the compilation."""
    global _just_in_time
    _just_in_time = True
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
