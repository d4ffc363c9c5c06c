"""Bundle adjustment on synthetic scenes with known ground truth."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from sfm_cli.geometry import bundle_adjustment as ba
from sfm_cli.geometry import camera_models as cm
from sfm_cli.geometry.bundle_adjustment import (
    BAOptions,
    BAProblem,
    bundle_adjust,
    reprojection_errors,
)
from sfm_cli.geometry.rotation import angle_axis_to_rotmat, rotation_angle_deg

GT_PARAMS = np.array([1300.0, 800.0, 600.0, -0.05])  # SIMPLE_RADIAL, a 1600 x 1200 image
NOISE_PX = 0.5


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-to-camera rotation of a camera at ``center`` looking at ``target``."""
    z = (target - center) / np.linalg.norm(target - center)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


@dataclasses.dataclass
class Scene:
    R: np.ndarray
    t: np.ndarray
    points: np.ndarray
    obs_image: np.ndarray
    obs_point: np.ndarray
    xy: np.ndarray  # exact projections
    outlier: np.ndarray  # (M,) bool


def make_scene(n_images: int = 8, n_points: int = 500, outlier_ratio: float = 0.05,
               noise: float = NOISE_PX, seed: int = 0) -> Scene:
    """Cameras on an 80-degree arc 6 units from the origin, looking at points in a box
    around it that fill most of the image; the observations that land in the image, with
    Gaussian noise and gross outliers."""
    rng = np.random.default_rng(seed)
    angles = np.radians(np.linspace(-40, 40, n_images))
    centers = np.column_stack([6 * np.sin(angles), 0.5 * np.cos(2 * angles),
                               -6 * np.cos(angles)])
    R = np.stack([look_at(c, np.zeros(3)) for c in centers])
    t = -(R @ centers[:, :, None])[:, :, 0]
    points = rng.uniform([-2.5, -1.8, -2.0], [2.5, 1.8, 2.0], (n_points, 3))
    obs_image = np.repeat(np.arange(n_images), n_points)
    obs_point = np.tile(np.arange(n_points), n_images)
    x_cam = (R[obs_image] @ points[obs_point][:, :, None])[:, :, 0] + t[obs_image]
    xy = cm.project("SIMPLE_RADIAL", GT_PARAMS, x_cam)
    seen = np.all((xy > 0) & (xy < [1600, 1200]), axis=1)
    obs_image, obs_point, xy = obs_image[seen], obs_point[seen], xy[seen]
    measured = xy + rng.normal(0, noise, xy.shape)
    outlier = rng.random(len(xy)) < outlier_ratio
    offset = rng.normal(size=(int(outlier.sum()), 2))
    offset *= rng.uniform(20, 60, (len(offset), 1)) / np.linalg.norm(offset, axis=1)[:, None]
    measured[outlier] += offset
    return Scene(R, t, points, obs_image, obs_point, measured, outlier)


def perturbed_problem(scene: Scene, seed: int = 1, refine=(0, 3)) -> BAProblem:
    """Rotations off by ~1 degree, translations by ~3 %, points by ~0.05, focal by 5 %, no
    distortion; image 0 exact and held, image 1's largest translation coordinate exact and
    held (the scale)."""
    rng = np.random.default_rng(seed)
    n_images = len(scene.R)
    axes = rng.normal(size=(n_images, 3))
    w = axes / np.linalg.norm(axes, axis=1, keepdims=True) * np.radians(rng.uniform(0.7, 1.3,
                                                                                   (n_images, 1)))
    R = angle_axis_to_rotmat(w) @ scene.R
    t = scene.t + 0.03 * np.linalg.norm(scene.t, axis=1, keepdims=True) \
        * rng.normal(size=scene.t.shape)
    R[0], t[0] = scene.R[0], scene.t[0]
    coord = int(np.argmax(np.abs(scene.t[1])))
    t[1, coord] = scene.t[1, coord]
    params = GT_PARAMS.copy()
    params[0] *= 1.05
    params[3] = 0.0
    fixed = np.zeros(n_images, dtype=bool)
    fixed[0] = True
    return BAProblem(
        camera_models=["SIMPLE_RADIAL"], camera_params=[params],
        image_camera=np.zeros(n_images, dtype=np.int64), R=R, t=t,
        points=scene.points + rng.normal(0, 0.05, scene.points.shape),
        obs_image=scene.obs_image.copy(), obs_point=scene.obs_point.copy(),
        obs_xy=scene.xy.copy(), fixed_images=fixed, fixed_points=None,
        refine_params=[np.array(refine, dtype=np.int64)],
        fixed_scale_image=1, fixed_scale_coord=coord)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene()


@pytest.fixture(scope="module")
def adjusted(scene: Scene) -> tuple[BAProblem, ba.BASummary, BAProblem]:
    problem = perturbed_problem(scene)
    start = dataclasses.replace(problem, R=problem.R.copy(), t=problem.t.copy(),
                                points=problem.points.copy(),
                                camera_params=[p.copy() for p in problem.camera_params])
    summary = bundle_adjust(problem, BAOptions(loss="cauchy", loss_scale=1.0))
    print(f"\nBA {summary.num_observations} observations, {summary.iterations} iterations, "
          f"{summary.time_s:.3f} s, {summary.termination}: RMSE {summary.initial_rmse_px:.2f}"
          f" -> {summary.final_rmse_px:.2f} px")
    return problem, summary, start


def ground_truth_cost(scene: Scene, problem: BAProblem) -> float:
    at_truth = dataclasses.replace(problem, R=scene.R, t=scene.t, points=scene.points,
                                   camera_params=[GT_PARAMS])
    rho, _ = ba.robust_loss("cauchy", reprojection_errors(at_truth) ** 2, 1.0)
    return 0.5 * float(np.sum(rho))


def test_recovers_the_ground_truth_despite_outliers(scene: Scene, adjusted) -> None:
    problem, summary, start = adjusted
    # The outliers keep most of the final cost, so an order of magnitude is what is left.
    assert summary.final_cost < 0.15 * summary.initial_cost
    # The minimum found is at least as good as the truth (which does not fit the noise).
    assert summary.final_cost <= ground_truth_cost(scene, problem)
    # The start really is off: a degree in rotation, 5 % in focal length.
    assert np.max(rotation_angle_deg(start.R, scene.R)) > 0.5
    assert np.max(rotation_angle_deg(problem.R, scene.R)) < 0.05
    assert problem.camera_params[0][0] == pytest.approx(GT_PARAMS[0], rel=0.005)
    assert problem.camera_params[0][3] == pytest.approx(GT_PARAMS[3], abs=0.005)
    centers = -(np.swapaxes(problem.R, 1, 2) @ problem.t[:, :, None])[:, :, 0]
    gt_centers = -(np.swapaxes(scene.R, 1, 2) @ scene.t[:, :, None])[:, :, 0]
    # Within 0.5 % of the 7.7-unit span of the arc (the scale is fixed by one coordinate).
    assert np.max(np.linalg.norm(centers - gt_centers, axis=1)) < 0.04
    assert np.median(np.linalg.norm(problem.points - scene.points, axis=1)) < 0.03


def test_inlier_errors_are_at_the_noise_level(scene: Scene, adjusted) -> None:
    problem, _, _ = adjusted
    errors = reprojection_errors(problem)
    inliers = errors[~scene.outlier]
    # Starting 20-40 px off with a 1 px Cauchy scale, a rare point may settle on one of
    # its outliers, a true local minimum of the robust cost that leaves its inliers tens of
    # pixels off: the statistics leave out the worst 0.5 %.
    assert np.mean(inliers < 2.0) > 0.995  # 4 sigma
    trimmed = np.sort(inliers)[:int(0.995 * len(inliers))]
    # 2D noise of 0.5 px per axis: 0.71 px RMSE, less the dof fitted (~1500 of 8000), less
    # the trimmed tail.
    assert 0.55 < np.sqrt(np.mean(trimmed**2)) < 0.72
    assert 0.42 < np.median(inliers) < 0.6  # Rayleigh median 0.59, less the dof fitted
    # The outliers were not fitted: they keep their tens of pixels.
    assert np.median(errors[scene.outlier]) > 15.0


def test_gauge_image_and_scale_coordinate_do_not_move(adjusted) -> None:
    problem, _, start = adjusted
    np.testing.assert_array_equal(problem.R[0], start.R[0])
    np.testing.assert_array_equal(problem.t[0], start.t[0])
    coord = problem.fixed_scale_coord
    assert problem.t[1, coord] == start.t[1, coord]
    # ... while the rest of image 1 did move.
    assert rotation_angle_deg(problem.R[1], start.R[1]) > 0.1
    other = [k for k in range(3) if k != coord]
    assert np.all(problem.t[1, other] != start.t[1, other])


def test_summary_fields_are_sensible(scene: Scene, adjusted) -> None:
    problem, summary, _ = adjusted
    assert summary.iterations >= 1 and summary.time_s > 0
    assert isinstance(summary.termination, str) and summary.termination
    assert summary.termination != "max iterations"
    assert summary.num_observations == len(scene.obs_image)
    # 7 free poses, minus the scale coordinate, focal and k, the points.
    assert summary.num_parameters == 7 * 6 - 1 + 2 + 3 * len(scene.points)
    assert summary.final_rmse_px < summary.initial_rmse_px
    assert summary.final_cost < summary.initial_cost
    d = summary.as_dict()
    assert d["iterations"] == summary.iterations and set(d) >= {
        "initial_cost", "final_cost", "initial_rmse_px", "final_rmse_px", "termination"}
    # The reported costs are Ceres': 0.5 * sum rho(|r|^2).
    rho, _ = ba.robust_loss("cauchy", reprojection_errors(problem) ** 2, 1.0)
    assert summary.final_cost == pytest.approx(0.5 * np.sum(rho), rel=1e-9)


def test_fixed_intrinsics_stay_unchanged(scene: Scene) -> None:
    problem = perturbed_problem(scene, seed=2, refine=())
    params = problem.camera_params[0].copy()
    summary = bundle_adjust(problem, BAOptions())
    np.testing.assert_array_equal(problem.camera_params[0], params)
    assert summary.final_cost < 0.5 * summary.initial_cost
    assert summary.num_parameters == 7 * 6 - 1 + 3 * len(scene.points)


def test_the_loose_tolerance_waits_for_the_intrinsics_to_settle(scene: Scene) -> None:
    def adjusted_focal(**tolerances) -> tuple[float, ba.BASummary]:
        problem = perturbed_problem(scene)
        summary = bundle_adjust(problem, BAOptions(**tolerances))
        return problem.camera_params[0][0], summary

    strict_focal, strict = adjusted_focal(function_tolerance=1e-10)
    loose_focal, _ = adjusted_focal(function_tolerance=1e-5)
    settled_focal, settled = adjusted_focal(function_tolerance=1e-10,
                                            settled_function_tolerance=1e-5)
    # The loose tolerance alone stops while the focal length still creeps; waiting until
    # no projection moves by 1e-4 px through it ends next to the strict minimum, sooner.
    assert abs(loose_focal - strict_focal) > 1e-3
    assert abs(settled_focal - strict_focal) < 1e-3
    assert settled.termination == "function tolerance, intrinsics settled"
    assert settled.iterations < strict.iterations


def test_without_refined_intrinsics_the_settled_tolerance_is_the_function_tolerance(
        scene: Scene) -> None:
    results = []
    for tolerances in ({"function_tolerance": 1e-5},
                       {"function_tolerance": 1e-10, "settled_function_tolerance": 1e-5}):
        problem = perturbed_problem(scene, seed=2, refine=())
        summary = bundle_adjust(problem, BAOptions(**tolerances))
        results.append((summary.iterations, summary.final_cost, problem.points))
    assert results[0][:2] == results[1][:2]
    np.testing.assert_array_equal(results[0][2], results[1][2])


def test_noise_free_least_squares_converges_exactly() -> None:
    scene = make_scene(n_images=6, n_points=200, outlier_ratio=0.0, noise=0.0, seed=3)
    problem = perturbed_problem(scene, seed=4)
    summary = bundle_adjust(problem, BAOptions(loss="trivial", function_tolerance=1e-12,
                                               parameter_tolerance=1e-12))
    assert summary.final_rmse_px < 1e-6
    assert np.max(rotation_angle_deg(problem.R, scene.R)) < 1e-6
    np.testing.assert_allclose(problem.camera_params[0], GT_PARAMS, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(problem.points, scene.points, atol=1e-7)


def test_several_cameras_and_models_and_fixed_points() -> None:
    scene = make_scene(n_images=6, n_points=150, outlier_ratio=0.0, noise=0.0, seed=5)
    problem = perturbed_problem(scene, seed=6)
    # Images 3..5 through a second, PINHOLE camera (refining fx, fy) with its own projections.
    second = np.array([1250.0, 1240.0, 790.0, 610.0])
    problem.camera_models.append("PINHOLE")
    problem.camera_params.append(second * [0.97, 0.97, 1.0, 1.0])
    problem.refine_params.append(np.array([0, 1]))
    problem.image_camera[3:] = 1
    sel = problem.obs_image >= 3
    x_cam = (scene.R[problem.obs_image[sel]] @ scene.points[problem.obs_point[sel]][:, :, None]
             )[:, :, 0] + scene.t[problem.obs_image[sel]]
    problem.obs_xy[sel] = cm.project("PINHOLE", second, x_cam)
    # Ten points known exactly and held.
    fixed = np.zeros(len(scene.points), dtype=bool)
    fixed[:10] = True
    problem.fixed_points = fixed
    problem.points[:10] = scene.points[:10]
    held = problem.points[:10].copy()
    summary = bundle_adjust(problem, BAOptions(loss="trivial", function_tolerance=1e-12,
                                               parameter_tolerance=1e-12))
    assert summary.final_rmse_px < 1e-6
    np.testing.assert_array_equal(problem.points[:10], held)
    np.testing.assert_allclose(problem.camera_params[1], second, rtol=1e-7)
    assert summary.num_parameters == 5 * 6 - 1 + 2 + 2 + 3 * 140


def test_points_alone_are_refined_when_cameras_are_held() -> None:
    scene = make_scene(n_images=4, n_points=100, outlier_ratio=0.0, noise=0.0, seed=8)
    problem = perturbed_problem(scene, seed=9, refine=())
    problem.R, problem.t = scene.R.copy(), scene.t.copy()
    problem.camera_params = [GT_PARAMS.copy()]
    problem.fixed_images[:] = True
    summary = bundle_adjust(problem, BAOptions(loss="trivial", function_tolerance=1e-12,
                                               parameter_tolerance=1e-12))
    assert summary.num_parameters == 3 * 100
    np.testing.assert_allclose(problem.points, scene.points, atol=1e-7)
    np.testing.assert_array_equal(problem.R, scene.R)

    problem.fixed_points = np.ones(100, dtype=bool)
    summary = bundle_adjust(problem, BAOptions())
    assert summary.num_parameters == 0 and summary.iterations == 0
    assert summary.termination == "nothing to optimise"


def test_point_behind_a_camera_keeps_the_cost_finite(scene: Scene) -> None:
    problem = perturbed_problem(scene, seed=7)
    center = -problem.R[2].T @ problem.t[2]
    problem.points[0] = center + (center - problem.points[0])  # mirrored behind camera 2
    assert np.isinf(reprojection_errors(problem)[(problem.obs_point == 0)]).any()
    summary = bundle_adjust(problem, BAOptions(loss="cauchy"))
    assert np.isfinite(summary.initial_cost) and np.isfinite(summary.final_cost)
    assert summary.final_cost < 0.15 * summary.initial_cost
    assert np.max(rotation_angle_deg(problem.R, scene.R)) < 0.05


# --- pieces --------------------------------------------------------------------------------------

def small_mixed_problem(seed: int = 0) -> BAProblem:
    """Three camera models, a held image and scale, an image with every unknown held (image
    3: its camera's intrinsics are held too), held points, a point seen twice by one image,
    noise and outliers: every bookkeeping path of the Schur complement."""
    scene = make_scene(n_images=5, n_points=40, outlier_ratio=0.1, noise=2.0, seed=seed)
    problem = perturbed_problem(scene, seed=seed + 1)
    problem.camera_models = ["SIMPLE_RADIAL", "OPENCV", "PINHOLE"]
    problem.camera_params = [problem.camera_params[0],
                             np.array([1280.0, 1270, 810, 590, -0.02, 0.01, 1e-3, -1e-3]),
                             np.array([1290.0, 1295, 800, 600])]
    problem.refine_params = [np.array([0, 3]), np.array([0, 1, 4, 5, 6, 7]), np.zeros(0, int)]
    problem.image_camera = np.array([0, 1, 1, 2, 0])
    problem.fixed_images[3] = True
    problem.fixed_points = np.zeros(len(scene.points), dtype=bool)
    problem.fixed_points[[2, 9]] = True
    problem.obs_image = np.append(problem.obs_image, [1, 3])
    problem.obs_point = np.append(problem.obs_point, [5, 7])
    problem.obs_xy = np.vstack([problem.obs_xy, problem.obs_xy[[45, 127]] + 1.0])
    return problem


def numeric_normal_equations(problem: BAProblem, options: BAOptions):
    """J^T J and J^T r of the weighted residuals, J by central differences through the
    same parametrisation (left rotation increments) as the solver."""
    lay = ba._build_layout(problem)
    state = ba._State.of(problem)
    r = ba._residuals(state, lay)
    _, rho1 = ba.robust_loss(options.loss, np.sum(r**2, axis=0), options.loss_scale)
    weight = np.sqrt(rho1)
    n_cols, n_points = lay.num_cols, lay.num_free_points
    columns, h = [], 1e-6
    for j in range(n_cols + 3 * n_points):
        delta_cams, delta_points = np.zeros(n_cols), np.zeros((3, n_points + 1))
        if j < n_cols:
            delta_cams[j] = h
        else:
            delta_points[(j - n_cols) % 3, (j - n_cols) // 3] = h
        plus = ba._residuals(state.plus(lay, delta_cams, delta_points), lay)
        minus = ba._residuals(state.plus(lay, -delta_cams, -delta_points), lay)
        columns.append(((plus - minus) / (2 * h) * weight).T.ravel())
    J = np.stack(columns, axis=1)
    return J.T @ J, J.T @ (r * weight).T.ravel(), lay, state


@pytest.mark.parametrize("path", ["numpy", "cholesky", "sparse"])
@pytest.mark.parametrize("loss", ["trivial", "cauchy", "soft_l1"])
def test_schur_step_solves_the_damped_normal_equations(monkeypatch, path: str,
                                                      loss: str) -> None:
    dense = path != "sparse"
    if path == "cholesky":  # a dense system of more unknowns: scipy's Cholesky
        monkeypatch.setattr(ba, "_NUMPY_SOLVE_MAX_UNKNOWNS", 0)
    if not dense:  # the path of many unknowns: sparse S and SuperLU
        monkeypatch.setattr(ba, "_DENSE_SOLVE_MAX_UNKNOWNS", 0)
    problem = small_mixed_problem()
    options = BAOptions(loss=loss, loss_scale=2.0)
    H, g, lay, state = numeric_normal_equations(problem, options)
    views = np.unique(lay.obs_image * len(problem.points) + lay.obs_point)
    assert lay.dense == dense and len(views) < len(lay.obs_image)  # repeated views
    assert 3 not in lay.block_images and 0 in lay.block_images  # held, with free intrinsics
    lam = 1e-3
    expected = np.linalg.solve(H + lam * np.diag(np.clip(np.diag(H), 1e-6, None)), -g)
    lin = ba._linearize(state, lay, options)
    np.testing.assert_allclose(np.concatenate([lin.g_cams, lin.g_points[:, :-1].T.ravel()]), g,
                               rtol=1e-6, atol=1e-6 * np.abs(g).max())
    delta_cams, delta_points = ba._solve(lin, lay, lam)
    step = np.concatenate([delta_cams, delta_points[:, :-1].T.ravel()])
    np.testing.assert_allclose(step, expected, rtol=1e-5, atol=1e-5 * np.abs(expected).max())


@pytest.mark.parametrize("numpy_max_unknowns", [150, 0])
def test_an_indefinite_reduced_system_is_refused(monkeypatch, numpy_max_unknowns: int) -> None:
    monkeypatch.setattr(ba, "_NUMPY_SOLVE_MAX_UNKNOWNS", numpy_max_unknowns)
    spd = np.array([[4.0, 1.0], [1.0, 3.0]])
    np.testing.assert_allclose(ba._spd_solver(spd)(np.array([1.0, 2.0])),
                               np.linalg.solve(spd, [1.0, 2.0]))
    with pytest.raises(np.linalg.LinAlgError):
        ba._spd_solver(np.array([[1.0, 2.0], [2.0, 1.0]]))


@pytest.mark.parametrize("loss", ba.LOSSES)
def test_robust_losses_are_ceres(loss: str) -> None:
    s = np.array([1e-8, 0.25, 1.0, 4.0, 100.0])
    rho, rho1 = ba.robust_loss(loss, s, 2.0)
    h = 1e-7 * np.maximum(s, 1e-3)
    numeric = (ba.robust_loss(loss, s + h, 2.0)[0] - ba.robust_loss(loss, s - h, 2.0)[0]) / (2 * h)
    np.testing.assert_allclose(rho1, numeric, rtol=1e-6)
    assert rho[0] == pytest.approx(1e-8, rel=1e-6)  # rho(s) = s near 0
    expected = {"trivial": 100.0, "huber": 2 * 2 * 10 - 4, "soft_l1": 8 * (np.sqrt(26) - 1),
                "cauchy": 4 * np.log(26)}[loss]
    assert rho[-1] == pytest.approx(expected)


def test_bad_input_is_refused(scene: Scene) -> None:
    problem = perturbed_problem(scene)
    with pytest.raises(ValueError, match="loss"):
        bundle_adjust(problem, BAOptions(loss="tukey"))
    problem.refine_params = [np.array([4])]
    with pytest.raises(ValueError, match="out of range"):
        bundle_adjust(problem, BAOptions())
    problem.refine_params = [np.array([0, 0])]
    with pytest.raises(ValueError, match="repeat"):
        bundle_adjust(problem, BAOptions())


# --- intrinsics_std -------------------------------------------------------------------------------

STD_PARAMS = np.array([1300.0, 1300.0, 800.0, 600.0])  # PINHOLE, a 1600 x 1200 image
STD_REFINE = np.array([0, 1, 2, 3])  # fx, fy, cx, cy
TRIVIAL = BAOptions(loss="trivial")


def std_problem(n_points: int = 300, narrow: float = 1.0, seed: int = 0) -> BAProblem:
    """Exact PINHOLE projections: 8 cameras on an 80-degree arc (+-2 up and down) looking at
    points in a 5 x 3.6 x 4 box; ``narrow`` times the focal and the distances (the same
    image size and triangulation angles, a field of view ``narrow`` times narrower). Image
    0 and one coordinate of image 1 hold the gauge; the four intrinsics are refined."""
    rng = np.random.default_rng(seed)
    angles = np.radians(np.linspace(-40, 40, 8))
    centers = narrow * np.column_stack([6 * np.sin(angles), 2 * np.sin(3 * angles),
                                        -6 * np.cos(angles)])
    R = np.stack([look_at(c, np.zeros(3)) for c in centers])
    t = -(R @ centers[:, :, None])[:, :, 0]
    points = rng.uniform([-2.5, -1.8, -2.0], [2.5, 1.8, 2.0], (n_points, 3))
    params = STD_PARAMS * [narrow, narrow, 1, 1]
    obs_image = np.repeat(np.arange(8), n_points)
    obs_point = np.tile(np.arange(n_points), 8)
    x_cam = (R[obs_image] @ points[obs_point][:, :, None])[:, :, 0] + t[obs_image]
    xy = cm.project("PINHOLE", params, x_cam)
    seen = np.all((xy > 0) & (xy < [1600, 1200]), axis=1)
    return BAProblem(
        camera_models=["PINHOLE"], camera_params=[params], image_camera=np.zeros(8, np.int64),
        R=R, t=t, points=points, obs_image=obs_image[seen], obs_point=obs_point[seen],
        obs_xy=xy[seen], fixed_images=np.arange(8) == 0, fixed_points=None,
        refine_params=[STD_REFINE.copy()], fixed_scale_image=1,
        fixed_scale_coord=int(np.argmax(np.abs(t[1]))))


def noisy_copy(problem: BAProblem, seed: int, noise: float = 1.0) -> BAProblem:
    rng = np.random.default_rng(seed)
    return dataclasses.replace(
        problem, R=problem.R.copy(), t=problem.t.copy(), points=problem.points.copy(),
        camera_params=[p.copy() for p in problem.camera_params],
        obs_xy=problem.obs_xy + rng.normal(0, noise, problem.obs_xy.shape))


def adjusted_std(problem: BAProblem, seed: int, noise: float = 1.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(refined intrinsics, their predicted std) after adjusting one noise draw, started at
    the truth (least squares: the minimum, not a robust approximation of it)."""
    draw = noisy_copy(problem, seed, noise)
    summary = bundle_adjust(draw, dataclasses.replace(TRIVIAL, function_tolerance=1e-10))
    assert summary.termination != "max iterations"
    std = ba.intrinsics_std(draw, TRIVIAL)
    assert len(std) == 1 and std[0].shape == (4,)
    return draw.camera_params[0][STD_REFINE], std[0]


def test_intrinsics_std_is_the_marginal_covariance_of_the_normal_equations() -> None:
    """On a small problem with three models, held points and images, robust weights and an
    unrefined camera: sqrt(sigma^2 diag((J^T J)^-1)) of the full (not reduced) system, J by
    central differences, sigma^2 the weighted residuals' variance over the dof."""
    for loss in ("trivial", "cauchy"):
        problem = small_mixed_problem()
        options = BAOptions(loss=loss, loss_scale=2.0)
        H, _, lay, state = numeric_normal_equations(problem, options)
        r = ba._residuals(state, lay)
        _, rho1 = ba.robust_loss(loss, np.sum(r**2, axis=0), options.loss_scale)
        sigma2 = np.sum(r**2 * rho1) / (r.size - lay.num_cols - 3 * lay.num_free_points)
        cov = np.diag(np.linalg.inv(H))
        std = ba.intrinsics_std(problem, options)
        assert [len(s) for s in std] == [len(r) for r in problem.refine_params] == [2, 6, 0]
        for c, cols in enumerate(lay.intr_cols):
            expected = np.sqrt(sigma2 * cov[cols[:len(problem.refine_params[c])]])
            np.testing.assert_allclose(std[c], expected, rtol=1e-5)
        # The problem is left as it was.
        np.testing.assert_array_equal(problem.camera_params[0],
                                      small_mixed_problem().camera_params[0])


@pytest.mark.parametrize("noise", [1.0, 2.5])
def test_intrinsics_std_is_calibrated(noise: float) -> None:
    """Over 30 noise draws (least squares), the spread of the refined fx, fy, cx, cy is what
    intrinsics_std predicts, and the prediction follows the noise level (sigma is estimated
    from the residuals, not assumed to be 1 px)."""
    problem = std_problem()
    estimates, predicted = zip(*(adjusted_std(problem, 100 + k, noise) for k in range(30)))
    estimates, predicted = np.array(estimates), np.array(predicted)
    empirical = np.sqrt(np.mean((estimates - STD_PARAMS[STD_REFINE]) ** 2, axis=0))
    mean_predicted = predicted.mean(axis=0)
    print(f"\nnoise {noise}: empirical {np.round(empirical, 3)}, "
          f"predicted {np.round(mean_predicted, 3)}")
    # Sampling error of a 30-draw spread: ~13 %.
    assert np.all((0.7 < empirical / mean_predicted) & (empirical / mean_predicted < 1.4))
    # One draw's prediction is stable (sigma^2 from ~4700 residuals).
    assert np.all(predicted.std(axis=0) < 0.1 * mean_predicted)
    # At 1 px: ~1.2 px focal, ~2.5 px cx, ~4 px cy.
    assert np.all(mean_predicted > 0.5 * noise) and np.all(mean_predicted < 10 * noise)


def test_intrinsics_std_shrinks_as_one_over_sqrt_of_the_points() -> None:
    few = adjusted_std(std_problem(300), seed=7)[1]
    many = adjusted_std(std_problem(1200), seed=7)[1]  # the same 300 points and 900 more
    ratio = many / few
    print(f"\nstd 300 points {np.round(few, 3)}, 1200 {np.round(many, 3)}: {np.round(ratio, 3)}")
    assert np.all((0.35 < ratio) & (ratio < 0.65))


def test_principal_point_std_of_a_narrow_field_of_view_is_much_larger() -> None:
    """Five times the focal (and the distance): the principal point is hardly told from a
    rotation any more."""
    wide = adjusted_std(std_problem(), seed=11)[1]
    narrow = adjusted_std(std_problem(narrow=5.0), seed=11)[1]
    print(f"\nstd wide {np.round(wide, 3)}, narrow {np.round(narrow, 3)}")
    assert np.all(narrow[2:] > 3 * wide[2:])
    assert np.all(np.isfinite(narrow))


def test_intrinsics_std_of_an_unconstrained_parameter_is_huge_or_infinite() -> None:
    """A refined camera no image uses: nothing determines its parameters."""
    problem = small_mixed_problem()
    problem.camera_models.append("PINHOLE")
    problem.camera_params.append(np.array([1290.0, 1295, 800, 600]))
    problem.refine_params.append(np.array([0, 2]))
    std = ba.intrinsics_std(problem, BAOptions())
    determined = ba.intrinsics_std(small_mixed_problem(), BAOptions())
    # The rest is unaffected, but for sigma^2 (two more unknowns in the dof: 0.4 %).
    np.testing.assert_allclose(std[0], determined[0], rtol=1e-2)
    assert np.all(std[3] > 1e6 * np.max(determined[0]))


def chain_problem(n_images: int, views_per_point: int, seed: int = 0) -> BAProblem:
    """Cameras along a line, each point seen by ``views_per_point`` consecutive cameras:
    the reduced system's image pairs are coupled only near its diagonal (a drive)."""
    rng = np.random.default_rng(seed)
    n_points = 10 * n_images
    first = np.arange(n_points) // 10 - views_per_point // 2
    obs_point = np.repeat(np.arange(n_points), views_per_point)
    obs_image = (first[:, None] + np.arange(views_per_point)).ravel()
    keep = (obs_image >= 0) & (obs_image < n_images)
    obs_point, obs_image = obs_point[keep], obs_image[keep]
    centers = np.column_stack([np.arange(n_images) * 0.2, np.zeros(n_images), np.zeros(n_images)])
    points = np.column_stack([np.arange(n_points) / 10 * 0.2 + rng.uniform(-0.3, 0.3, n_points),
                              rng.uniform(-1, 1, n_points), rng.uniform(4, 6, n_points)])
    R = np.tile(np.eye(3), (n_images, 1, 1))
    t = -centers
    x_cam = points[obs_point] + t[obs_image]
    xy = 500 * x_cam[:, :2] / x_cam[:, 2:] + 320 + rng.normal(0, 0.5, (len(obs_point), 2))
    fixed = np.zeros(n_images, bool)
    fixed[0] = True
    return BAProblem(["PINHOLE"], [np.array([500.0, 500.0, 320.0, 320.0])],
                     np.zeros(n_images, np.int64), R, t + rng.normal(0, 0.01, t.shape),
                     points + rng.normal(0, 0.01, points.shape), obs_image, obs_point, xy,
                     fixed, None, [np.zeros(0, np.int64)], fixed_scale_image=1)


def test_a_sparsely_coupled_reduced_system_goes_to_superlu_with_the_dense_step(monkeypatch):
    """Above _SPARSE_SOLVE_MIN_UNKNOWNS, a system whose image pairs are mostly uncoupled is
    held sparse even below _DENSE_SOLVE_MAX_UNKNOWNS; its step equals the dense one's."""
    chain = chain_problem(120, 3)
    lay = ba._build_layout(chain)
    assert ba._SPARSE_SOLVE_MIN_UNKNOWNS <= lay.num_cols <= ba._DENSE_SOLVE_MAX_UNKNOWNS
    assert not lay.dense
    assert ba._build_layout(chain_problem(120, 120)).dense  # every pair coupled: dense
    assert ba._build_layout(chain_problem(60, 3)).dense      # too few unknowns: dense

    options = BAOptions()
    lin = ba._linearize(ba._State.of(chain), lay, options)
    sparse_cams, sparse_points = ba._solve(lin, lay, 1e-4)
    monkeypatch.setattr(ba, "_SPARSE_SOLVE_MIN_UNKNOWNS", 10**9)
    dense_lay = ba._build_layout(chain)
    assert dense_lay.dense
    dense_lin = ba._linearize(ba._State.of(chain), dense_lay, options)
    dense_cams, dense_points = ba._solve(dense_lin, dense_lay, 1e-4)
    np.testing.assert_allclose(sparse_cams, dense_cams, rtol=1e-8,
                               atol=1e-8 * np.abs(dense_cams).max())
    np.testing.assert_allclose(sparse_points, dense_points, rtol=1e-8,
                               atol=1e-8 * np.abs(dense_points).max())


# --- the compiled kernels ----------------------------------------------------------------------

def test_kernels_compile_once_for_every_kind_of_problem(monkeypatch) -> None:
    """compile_all (what setup runs) gives each loop the argument types of every
    adjustment: dense and sparse, held points and intrinsics add no compilation."""
    from sfm_cli.geometry import ba_kernels, ba_loops

    ba_kernels.compile_all()
    loops = [getattr(ba_loops, name) for name in ba_kernels.LOOPS]
    before = {k.py_func.__name__: list(k.signatures) for k in loops}
    assert all(len(s) == 1 for s in before.values())
    monkeypatch.setattr(ba_kernels, "_just_in_time", True)  # numba's loops, whatever the size
    bundle_adjust(small_mixed_problem(), BAOptions(max_iterations=3))
    monkeypatch.setattr(ba, "_DENSE_SOLVE_MAX_UNKNOWNS", 0)
    bundle_adjust(small_mixed_problem(seed=1), BAOptions(max_iterations=3))
    assert {k.py_func.__name__: list(k.signatures) for k in loops} == before


def _adjusted(seed: int = 2) -> tuple[float, np.ndarray, np.ndarray]:
    problem = small_mixed_problem(seed=seed)
    summary = bundle_adjust(problem, BAOptions(max_iterations=10))
    return summary.final_cost, problem.R.copy(), problem.points.copy()


def _assert_same(results: list[tuple[float, np.ndarray, np.ndarray]]) -> None:
    assert results[0][0] == results[1][0]
    np.testing.assert_array_equal(results[0][1], results[1][1])
    np.testing.assert_array_equal(results[0][2], results[1][2])


def test_adjustment_does_not_depend_on_the_number_of_threads(monkeypatch) -> None:
    import numba

    from sfm_cli.geometry import ba_kernels

    monkeypatch.setattr(ba_kernels, "_just_in_time", True)  # numba's threads
    results = []
    for threads in (1, numba.config.NUMBA_NUM_THREADS):
        numba.set_num_threads(threads)
        try:
            results.append(_adjusted())
        finally:
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    _assert_same(results)


def _needs_ahead_of_time_build() -> None:
    from sfm_cli.geometry import ba_kernels

    if ba_kernels._AHEAD_OF_TIME is None:
        pytest.skip("no ahead-of-time build of ba_loops.py (scripts/setup.sh makes it)")


def test_the_ahead_of_time_loops_give_the_numbers_of_numbas(monkeypatch) -> None:
    from sfm_cli.geometry import ba_kernels

    _needs_ahead_of_time_build()
    monkeypatch.setattr(ba_kernels, "NUMBA_LOAD_SECONDS", float("inf"))
    results = []
    for just_in_time in (False, True):
        monkeypatch.setattr(ba_kernels, "_just_in_time", just_in_time)
        results.append(_adjusted())
    _assert_same(results)


def test_the_ahead_of_time_loops_hand_over_to_numba_after_their_budget(monkeypatch) -> None:
    from sfm_cli.geometry import ba_kernels

    _needs_ahead_of_time_build()
    assert ba_kernels.extra_seconds(200_000) == 2 * ba_kernels.extra_seconds(100_000)
    assert ba_kernels.extra_seconds(50_000) == ba_kernels.extra_seconds(100_000) / 4
    monkeypatch.setattr(ba_kernels, "_just_in_time", False)
    monkeypatch.setattr(ba_kernels, "_ahead_of_time_extra", 0.0)
    monkeypatch.setattr(ba_kernels, "NUMBA_LOAD_SECONDS", float("inf"))
    _adjusted()
    spent = ba_kernels._ahead_of_time_extra
    assert spent > 0 and not ba_kernels._just_in_time
    monkeypatch.setattr(ba_kernels, "NUMBA_LOAD_SECONDS", 1.5 * spent)
    _adjusted()  # exhausts the budget half way: numba's from then on
    assert ba_kernels._just_in_time and ba_kernels._ahead_of_time_extra <= 1.5 * spent
    # a small adjustment in a fresh process never imports numba
    code = ("import sys; sys.path.insert(0, 'tests'); "
            "from test_bundle_adjustment import _adjusted; _adjusted(); "
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout
    assert out.strip() == "False"


def test_a_changed_loop_source_has_no_ahead_of_time_build(tmp_path, monkeypatch) -> None:
    from sfm_cli.geometry import ba_kernels

    name = ba_kernels.ahead_of_time_name()
    changed = tmp_path / "ba_loops.py"
    changed.write_bytes(ba_kernels.LOOPS_SOURCE.read_bytes() + b"# edited\n")
    monkeypatch.setattr(ba_kernels, "LOOPS_SOURCE", changed)
    assert ba_kernels.ahead_of_time_name() != name and ba_kernels._ahead_of_time() is None
