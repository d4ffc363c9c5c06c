"""Sparse bundle adjustment: Levenberg-Marquardt with the points eliminated (Schur complement).

Conventions: poses are world-to-camera, ``x_cam = R X + t``; intrinsics are COLMAP's models
and parameter order (see ``camera_models``). The residual of an observation is
``project(camera, R X + t) - xy`` in pixels and the cost is Ceres': ``0.5 * sum rho(|r|^2)``
with the robust loss rho at a scale in pixels. Poses are updated on the left,
``R <- exp([dw]x) R``, ``t <- t + dt``; points and intrinsics additively.

    problem = BAProblem(camera_models=["SIMPLE_RADIAL"], camera_params=[params],
                        image_camera=np.zeros(n_images, int), R=R, t=t, points=X,
                        obs_image=obs_image, obs_point=obs_point, obs_xy=obs_xy,
                        fixed_images=first_only, fixed_points=None,
                        refine_params=[np.array([0, 3])], fixed_scale_image=1)
    summary = bundle_adjust(problem, BAOptions(loss="cauchy", loss_scale=1.0))
    summary.final_rmse_px, problem.R, problem.points           # updated in place

The gauge (7 dof) is the caller's: hold one image (``fixed_images``) and one translation
coordinate of another (``fixed_scale_image``, ``fixed_scale_coord``), or only the damping
keeps the null space finite.

The linear algebra. Unknowns split into the camera side c (6 per free image, minus the
gauge coordinate, plus the refined intrinsics of each camera) and the free points p. With
the robust weights folded into residuals and Jacobians (sqrt(rho') scaling, which is what
Ceres' corrector does for these losses, their rho'' being <= 0), the damped normal
equations are

    [U  W ] [dc]     [g_c]        U = J_c^T J_c + lambda D_c,  W = J_c^T J_p,
    [W' V ] [dp] = - [g_p],       V = J_p^T J_p + lambda D_p = blockdiag(V_p) (3 x 3).

With L_p the upper-triangular factor of V_p^-1 (L_p L_p^T = V_p^-1, closed form per 3x3
block) and B = W blockdiag(L_p), the points are eliminated by

    (U - B B^T) dc = -(g_c - B L^T g_p),    dp = -L (L^T g_p + B^T dc).

B has the sparsity of W: an observation o of point p in image i contributes a block E_o
(3 x (6 + refined intrinsics)) to the columns of image i and of its camera. B B^T is summed
block by block, as Ceres' Schur complement does: per image pair (i, j) the products E_o^T E_o'
over the points both see; its cost grows with the co-visible pairs of observations, not with
images x points. The passes over the observations (Jacobian blocks, E, B B^T, the products
with E) are compiled loops on every core (``ba_kernels``); the rest is numpy. The reduced
system is solved by dense Cholesky, or for many unknowns, or few coupled image pairs, by
sparse SuperLU. The trust region is Ceres' Levenberg-Marquardt: lambda = 1 / radius, D the
diagonal of J^T J clamped to [1e-6, 1e32], the radius grown by 1 / max(1/3, 1 - (2 rho -
1)^3) on success and shrunk by a doubling factor on failure; termination by Ceres' function,
gradient and parameter tolerances.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from . import camera_models
from .ba_kernels import (
    camera_points,
    coupling,
    coupling_times_cameras,
    coupling_times_points,
    model_decrease,
    normal_blocks,
)
from .rotation import angle_axis_to_rotmat

if TYPE_CHECKING:
    import scipy.sparse

LOSSES = ("trivial", "huber", "soft_l1", "cauchy")

# Camera-frame depths are clamped to this so that a point behind a camera keeps a finite
# (huge) residual that the robust loss turns down; its Jacobian is zeroed.
MIN_DEPTH = 1e-8

# Ceres' Levenberg-Marquardt defaults.
_INITIAL_RADIUS = 1e4
_MAX_RADIUS = 1e16
_MIN_RADIUS = 1e-32
_MIN_DIAGONAL = 1e-6
_MAX_DIAGONAL = 1e32
_MIN_RELATIVE_DECREASE = 1e-3

# The reduced camera system is held dense and factored by Cholesky up to this many unknowns;
# above, sparse and factored by SuperLU. Sparse too from _SPARSE_SOLVE_MIN_UNKNOWNS when at
# most _SPARSE_SOLVE_MAX_FILL of the image pairs see common points, as along a street or a
# drive: there SuperLU's factor is several times faster than the dense one (measured in
# docs/DECISIONS.md).
_DENSE_SOLVE_MAX_UNKNOWNS = 2000
_SPARSE_SOLVE_MIN_UNKNOWNS = 600
_SPARSE_SOLVE_MAX_FILL = 0.15
# Up to this many unknowns numpy's LU solves the dense system (its Cholesky only tests it):
# slower than LAPACK's Cholesky solve above 100 unknowns, but scipy.linalg's import (0.12-0.2
# s) costs more than all the small systems of a run of a dozen images.
_NUMPY_SOLVE_MAX_UNKNOWNS = 150


def _sparse():
    """scipy.sparse (with its linalg), imported for the first sparse problem only: at the top,
    every command paid for the import (measured in docs/DECISIONS.md)."""
    import scipy.sparse
    import scipy.sparse.linalg

    return scipy.sparse

# A point block's Cholesky pivots are kept above this fraction of its diagonal: a point
# seen along a single ray has a singular block, which the damping alone may not lift.
_MIN_RELATIVE_PIVOT = 1e-12


@dataclass
class BAProblem:
    camera_models: list[str]  # per camera
    camera_params: list[np.ndarray]  # per camera, COLMAP order; updated in place
    image_camera: np.ndarray  # (I,) camera index of each image
    R: np.ndarray  # (I, 3, 3) world-to-camera
    t: np.ndarray  # (I, 3)
    points: np.ndarray  # (P, 3)
    obs_image: np.ndarray  # (M,) image index
    obs_point: np.ndarray  # (M,) point index
    obs_xy: np.ndarray  # (M, 2) measured pixels
    fixed_images: np.ndarray  # (I,) bool: pose held constant
    fixed_points: np.ndarray | None  # (P,) bool or None (all free)
    refine_params: list[np.ndarray]  # per camera, indices of params to refine (empty: fixed)
    fixed_scale_image: int = -1  # gauge: if >= 0, this image's translation component
    fixed_scale_coord: int = 0  # `fixed_scale_coord` is held (fixes the scale)


@dataclass
class BAOptions:
    loss: str = "cauchy"  # trivial | huber | soft_l1 | cauchy, on |r|^2 as Ceres
    loss_scale: float = 1.0  # pixels
    max_iterations: int = 100
    function_tolerance: float = 1e-6  # relative cost decrease to stop
    # ... or this larger one (0: none), once the step moves no projection by more than
    # settled_intrinsics_px through the refined intrinsics: a focal length creeps along its
    # ill-conditioned direction, so a loose tolerance alone stops it short, but once it
    # has settled the last iterations only crawl outlying points along the robust loss.
    settled_function_tolerance: float = 0.0
    settled_intrinsics_px: float = 1e-4
    gradient_tolerance: float = 1e-10
    parameter_tolerance: float = 1e-8


@dataclass
class BASummary:
    initial_cost: float  # 0.5 * sum rho(|r|^2), as Ceres
    final_cost: float
    initial_rmse_px: float  # over observations, without loss
    final_rmse_px: float
    iterations: int
    time_s: float
    termination: str
    num_observations: int
    num_parameters: int

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


# --- robust loss -------------------------------------------------------------------------------

def robust_loss(name: str, s: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Ceres' loss of squared norms s: (rho(s), rho'(s)), with a = scale, b = a^2."""
    b = scale * scale
    if name == "trivial":
        return s, np.ones_like(s)
    if name == "huber":
        root = np.sqrt(s)
        inside = s <= b
        rho = np.where(inside, s, 2.0 * scale * root - b)
        return rho, np.where(inside, 1.0, scale / np.where(inside, 1.0, root))
    if name == "soft_l1":
        root = np.sqrt(1.0 + s / b)
        return 2.0 * b * (root - 1.0), 1.0 / root
    if name == "cauchy":
        return b * np.log1p(s / b), 1.0 / (1.0 + s / b)
    raise ValueError(f"unknown loss {name!r}; known: {', '.join(LOSSES)}")


# --- the layout of a problem's unknowns --------------------------------------------------------

@dataclass
class _Layout:
    """Index arrays fixed for a problem: observation order, unknowns, sparsity of B.

    Observations are sorted by image (each image's observations contiguous); every
    per-observation array in this module is in that order, components first, (k, M), so
    that arithmetic runs over contiguous rows. Camera-side unknowns are columns
    0..num_cols-1; held parameters map to the dummy column num_cols. Free points are
    0..Pf-1; observations of fixed points map to the dummy point Pf, whose Jacobian is
    zero. Dummies are computed and never used.
    """

    obs_image: np.ndarray
    obs_point: np.ndarray
    obs_camera: np.ndarray
    obs_xy: np.ndarray  # (2, M)
    model_groups: list[tuple[str, np.ndarray | None, int]]
    image_start: np.ndarray  # (I + 1,) first observation of each image
    num_cols: int
    pose_cols: np.ndarray  # (I, 6)
    intr_cols: np.ndarray  # (C, Kr) column of each refined intrinsic
    refine_index: np.ndarray  # (C, Kr) its index into the camera's params
    image_cols: np.ndarray  # (I, 6 + Kr): pose_cols, then intr_cols of the image's camera
    obs_cols: np.ndarray  # (M, 6 + Kr): image_cols of each observation's image
    free_point_ids: np.ndarray  # (Pf,) point index of each free point
    obs_free_point: np.ndarray  # (M,) free point of each observation, Pf for fixed ones
    # B B^T's structure, over the images with a free unknown (``block_images``). Pairs
    # (first, second) of their observations of one free point, first before second, sorted
    # by (first's image, second's image): a run of pairs with the same two images is a
    # group, whose products sum into one block of B B^T.
    block_images: np.ndarray  # (I_b,) observed images with a free unknown
    pair_first: np.ndarray  # (Q,) observation
    pair_second: np.ndarray  # (Q,)
    group_start: np.ndarray  # (G + 1,) first pair of each group
    # Where the blocks land in the (num_cols + 1)^2 matrix, raveled (the dummy row and
    # column last): each of block_images' own block, then every group's block, then its
    # transpose.
    block_index: np.ndarray  # ((I_b + 2 G) W^2,)
    dense: bool  # the reduced system dense

    # Large work arrays, reused from one iteration to the next: fresh ones of this size cost
    # page faults that slow the whole solver by half.
    scratch: dict = dataclasses.field(default_factory=dict)

    def work(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """The work array ``name`` (uninitialised), its previous contents now dead."""
        array = self.scratch.get(name)
        if array is None or array.shape != shape:
            array = self.scratch[name] = np.empty(shape)
        return array

    @property
    def width(self) -> int:
        return self.image_cols.shape[1]

    @property
    def num_free_points(self) -> int:
        return len(self.free_point_ids)


def _model_groups(models: list[str], obs_camera: np.ndarray) -> list:
    """Observations grouped by camera model, as (model, observations or None for all,
    the camera if the group has only one, else -1): one camera keeps its params (P,)."""
    names = sorted(set(models))
    camera_model = np.array([names.index(m) for m in models], dtype=np.int64)
    obs_model = camera_model[obs_camera]
    groups = []
    for k in np.unique(obs_model):  # per camera model
        idx = np.flatnonzero(obs_model == k)
        cams = np.unique(obs_camera[idx])
        single = int(cams[0]) if len(cams) == 1 else -1
        groups.append((names[k], None if len(idx) == len(obs_camera) else idx, single))
    return groups


def _check(problem: BAProblem, options: BAOptions) -> None:
    n_images, n_cameras = len(problem.R), len(problem.camera_models)
    if options.loss not in LOSSES:
        raise ValueError(f"unknown loss {options.loss!r}; known: {', '.join(LOSSES)}")
    if len(problem.camera_params) != n_cameras or len(problem.refine_params) != n_cameras:
        raise ValueError("camera_models, camera_params and refine_params differ in length")
    for model, params, refine in zip(problem.camera_models, problem.camera_params,
                                     problem.refine_params):  # per camera
        n = camera_models.num_params(model)
        if len(params) != n:
            raise ValueError(f"{model} takes {n} parameters, got {len(params)}")
        if len(refine) and not (0 <= np.min(refine) and np.max(refine) < n):
            raise ValueError(f"refine_params {list(refine)} out of range for {model}")
        if len(np.unique(refine)) != len(refine):
            raise ValueError(f"refine_params {list(refine)} of {model} repeat a parameter")
    if np.shape(problem.R) != (n_images, 3, 3) or np.shape(problem.t) != (n_images, 3) \
            or len(problem.image_camera) != n_images or len(problem.fixed_images) != n_images:
        raise ValueError("R, t, image_camera and fixed_images differ in length")
    m = len(problem.obs_image)
    if len(problem.obs_point) != m or np.shape(problem.obs_xy) != (m, 2):
        raise ValueError("obs_image, obs_point and obs_xy differ in length")
    if m and (np.min(problem.obs_image) < 0 or np.max(problem.obs_image) >= n_images
              or np.min(problem.obs_point) < 0
              or np.max(problem.obs_point) >= len(problem.points)):
        raise ValueError("an observation refers to an image or point that does not exist")
    if problem.fixed_scale_image >= n_images or not 0 <= problem.fixed_scale_coord < 3:
        raise ValueError("fixed_scale_image or fixed_scale_coord out of range")


def _camera_columns(problem: BAProblem):
    """Columns of the camera-side unknowns: poses image by image, then intrinsics."""
    n_images = len(problem.R)
    free_pose = np.repeat(~np.asarray(problem.fixed_images, dtype=bool)[:, None], 6, axis=1)
    if problem.fixed_scale_image >= 0:
        free_pose[problem.fixed_scale_image, 3 + problem.fixed_scale_coord] = False
    refine = [np.unique(np.asarray(r, dtype=np.int64)) for r in problem.refine_params]
    n_refine = max((len(r) for r in refine), default=0)
    num_pose = int(free_pose.sum())
    num_cols = num_pose + sum(len(r) for r in refine)
    pose_cols = np.full((n_images, 6), num_cols, dtype=np.int64)
    pose_cols[free_pose] = np.arange(num_pose)
    intr_cols = np.full((len(refine), n_refine), num_cols, dtype=np.int64)
    refine_index = np.zeros((len(refine), n_refine), dtype=np.int64)
    refined = np.arange(n_refine) < np.array([len(r) for r in refine], dtype=np.int64)[:, None]
    intr_cols[refined] = np.arange(num_pose, num_cols)
    if refine:
        refine_index[refined] = np.concatenate(refine)
    return num_cols, pose_cols, intr_cols, refine_index


def _covisible_pairs(obs_image: np.ndarray, obs_free_point: np.ndarray, coupled: np.ndarray,
                     n_images: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pair (first, second) of ``coupled`` observations of one point, first < second,
    sorted by (image of first, image of second), and where each run of one image pair starts
    (G + 1,). Observations are sorted by image, so first's image <= second's."""
    coupled_obs = np.flatnonzero(coupled)
    by_point = coupled_obs[np.argsort(obs_free_point[coupled_obs], kind="stable")]
    point = obs_free_point[by_point]
    end = np.searchsorted(point, point, side="right")
    later = end - np.arange(len(by_point)) - 1  # observations of the same point after it
    position = np.repeat(np.arange(len(by_point)), later)
    offset = np.arange(len(position)) - np.repeat(np.cumsum(later) - later, later)
    first, second = by_point[position], by_point[position + 1 + offset]
    key = obs_image[first] * n_images + obs_image[second]
    order = np.argsort(key, kind="stable")
    first, second, key = first[order], second[order], key[order]
    group_start = np.append(np.flatnonzero(np.diff(key, prepend=-1)), len(key))
    return first, second, group_start


def _build_layout(problem: BAProblem) -> _Layout:
    n_points, n_images = len(problem.points), len(problem.R)
    image_camera = np.asarray(problem.image_camera, dtype=np.int64)
    # By image, then point: the pairs of B B^T are then gathered in increasing order.
    order = np.lexsort((np.asarray(problem.obs_point), np.asarray(problem.obs_image)))
    obs_image = np.asarray(problem.obs_image, dtype=np.int64)[order]
    obs_point = np.asarray(problem.obs_point, dtype=np.int64)[order]
    obs_camera = image_camera[obs_image]
    num_cols, pose_cols, intr_cols, refine_index = _camera_columns(problem)

    # Free points: not fixed and observed (an unobserved point has nothing to move it).
    free = np.bincount(obs_point, minlength=n_points) > 0
    if problem.fixed_points is not None:
        free &= ~np.asarray(problem.fixed_points, dtype=bool)
    free_point_ids = np.flatnonzero(free)
    n_free = len(free_point_ids)
    point_index = np.where(free, np.cumsum(free) - 1, n_free)
    obs_free_point = point_index[obs_point]

    image_cols = np.concatenate([pose_cols, intr_cols[image_camera]], axis=1)
    image_start = np.searchsorted(obs_image, np.arange(n_images + 1))
    # An image whose unknowns are all held (a local adjustment's fixed neighbours) has no
    # place in B B^T: its blocks, alone or paired, would land in the dummy row and column.
    free_image = np.any(image_cols < num_cols, axis=1)
    pair_first, pair_second, group_start = _covisible_pairs(
        obs_image, obs_free_point, (obs_free_point < n_free) & free_image[obs_image], n_images)
    groups = group_start[:-1]
    block_images = np.flatnonzero((np.diff(image_start) > 0) & free_image)
    rows = np.concatenate([block_images, obs_image[pair_first[groups]],
                           obs_image[pair_second[groups]]])
    cols = np.concatenate([block_images, obs_image[pair_second[groups]],
                           obs_image[pair_first[groups]]])
    n = num_cols + 1
    block_index = (image_cols[rows][:, :, None] * n + image_cols[cols][:, None, :]).ravel()
    fill = len(rows) / max(len(block_images), 1) ** 2  # of the image pairs, those coupled
    dense = num_cols <= _DENSE_SOLVE_MAX_UNKNOWNS and not (
        num_cols >= _SPARSE_SOLVE_MIN_UNKNOWNS and fill <= _SPARSE_SOLVE_MAX_FILL)
    return _Layout(
        obs_image=obs_image, obs_point=obs_point, obs_camera=obs_camera,
        obs_xy=np.ascontiguousarray(np.asarray(problem.obs_xy, dtype=np.float64)[order].T),
        model_groups=_model_groups(list(problem.camera_models), obs_camera),
        image_start=image_start, num_cols=num_cols, pose_cols=pose_cols, intr_cols=intr_cols,
        refine_index=refine_index, image_cols=image_cols,
        obs_cols=image_cols[obs_image].astype(np.int32),  # (M, W): half the memory of int64
        free_point_ids=free_point_ids, obs_free_point=obs_free_point,
        block_images=block_images, pair_first=pair_first, pair_second=pair_second,
        group_start=group_start, block_index=block_index, dense=dense)


# --- the parameters being optimised ------------------------------------------------------------

@dataclass
class _State:
    R: np.ndarray  # (I, 3, 3)
    t: np.ndarray  # (I, 3)
    points: np.ndarray  # (P, 3)
    params: np.ndarray  # (C, K) intrinsics, zero-padded to the longest model

    @staticmethod
    def of(problem: BAProblem) -> _State:
        n_params = max((len(p) for p in problem.camera_params), default=0)
        params = np.zeros((len(problem.camera_params), n_params))
        for c, p in enumerate(problem.camera_params):  # per camera
            params[c, :len(p)] = p
        return _State(np.array(problem.R, dtype=np.float64), np.array(problem.t, np.float64),
                      np.array(problem.points, dtype=np.float64), params)

    def plus(self, lay: _Layout, delta_cams: np.ndarray, delta_points: np.ndarray) -> _State:
        delta = np.append(delta_cams, 0.0)  # the dummy column: held parameters stay put
        pose = delta[lay.pose_cols]
        points = self.points.copy()
        points[lay.free_point_ids] += delta_points[:, :-1].T
        params = self.params.copy()
        refined = lay.intr_cols < lay.num_cols
        cams = np.nonzero(refined)[0]
        params[cams, lay.refine_index[refined]] += delta[lay.intr_cols[refined]]
        return _State(angle_axis_to_rotmat(pose[:, :3]) @ self.R, self.t + pose[:, 3:],
                      points, params)

    def norm(self, lay: _Layout) -> float:
        """|x| as Ceres sees it: rotations count as unit quaternions."""
        free_pose = lay.pose_cols < lay.num_cols
        refined = lay.intr_cols < lay.num_cols
        intrinsics = self.params[np.nonzero(refined)[0], lay.refine_index[refined]]
        return float(np.sqrt(np.sum(self.t[free_pose[:, 3:]] ** 2)
                             + np.sum(self.points[lay.free_point_ids] ** 2)
                             + np.sum(intrinsics**2)
                             + np.count_nonzero(np.any(free_pose[:, :3], axis=1))))


def _camera_points(state: _State, lay: _Layout) -> tuple[np.ndarray, np.ndarray]:
    """Per observation R X (3, M) and R X + t (3, M), in work arrays (the next call's),
    computed once per state: a trial step's residuals and, once the step is accepted, the
    linearisation at it use the same points."""
    m = len(lay.obs_image)
    RX, x_cam = lay.work("RX", (3, m)), lay.work("x_cam", (3, m))
    if lay.scratch.get("camera_points_of") is not state:
        camera_points(state.R, state.t, state.points, lay.obs_point, lay.image_start, RX,
                      x_cam)
        lay.scratch["camera_points_of"] = state
    return RX, x_cam


def _group_params(state: _State, lay: _Layout, model: str, idx, single: int) -> np.ndarray:
    n = camera_models.num_params(model)
    if single >= 0:
        return state.params[single, :n]
    return state.params[lay.obs_camera if idx is None else lay.obs_camera[idx], :n]


def _clamp_depth(x_cam: np.ndarray) -> np.ndarray:
    """Clamps the depths (x_cam[2]) in place; returns which were behind the camera."""
    behind = x_cam[2] <= MIN_DEPTH
    x_cam[2, behind] = MIN_DEPTH
    return behind


def _residuals(state: _State, lay: _Layout) -> np.ndarray:
    """Pixel residuals (2, M), finite behind the cameras too."""
    x_cam = _camera_points(state, lay)[1]
    _clamp_depth(x_cam)
    xy = np.empty((2, x_cam.shape[1]))
    for model, idx, single in lay.model_groups:  # per camera model
        sel = slice(None) if idx is None else idx
        x, y, z = x_cam[:, sel]
        xy[:, sel] = camera_models.project_components(
            model, _group_params(state, lay, model, idx, single), x, y, z)
    return xy - lay.obs_xy


def _cost(residuals: np.ndarray, options: BAOptions) -> float:
    rho, _ = robust_loss(options.loss, np.sum(residuals**2, axis=0), options.loss_scale)
    return 0.5 * float(np.sum(rho))


# --- linearisation -----------------------------------------------------------------------------

@dataclass
class _Linearization:
    """Weighted residuals and Jacobians, and the normal equations' parts lambda leaves alone."""

    cost: float
    r: np.ndarray  # (2, M) weighted residuals
    J_cams: np.ndarray  # (2, W, M) w.r.t. the image's pose (6) and refined intrinsics
    J_points: np.ndarray  # (2, 3, M) w.r.t. the point (zero for fixed points)
    U: np.ndarray | scipy.sparse.csr_matrix  # (C, C) J_c^T J_c
    g_cams: np.ndarray  # (C,) J_c^T r
    V: np.ndarray  # (6, Pf + 1) J_p^T J_p per point, entries 00, 01, 02, 11, 12, 22
    g_points: np.ndarray  # (3, Pf + 1)

    def gradient_max_norm(self) -> float:
        return float(max(np.max(np.abs(self.g_cams), initial=0.0),
                         np.max(np.abs(self.g_points), initial=0.0)))


def _fill_camera_jacobians(J_cams: np.ndarray, state: _State, lay: _Layout,
                           x_cam: np.ndarray) -> np.ndarray:
    """Pixels (2, M); d pixel / d x_cam into J_cams[:, 3:6], refined intrinsics into [:, 6:]."""
    xy = np.empty((2, x_cam.shape[1]))
    n_refine = lay.refine_index.shape[1]
    for model, idx, single in lay.model_groups:  # per camera model
        sel = slice(None) if idx is None else idx
        x, y, z = x_cam[:, sel]
        xy[0, sel], xy[1, sel], J_point, J_params = camera_models.project_components(
            model, _group_params(state, lay, model, idx, single), x, y, z, jacobians=True)
        for k in range(2):  # over the pixel's coordinates, then the unknowns
            for j in range(3):
                J_cams[k, 3 + j, sel] = J_point[k][j]
            if not n_refine:
                continue
            if single >= 0:
                for j, index in enumerate(lay.refine_index[single]):
                    J_cams[k, 6 + j, sel] = J_params[index][k]
            else:
                cams = lay.obs_camera[sel]
                stacked = np.array([np.broadcast_to(column[k], cams.shape)
                                    for column in J_params])
                J_cams[k, 6:, sel] = np.take_along_axis(stacked, lay.refine_index[cams].T, 0)
    return xy


def _linearize(state: _State, lay: _Layout, options: BAOptions) -> _Linearization:
    RX, x_cam = _camera_points(state, lay)
    behind = _clamp_depth(x_cam)
    m, width = x_cam.shape[1], lay.width
    J_cams = lay.work("J_cams", (2, width, m))
    r = _fill_camera_jacobians(J_cams, state, lay, x_cam) - lay.obs_xy
    rho, rho1 = robust_loss(options.loss, np.sum(r**2, axis=0), options.loss_scale)
    weight = np.sqrt(rho1)
    r *= weight
    weight[behind] = 0.0  # behind the camera the derivative means nothing
    J_cams[:, 3:] *= weight
    # The rotation's columns, J_points, and the blocks of the normal equations: each
    # observation touches one image, so U is a sum of per-image (W x W) blocks.
    J_points = lay.work("J_points", (2, 3, m))
    U_blocks, g_blocks, V, g_points = normal_blocks(
        J_cams, r, RX, state.R, lay.image_start, lay.obs_free_point, lay.num_free_points,
        J_points)
    n_cols = lay.num_cols + 1
    rows = np.repeat(lay.image_cols, width, axis=1).ravel()
    cols = np.tile(lay.image_cols, (1, width)).ravel()
    g_cams = np.bincount(lay.image_cols.ravel(), g_blocks.ravel(), minlength=n_cols)[:-1]
    if lay.dense:
        U = np.bincount(rows * n_cols + cols, U_blocks.ravel(), minlength=n_cols * n_cols)
        U = U.reshape(n_cols, n_cols)[:-1, :-1]
    else:
        U = _sparse().csr_matrix((U_blocks.ravel(), (rows, cols)), shape=(n_cols, n_cols))[:-1, :-1]
    V[:, -1] = (1.0, 0.0, 0.0, 1.0, 0.0, 1.0)  # the dummy point: identity, harmless
    return _Linearization(0.5 * float(np.sum(rho)), r, J_cams, J_points, U, g_cams, V,
                          g_points)


# --- the damped step ---------------------------------------------------------------------------

def _inverse_factor(V: np.ndarray) -> np.ndarray:
    """Per SPD 3x3 block (its 6 upper entries, (6, P)), the upper-triangular L with
    L L^T = V^-1, as its entries 00, 01, 02, 11, 12, 22 (6, P): L = C^-T for V = C C^T.

    Closed form and vectorised; pivots are kept above a fraction of the diagonal so that
    singular blocks (a point seen along one ray) stay finite.
    """
    v00, v01, v02, v11, v12, v22 = V
    a = np.sqrt(np.maximum(v00, _MIN_RELATIVE_PIVOT * v00 + 1e-300))
    b, d = v01 / a, v02 / a
    c = np.sqrt(np.maximum(v11 - b * b, _MIN_RELATIVE_PIVOT * v11 + 1e-300))
    e = (v12 - d * b) / c
    f = np.sqrt(np.maximum(v22 - d * d - e * e, _MIN_RELATIVE_PIVOT * v22 + 1e-300))
    # C = [[a, 0, 0], [b, c, 0], [d, e, f]]; C^-1 by forward substitution, L its transpose.
    return np.stack([1.0 / a, -b / (a * c), (b * e - c * d) / (a * c * f),
                     1.0 / c, -e / (c * f), 1.0 / f])


def _times_upper(L: np.ndarray, x: np.ndarray, transpose: bool = False) -> np.ndarray:
    """L x (or L^T x) per column, L as 6 upper entries (6, N), x (3, N)."""
    l00, l01, l02, l11, l12, l22 = L
    if transpose:
        return np.stack([l00 * x[0], l01 * x[0] + l11 * x[1],
                         l02 * x[0] + l12 * x[1] + l22 * x[2]])
    return np.stack([l00 * x[0] + l01 * x[1] + l02 * x[2], l11 * x[1] + l12 * x[2], l22 * x[2]])


def _damped(diagonal: np.ndarray, lam: float) -> np.ndarray:
    return lam * np.clip(diagonal, _MIN_DIAGONAL, _MAX_DIAGONAL)


def _coupling(lin: _Linearization, lay: _Layout, L: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """E (M, 3, W): per observation its block of B^T, rows the point's 3 coordinates (after
    L), columns the image's unknowns (``image_cols``), zero for fixed points; and B B^T's
    blocks ((I_b + 2 G), W, W) in the order of ``lay.block_index``: a block image's own
    observations, then per group of co-visible pairs sum E_first^T E_second (and its
    transpose for the mirrored place). One compiled pass over the observations and one over
    the pairs (:func:`sfm_cli.geometry.ba_kernels.coupling`)."""
    m, width = len(lay.obs_image), lay.width
    n_blocks = len(lay.block_images) + 2 * (len(lay.group_start) - 1)
    return coupling(lin.J_cams, lin.J_points, L, lay.obs_free_point, lay.block_images,
                    lay.image_start, lay.pair_first, lay.pair_second, lay.group_start,
                    lay.work("E", (m, 3, width)), lay.work("blocks", (n_blocks, width, width)))


def _reduced_system(lin: _Linearization, lay: _Layout, lam: float):
    """The reduced camera system S dc = rhs for damping lambda, with what back-substitution
    needs: (S, rhs, L, h, E); S and E are None when no camera unknown is free."""
    n_cols = lay.num_cols
    V = lin.V.copy()
    for i in (0, 3, 5):  # the diagonal entries
        V[i] += _damped(V[i], lam)
    L = _inverse_factor(V)
    h = _times_upper(L, lin.g_points, transpose=True)  # L^T g_p
    if n_cols == 0:
        return None, np.zeros(0), L, h, None
    E, blocks = _coupling(lin, lay, L)
    # B (L^T g_p): per observation E_o^T h_p, summed into the image's columns.
    rhs = coupling_times_points(E, h, lay.obs_free_point, lay.obs_cols, n_cols) - lin.g_cams
    blocks = blocks.ravel()
    U = lin.U
    if lay.dense:
        n = n_cols + 1
        B_B = np.bincount(lay.block_index, blocks, minlength=n * n).reshape(n, n)
        S = U - B_B[:-1, :-1]
        S[np.diag_indices(n_cols)] += _damped(np.diagonal(U), lam)
    else:
        row, col = np.divmod(lay.block_index, n_cols + 1)
        inside = (row < n_cols) & (col < n_cols)
        B_B = _sparse().csr_matrix((blocks[inside], (row[inside], col[inside])),
                                   shape=(n_cols, n_cols))
        S = (U + _sparse().diags(_damped(U.diagonal(), lam)) - B_B).tocsc()
    return S, rhs, L, h, E


def _solve_spd(S: np.ndarray | scipy.sparse.csc_matrix, rhs: np.ndarray) -> np.ndarray:
    """S^-1 rhs (rhs (n,) or (n, k)); LinAlgError if S is not SPD or the result not finite."""
    delta = _spd_solver(S)(rhs)
    if not np.all(np.isfinite(delta)):
        raise np.linalg.LinAlgError("non-finite step")
    return delta


def _solve(lin: _Linearization, lay: _Layout, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """The LM step (dc (C,), dp (3, Pf + 1)) for damping lambda; LinAlgError if S is not
    SPD."""
    S, rhs, L, h, E = _reduced_system(lin, lay, lam)
    if S is None:
        return np.zeros(0), -_times_upper(L, h)
    delta_cams = _solve_spd(S, rhs)
    # B^T dc per point: its observations' E_o dc_(image), summed.
    E_dc = coupling_times_cameras(E, np.append(delta_cams, 0.0), lay.obs_cols,
                                  lay.work("E_dc", (3, len(lay.obs_image))))
    B_dc = np.stack([np.bincount(lay.obs_free_point, row, minlength=lay.num_free_points + 1)
                     for row in E_dc])
    return delta_cams, -_times_upper(L, h + B_dc)


def _jacobi_scale(diagonal: np.ndarray) -> np.ndarray:
    # Focal lengths (pixels) and rotations (radians) differ by orders of magnitude on the
    # diagonal; scaling it to 1 conditions the factorisation.
    return 1.0 / np.sqrt(np.maximum(diagonal, 1e-300))


def _spd_solver(S: np.ndarray | scipy.sparse.csc_matrix) -> Callable[[np.ndarray], np.ndarray]:
    """S factored once: a function rhs (n,) or (n, k) -> S^-1 rhs. The system is Jacobi-
    scaled; dense S by Cholesky, sparse by SuperLU with a fill-reducing ordering for SPD
    matrices (pivots on the diagonal). LinAlgError if S is not SPD (or exactly singular)."""
    sparse = not isinstance(S, np.ndarray)
    scale = _jacobi_scale(S.diagonal() if sparse else np.diagonal(S))
    if sparse:
        S = S.copy()
        S.data *= scale[S.indices] * np.repeat(scale, np.diff(S.indptr))
        try:
            lu = _sparse().linalg.splu(S, permc_spec="MMD_AT_PLUS_A",
                                          diag_pivot_thresh=0.0)
        except RuntimeError as err:  # exactly singular
            raise np.linalg.LinAlgError(str(err)) from err
        solve = lu.solve
    else:
        S_scaled = S * scale[:, None] * scale[None, :]
        # Entries this small only seed denormal fill-in, which slows LAPACK a hundredfold.
        S_scaled[np.abs(S_scaled) < 1e-100] = 0.0
        if len(S_scaled) <= _NUMPY_SOLVE_MAX_UNKNOWNS:
            np.linalg.cholesky(S_scaled)  # LinAlgError unless SPD

            def solve(rhs: np.ndarray) -> np.ndarray:
                return np.linalg.solve(S_scaled, rhs)
        else:
            import scipy.linalg  # here, not at the top: most commands never adjust a bundle

            factor = scipy.linalg.cho_factor(S_scaled, overwrite_a=True, check_finite=False)

            def solve(rhs: np.ndarray) -> np.ndarray:
                return scipy.linalg.cho_solve(factor, rhs, check_finite=False)

    def scaled_solve(rhs: np.ndarray) -> np.ndarray:
        column = scale.reshape(-1, *([1] * (np.ndim(rhs) - 1)))  # rhs's rows
        return column * solve(rhs * column)

    return scaled_solve


def _model_cost_change(lin: _Linearization, lay: _Layout, delta_cams: np.ndarray,
                       delta_points: np.ndarray) -> float:
    """0.5 |r|^2 - 0.5 |r + J delta|^2 of the weighted, linearised problem."""
    return model_decrease(lin.J_cams, lin.J_points, lin.r, np.append(delta_cams, 0.0),
                          delta_points, lay.obs_cols, lay.obs_free_point,
                          lay.work("decrease", (len(lay.obs_image),)))


# --- the solver --------------------------------------------------------------------------------

def _write_back(problem: BAProblem, state: _State) -> None:
    """Into the problem's own arrays where they can hold the result, else as new arrays."""
    def assign(owner, key, value: np.ndarray) -> None:
        current = owner[key] if isinstance(owner, list) else getattr(owner, key)
        if isinstance(current, np.ndarray) and current.dtype == np.float64 \
                and current.shape == value.shape and current.flags.writeable:
            current[...] = value
        elif isinstance(owner, list):
            owner[key] = value
        else:
            setattr(owner, key, value)

    assign(problem, "R", state.R)
    assign(problem, "t", state.t)
    assign(problem, "points", state.points)
    for c, params in enumerate(problem.camera_params):  # per camera
        assign(problem.camera_params, c, state.params[c, :len(params)].copy())


def _rmse(residuals: np.ndarray) -> float:
    """Root mean square of the residual norms, residuals (2, M)."""
    return float(np.sqrt(np.mean(np.sum(residuals**2, axis=0)))) if residuals.size else 0.0


def bundle_adjust(problem: BAProblem, options: BAOptions | None = None) -> BASummary:
    """Minimise the robust reprojection cost; updates the problem's R, t, points and
    camera_params in place (arrays that are not writable float64 are replaced)."""
    options = options or BAOptions()
    start = time.perf_counter()
    _check(problem, options)
    lay = _build_layout(problem)
    state = _State.of(problem)
    residuals = _residuals(state, lay)
    initial_cost, initial_rmse = _cost(residuals, options), _rmse(residuals)
    num_parameters = lay.num_cols + 3 * lay.num_free_points
    if num_parameters == 0 or len(lay.obs_image) == 0:
        cost, iterations, termination = initial_cost, 0, "nothing to optimise"
    else:
        state, cost, iterations, termination = _levenberg_marquardt(state, lay, options)
    _write_back(problem, state)
    return BASummary(initial_cost, cost, initial_rmse, _rmse(_residuals(state, lay)),
                     iterations, time.perf_counter() - start, termination,
                     len(lay.obs_image), num_parameters)


def _levenberg_marquardt(state: _State, lay: _Layout, options: BAOptions
                         ) -> tuple[_State, float, int, str]:
    """Ceres' trust-region loop from ``state``: the final state, its cost, the iterations
    and the termination reason."""
    lin = _linearize(state, lay, options)
    if lin.gradient_max_norm() <= options.gradient_tolerance:
        return state, lin.cost, 0, "gradient tolerance"
    radius, decrease_factor = _INITIAL_RADIUS, 2.0
    for iteration in range(1, options.max_iterations + 1):
        trial = _trial_step(state, lin, lay, radius, options)
        if trial is not None:
            candidate, candidate_cost, model_change, step_norm, delta_cams = trial
            cost_change = lin.cost - candidate_cost
            converged = None
            if step_norm <= options.parameter_tolerance * (state.norm(lay)
                                                           + options.parameter_tolerance):
                converged = "parameter tolerance"
            elif abs(cost_change) <= options.function_tolerance * lin.cost:
                converged = "function tolerance"
            elif abs(cost_change) <= options.settled_function_tolerance * lin.cost \
                    and _intrinsics_shift(lin, lay, delta_cams) <= options.settled_intrinsics_px:
                converged = "function tolerance, intrinsics settled"
            if converged:
                # Ceres stops at the current point; a step that lowers the cost is kept.
                if cost_change > 0.0:
                    return candidate, candidate_cost, iteration, converged
                return state, lin.cost, iteration, converged
            relative_decrease = cost_change / model_change
            if relative_decrease > _MIN_RELATIVE_DECREASE:
                state = candidate
                radius = min(_MAX_RADIUS, radius / max(
                    1.0 / 3.0, 1.0 - (2.0 * relative_decrease - 1.0) ** 3))
                decrease_factor = 2.0
                lin = _linearize(state, lay, options)
                if lin.gradient_max_norm() <= options.gradient_tolerance:
                    return state, lin.cost, iteration, "gradient tolerance"
                continue
        radius /= decrease_factor
        decrease_factor *= 2.0
        if radius < _MIN_RADIUS:
            return state, lin.cost, iteration, "trust region radius below its minimum"
    return state, lin.cost, options.max_iterations, "max iterations"


def _trial_step(state: _State, lin: _Linearization, lay: _Layout, radius: float,
                options: BAOptions) -> tuple[_State, float, float, float, np.ndarray] | None:
    """The damped step at this trust radius: the state it leads to, that state's cost, the
    decrease the linear model predicts, the step's norm and its camera part; None for an
    unusable step."""
    try:
        delta_cams, delta_points = _solve(lin, lay, 1.0 / radius)
        model_change = _model_cost_change(lin, lay, delta_cams, delta_points)
        candidate = state.plus(lay, delta_cams, delta_points)
        candidate_cost = _cost(_residuals(candidate, lay), options)
    except np.linalg.LinAlgError:
        return None
    if not (np.isfinite(candidate_cost) and model_change > 0.0):
        return None
    step_norm = np.sqrt(np.sum(delta_cams**2) + np.sum(delta_points[:, :-1] ** 2))
    return candidate, candidate_cost, model_change, step_norm, delta_cams


def _intrinsics_shift(lin: _Linearization, lay: _Layout, delta_cams: np.ndarray) -> float:
    """The largest shift (px) of a projection that the intrinsics' part of the step makes,
    to first order (the loss's weights, at most 1, included); 0 when none is refined."""
    if lay.width == 6:
        return 0.0
    delta = np.append(delta_cams, 0.0)[lay.obs_cols[:, 6:]]  # (M, Kr); held: the dummy, 0
    shift = np.einsum("kwm,mw->km", lin.J_cams[:, 6:], delta)
    return float(np.sqrt(np.max(np.sum(shift**2, axis=0), initial=0.0)))


def intrinsics_std(problem: BAProblem, options: BAOptions | None = None) -> list[np.ndarray]:
    """Standard deviation (in the parameters' units) of each refined intrinsic, per camera in
    the order of ``refine_params``: sqrt of the diagonal of sigma^2 (J^T J)^-1 with the points
    marginalised (the inverse of the undamped reduced camera system), sigma^2 the weighted
    residuals' variance. At a minimum of the cost it says how well the data determine each
    parameter; huge where they do not."""
    return intrinsics_step_and_std(problem, options)[1]


def intrinsics_step_and_std(problem: BAProblem, options: BAOptions | None = None
                            ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The Gauss-Newton step of each refined intrinsic from the problem's current state (how
    far the data would move it, the other unknowns following) and its standard deviation
    (see :func:`intrinsics_std`), per camera in the order of ``refine_params``."""
    options = options or BAOptions()
    _check(problem, options)
    lay = _build_layout(problem)
    lin = _linearize(_State.of(problem), lay, options)
    step = [np.zeros(len(r)) for r in problem.refine_params]
    std = [np.full(len(r), np.inf) for r in problem.refine_params]
    # A whisper of damping keeps an unfixed gauge direction (e.g. the scale) from making S
    # singular; it does not couple with the intrinsics.
    S, rhs = _reduced_system(lin, lay, 1e-10)[:2]
    if S is None:
        return step, std
    dof = max(lin.r.size - lay.num_cols - 3 * lay.num_free_points, 1)
    sigma2 = float(np.sum(lin.r**2)) / dof
    # One factorisation: the step's right-hand side and a unit column per refined intrinsic.
    cols = [cols[:len(r)] for cols, r in zip(lay.intr_cols, problem.refine_params)]
    flat = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    units = np.zeros((lay.num_cols, len(flat)))
    units[flat, np.arange(len(flat))] = 1.0
    try:
        solved = _spd_solver(S)(np.column_stack([rhs, units]))
    except np.linalg.LinAlgError:
        return step, std
    if not np.all(np.isfinite(solved[:, 0])):
        return step, std
    sd = np.sqrt(sigma2 * np.maximum(solved[flat, 1 + np.arange(len(flat))], 0.0))
    sd[~np.isfinite(sd)] = np.inf
    bounds = np.cumsum([len(c) for c in cols])[:-1]
    step = [solved[c, 0] for c in cols]
    std = list(np.split(sd, bounds))
    return step, std


def reprojection_errors(problem: BAProblem) -> np.ndarray:
    """Pixel reprojection error of every observation (M,), in the problem's order; inf for
    points behind their camera."""
    params = _State.of(problem).params
    obs_image = np.asarray(problem.obs_image, dtype=np.int64)
    obs_camera = np.asarray(problem.image_camera, dtype=np.int64)[obs_image]
    R = np.asarray(problem.R, dtype=np.float64)[obs_image]
    X = np.asarray(problem.points, dtype=np.float64)[np.asarray(problem.obs_point)]
    x_cam = (R @ X[:, :, None])[:, :, 0] + np.asarray(problem.t, dtype=np.float64)[obs_image]
    x_cam = x_cam.T.copy()
    behind = _clamp_depth(x_cam)
    xy = np.empty((2, len(obs_image)))
    for model, idx, single in _model_groups(list(problem.camera_models), obs_camera):
        sel = slice(None) if idx is None else idx
        n = camera_models.num_params(model)
        group_params = params[single, :n] if single >= 0 else params[obs_camera[sel], :n]
        x, y, z = x_cam[:, sel]
        xy[:, sel] = camera_models.project_components(model, group_params, x, y, z)
    errors = np.linalg.norm(xy.T - np.asarray(problem.obs_xy, dtype=np.float64), axis=1)
    errors[behind] = np.inf
    return errors
