"""Camera models against COLMAP's formulas, round trips and finite differences; rotations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from sfm_cli.errors import SfmError
from sfm_cli.geometry import camera_models as cm
from sfm_cli.geometry.bundle_adjustment import BAOptions, BAProblem, bundle_adjust
from sfm_cli.geometry.rotation import (
    angle_axis_to_rotmat,
    rotation_angle_deg,
    rotmat_to_angle_axis,
    skew,
)
from sfm_cli.io.colmap_model import read_model, write_model
from sfm_cli.io.features import (
    ImageSize,
    assign_cameras,
    known_intrinsics,
    read_intrinsics_file,
)
from sfm_cli.options import CameraOptions
from sfm_cli.scene.camera_prior import CameraPrior
from sfm_cli.scene.reconstruction import Camera, Image, Reconstruction

# Realistic intrinsics of a 1600 x 1200 image: distortion of a few to tens of pixels at the
# corners, as a consumer lens.
PARAMS = {
    "SIMPLE_PINHOLE": [1300.0, 800.5, 600.5],
    "PINHOLE": [1310.0, 1290.0, 805.0, 597.0],
    "SIMPLE_RADIAL": [1300.0, 800.5, 600.5, -0.08],
    "RADIAL": [1300.0, 800.5, 600.5, -0.12, 0.04],
    "OPENCV": [1310.0, 1290.0, 805.0, 597.0, -0.12, 0.04, 1.5e-3, -8e-4],
    # a fisheye lens of the same field of view: the angle off the axis, slightly compressed
    "OPENCV_FISHEYE": [1310.0, 1290.0, 805.0, 597.0, -0.05, 0.01, -2e-3, 4e-4],
    "FULL_OPENCV": [1310.0, 1290.0, 805.0, 597.0, -0.12, 0.04, 1.5e-3, -8e-4, 5e-3, 0.06, 0.01,
                    2e-3],
    "SIMPLE_RADIAL_FISHEYE": [1300.0, 800.5, 600.5, -0.06],
    "RADIAL_FISHEYE": [1300.0, 800.5, 600.5, -0.06, 0.012],
    "THIN_PRISM_FISHEYE": [1310.0, 1290.0, 805.0, 597.0, -0.05, 0.01, 1.5e-3, -8e-4, -2e-3,
                           4e-4, 6e-4, -9e-4],
    "SIMPLE_FISHEYE": [1300.0, 800.5, 600.5],
    "FISHEYE": [1310.0, 1290.0, 805.0, 597.0],
}
FISHEYE_MODELS = [m for m in PARAMS if cm.CAMERA_MODELS[m].fisheye]


def points_in_view(n: int = 500, seed: int = 0) -> np.ndarray:
    """Camera-frame points whose projections cover the whole 1600 x 1200 image."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(1.0, 20.0, n)
    uv = rng.uniform([-0.6, -0.45], [0.6, 0.45], (n, 2))
    return np.column_stack([uv * z[:, None], z])


@pytest.mark.parametrize("model", list(PARAMS))
def test_models_match_colmap_names_and_parameter_counts(model: str) -> None:
    assert cm.num_params(model) == len(cm.param_names(model)) == len(PARAMS[model])
    indices = (list(cm.focal_indices(model)) + list(cm.principal_point_indices(model))
               + list(cm.distortion_indices(model)))
    assert sorted(indices) == list(range(cm.num_params(model)))
    names = cm.param_names(model)
    assert all(names[i].startswith("f") for i in cm.focal_indices(model))
    assert [names[i] for i in cm.principal_point_indices(model)] == ["cx", "cy"]


def test_opencv_projection_is_colmaps_formula() -> None:
    """Written out from COLMAP's OpenCVCameraModel::Distortion, term by term."""
    fx, fy, cx, cy, k1, k2, p1, p2 = PARAMS["OPENCV"]
    X = points_in_view(50)
    u, v = X[:, 0] / X[:, 2], X[:, 1] / X[:, 2]
    u2, uv, v2 = u * u, u * v, v * v
    r2 = u2 + v2
    radial = k1 * r2 + k2 * r2 * r2
    du = u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2)
    dv = v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2)
    expected = np.column_stack([fx * (u + du) + cx, fy * (v + dv) + cy])
    np.testing.assert_allclose(cm.project("OPENCV", PARAMS["OPENCV"], X), expected, rtol=0,
                               atol=1e-9)


def test_radial_models_are_colmaps_formula() -> None:
    X = points_in_view(50)
    u, v = X[:, 0] / X[:, 2], X[:, 1] / X[:, 2]
    r2 = u * u + v * v
    f, cx, cy, k = PARAMS["SIMPLE_RADIAL"]
    expected = np.column_stack([f * u * (1 + k * r2) + cx, f * v * (1 + k * r2) + cy])
    np.testing.assert_allclose(cm.project("SIMPLE_RADIAL", PARAMS["SIMPLE_RADIAL"], X),
                               expected, atol=1e-9)
    f, cx, cy, k1, k2 = PARAMS["RADIAL"]
    scale = 1 + k1 * r2 + k2 * r2 * r2
    expected = np.column_stack([f * u * scale + cx, f * v * scale + cy])
    np.testing.assert_allclose(cm.project("RADIAL", PARAMS["RADIAL"], X), expected, atol=1e-9)


@pytest.mark.parametrize("model", list(PARAMS))
def test_undistortion_inverts_projection(model: str) -> None:
    X = points_in_view()
    xy = cm.project(model, PARAMS[model], X)
    # The distortion matters (tens of pixels at the corners) or the test would be trivial.
    if cm.distortion_indices(model) and not cm.CAMERA_MODELS[model].fisheye:
        undistorted = cm.normalized_to_pixel(model, np.r_[PARAMS[model][:-len(
            cm.distortion_indices(model))], [0.0] * len(cm.distortion_indices(model))],
            X[:, :2] / X[:, 2:])
        assert np.max(np.linalg.norm(xy - undistorted, axis=1)) > 10.0
    uv = cm.pixel_to_normalized(model, PARAMS[model], xy)
    np.testing.assert_allclose(uv, X[:, :2] / X[:, 2:], rtol=0, atol=1e-10)
    np.testing.assert_allclose(cm.normalized_to_pixel(model, PARAMS[model], uv), xy, rtol=0,
                               atol=1e-7)


def test_per_point_parameters_broadcast() -> None:
    X = points_in_view(20)
    params = np.tile(PARAMS["RADIAL"], (20, 1))
    params[:, 0] *= np.linspace(0.9, 1.1, 20)
    expected = np.stack([cm.project("RADIAL", p, x[None])[0] for p, x in zip(params, X)])
    np.testing.assert_allclose(cm.project("RADIAL", params, X), expected, atol=1e-9)


@pytest.mark.parametrize("model", list(PARAMS))
def test_jacobians_match_central_differences(model: str) -> None:
    X = points_in_view(100, seed=1)
    params = np.asarray(PARAMS[model])
    xy, J_point, J_params = cm.project_jacobians(model, params, X)
    np.testing.assert_allclose(xy, cm.project(model, params, X), atol=1e-12)
    assert J_point.shape == (100, 2, 3) and J_params.shape == (100, 2, len(params))

    h_point = 1e-6 * X[:, 2:3]
    numeric_point = np.stack([
        (cm.project(model, params, X + h_point * e) - cm.project(model, params, X - h_point * e))
        / (2 * h_point) for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(J_point, numeric_point, rtol=1e-5, atol=1e-6)

    numeric_params = []
    for j in range(len(params)):
        h = 1e-6 * max(abs(params[j]), 1.0)  # a smaller step is rounding noise
        step = np.eye(len(params))[j] * h
        numeric_params.append((cm.project(model, params + step, X)
                               - cm.project(model, params - step, X)) / (2 * h))
    np.testing.assert_allclose(J_params, np.stack(numeric_params, axis=-1), rtol=1e-5,
                               atol=1e-5)


@pytest.mark.parametrize("model", FISHEYE_MODELS)
def test_fisheye_jacobians_on_and_near_the_axis(model: str) -> None:
    """The fisheye map's factors are series near the axis (atan(r) / r cancels there): the
    Jacobians stay right across the switch, and on the axis itself."""
    params = np.asarray(PARAMS[model])
    r = np.array([0.0, 1e-7, 5e-5, 9.9e-5, 1.01e-4, 3e-4, 1e-2])
    X = np.column_stack([r * 0.6, r * 0.8, np.ones_like(r)]) * 2.0
    _, J_point, J_params = cm.project_jacobians(model, params, X)

    def central(f, h: float) -> np.ndarray:
        return (f(h) - f(-h)) / (2 * h)

    numeric = np.stack([central(lambda h, e=e: cm.project(model, params, X + h * e), 1e-7)
                        for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(J_point, numeric, rtol=1e-6, atol=1e-3)
    numeric = np.stack([central(lambda h, e=e: cm.project(model, params + h * e, X), 1e-3)
                        for e in np.eye(len(params))], axis=-1)
    np.testing.assert_allclose(J_params, numeric, rtol=1e-6, atol=1e-6)
    xy = cm.project(model, params, X)
    np.testing.assert_allclose(cm.pixel_to_normalized(model, params, xy), X[:, :2] / X[:, 2:],
                               atol=1e-12)


def test_fisheye_rays_from_90_degrees_have_no_normalized_point() -> None:
    """A fisheye image holds rays up to and past 90 degrees off the axis; those have no point
    on z = 1, which is NaN rather than a wrong point (COLMAP leaves them unscaled)."""
    f, cx, cy = PARAMS["SIMPLE_FISHEYE"]
    angles = np.array([0.3, 1.5, np.pi / 2, 1.7])
    xy = np.column_stack([cx + f * angles, np.full(4, cy)])
    uv = cm.pixel_to_normalized("SIMPLE_FISHEYE", PARAMS["SIMPLE_FISHEYE"], xy)
    np.testing.assert_allclose(uv[:2, 0], np.tan(angles[:2]), rtol=1e-12)
    assert np.all(np.isnan(uv[2:]))


def test_focal_length_and_default_params() -> None:
    assert cm.focal_length("PINHOLE", PARAMS["PINHOLE"]) == pytest.approx(1300.0)
    assert cm.focal_length("SIMPLE_RADIAL", PARAMS["SIMPLE_RADIAL"]) == 1300.0
    np.testing.assert_array_equal(cm.default_params("OPENCV", 1000.0, 640, 480),
                                  [1000, 1000, 320, 240, 0, 0, 0, 0])
    np.testing.assert_array_equal(cm.default_params("SIMPLE_RADIAL", 900.0, 640, 480),
                                  [900, 320, 240, 0])


def test_from_K_and_to_K() -> None:
    K = np.array([[1000.0, 0, 320.0], [0, 1010.0, 241.0], [0, 0, 1]])
    np.testing.assert_array_equal(cm.from_K("PINHOLE", K), [1000, 1010, 320, 241])
    np.testing.assert_array_equal(cm.from_K("SIMPLE_RADIAL", K), [1005, 320, 241, 0])
    np.testing.assert_array_equal(cm.to_K("PINHOLE", cm.from_K("PINHOLE", K)), K)


def test_unknown_model_and_wrong_parameter_count_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown camera model"):
        cm.project("FOV", [1.0, 2.0, 3.0, 4.0, 0.1], points_in_view(3))
    with pytest.raises(ValueError, match="takes 4 parameters"):
        cm.project("PINHOLE", [1.0, 2.0, 3.0], points_in_view(3))


# --- the table ---------------------------------------------------------------------------------

def pycolmap_camera(model: str, focal: float = 1300.0) -> pycolmap.Camera:
    return pycolmap.Camera.create_from_model_name(1, model, focal, 1600, 1200)


def test_table_is_colmaps_list_of_models() -> None:
    """Ids, names, parameter names and which are focal / principal point / extra: pycolmap's."""
    theirs = {int(v): name for name, v in pycolmap.CameraModelId.__members__.items() if int(v) >= 0}
    assert {m.model_id: m.name for m in cm.CAMERA_MODELS.values()} == theirs
    assert list(cm.CAMERA_MODELS_BY_ID) == sorted(theirs)  # the table is in id order
    for model in cm.CAMERA_MODELS.values():
        camera = pycolmap_camera(model.name)
        assert cm.CAMERA_MODELS_BY_ID[model.model_id] is model
        assert model.param_names == tuple(n.strip() for n in camera.params_info.split(","))
        assert model.num_params == len(camera.params)
        assert model.focal == tuple(camera.focal_length_idxs())
        assert model.principal_point == tuple(camera.principal_point_idxs())
        assert model.distortion == tuple(camera.extra_params_idxs())
        assert len(model.coefficient) == (len(model.distortion) if model.projected else 0)
    assert set(PARAMS) == set(cm.PROJECTED_MODELS)


@pytest.mark.parametrize("model", cm.PROJECTED_MODELS)
def test_projected_models_project_as_pycolmap(model: str) -> None:
    camera = pycolmap_camera(model)
    np.testing.assert_array_equal(cm.default_params(model, 1300.0, 1600, 1200), camera.params)
    camera.params = PARAMS[model]
    X = points_in_view(200)
    xy = cm.project(model, PARAMS[model], X)
    np.testing.assert_allclose(xy, camera.img_from_cam(X), rtol=0, atol=1e-9)
    # COLMAP's undistortion iterates to ~1e-11; ours to 1e-13
    np.testing.assert_allclose(cm.pixel_to_normalized(model, PARAMS[model], xy),
                               camera.cam_from_img(xy), rtol=0, atol=1e-9)
    np.testing.assert_allclose(cm.to_K(model, PARAMS[model]), camera.calibration_matrix(),
                               rtol=0, atol=0)


def test_to_K_of_any_colmap_model_with_a_focal() -> None:
    for model in cm.CAMERA_MODELS.values():
        camera = pycolmap_camera(model.name)
        if not model.focal:  # EQUIRECTANGULAR
            with pytest.raises(ValueError, match="no focal length"):
                cm.to_K(model.name, camera.params)
            continue
        np.testing.assert_array_equal(cm.to_K(model.name, camera.params),
                                      camera.calibration_matrix())
    with pytest.raises(ValueError, match="unknown camera model"):
        cm.to_K("NO_SUCH_MODEL", [1.0, 2.0, 3.0])


@pytest.mark.parametrize("model", cm.PROJECTED_MODELS)
def test_a_projected_model_goes_through_options_priors_and_colmap_files(
        model: str, tmp_path: Path) -> None:
    """--camera-model / --camera-params, the camera prior, the COLMAP writer and reader (ours
    and pycolmap's) all read the one table."""
    params = PARAMS[model]
    opts = CameraOptions(camera_model=model, camera_params=",".join(map(str, params)))
    opts.check()
    intrinsics = known_intrinsics(opts)
    assert intrinsics.model == model and np.array_equal(intrinsics.params, params)
    prior = CameraPrior(1, model, 1600, 1200, intrinsics.params, intrinsics.source, True)
    np.testing.assert_array_equal(prior.calibration_matrix(), cm.to_K(model, params))
    distortion = dict(zip(cm.param_names(model), params))
    expected = [distortion.get(k, 0.0) for k in ("k1", "k2", "p1", "p2")]
    if model == "SIMPLE_RADIAL":
        expected[0] = distortion["k"]
    if cm.CAMERA_MODELS[model].opencv_compatible:
        np.testing.assert_array_equal(prior.distortion(), expected)
    else:  # fisheye and rational: OpenCV's four coefficients cannot stand for them
        with pytest.raises(ValueError, match="not OpenCV's"):
            prior.distortion()
    (tmp_path / "cameras.txt").write_text(f"1 {model} 1600 1200 {' '.join(map(str, params))}\n")
    assert read_intrinsics_file(tmp_path / "cameras.txt").model == model
    for text in (False, True):
        folder = tmp_path / f"model-{text}"
        rec = _one_camera(model, params)
        write_model(rec, folder, text=text)
        assert pycolmap.Reconstruction(folder).camera(1).model.name == model
        back = read_model(folder).cameras[1]
        assert back.model == model and np.array_equal(back.params, params)


def test_a_model_we_cannot_project_is_read_and_written_then_refused(tmp_path: Path) -> None:
    model = cm.CAMERA_MODELS["FOV"]
    assert not model.projected
    params = pycolmap_camera(model.name).params
    for text in (False, True):
        write_model(_one_camera(model.name, params), tmp_path / f"m{text}", text=text)
        assert read_model(tmp_path / f"m{text}").cameras[1].model == model.name
    with pytest.raises(ValueError, match="unknown camera model"):
        cm.pixel_to_normalized(model.name, params, np.zeros((1, 2)))
    with pytest.raises(SfmError, match="unknown camera model 'FOV'"):
        CameraOptions(camera_model=model.name).check()
    (tmp_path / "cameras.txt").write_text(f"1 {model.name} 1600 1200 "
                                          f"{' '.join(map(str, params))}\n")
    with pytest.raises(SfmError, match="FOV is not supported"):
        read_intrinsics_file(tmp_path / "cameras.txt")


def _one_camera(model: str, params: list[float]) -> Reconstruction:
    return Reconstruction(cameras={1: Camera(1, model, 1600, 1200, params)},
                          images={1: Image(1, "a.jpg", 1, np.eye(3), [0, 0, 1], np.zeros((0, 2)))})


# --- rotations -------------------------------------------------------------------------------

def unit_axes(n: int, seed: int = 0) -> np.ndarray:
    axes = np.random.default_rng(seed).normal(size=(n, 3))
    return axes / np.linalg.norm(axes, axis=1, keepdims=True)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 1e-4, 1e-3, 0.5, 2.0, 3.0,
                                   np.pi - 1e-4, np.pi - 1e-8])
def test_angle_axis_round_trip(angle: float) -> None:
    w = unit_axes(200) * angle
    R = angle_axis_to_rotmat(w)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)
    np.testing.assert_allclose(rotmat_to_angle_axis(R), w, rtol=0, atol=1e-13)
    np.testing.assert_allclose(rotation_angle_deg(R, np.eye(3)), np.degrees(angle), rtol=1e-9,
                               atol=1e-12)


def test_rotation_at_pi_round_trips_up_to_the_sign_of_the_axis() -> None:
    w = unit_axes(50, seed=2) * np.pi
    R = angle_axis_to_rotmat(w)
    back = rotmat_to_angle_axis(R)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), np.pi, atol=1e-12)
    np.testing.assert_allclose(angle_axis_to_rotmat(back), R, atol=1e-13)


def test_rodrigues_matches_the_exponential_series_near_zero() -> None:
    w = np.array([3e-5, -1e-5, 2e-5])
    K = skew(w)
    series = np.eye(3) + K + K @ K / 2 + K @ K @ K / 6
    R = angle_axis_to_rotmat(w)
    off_diagonal = ~np.eye(3, dtype=bool)
    # Off the diagonal (~1e-5) to full relative precision; the diagonal to an ulp of 1.
    np.testing.assert_allclose(R[off_diagonal], series[off_diagonal], rtol=1e-12, atol=0)
    np.testing.assert_allclose(np.diag(R), np.diag(series), rtol=0, atol=3e-16)


def test_small_rotation_angles_are_accurate() -> None:
    # The arccos of the trace would give 0 or ~1e-6 noise here; atan2 keeps the digits.
    R = angle_axis_to_rotmat(unit_axes(10) * np.radians(1e-7))
    np.testing.assert_allclose(rotation_angle_deg(R, np.eye(3)), 1e-7, rtol=1e-6)


def test_rotation_angle_is_vectorised_and_relative() -> None:
    w_a, w_b = unit_axes(30, seed=3) * 0.7, unit_axes(30, seed=4) * 1.1
    R_a, R_b = angle_axis_to_rotmat(w_a), angle_axis_to_rotmat(w_b)
    angles = rotation_angle_deg(R_a, R_b)
    assert angles.shape == (30,)
    for k in range(30):
        relative = rotmat_to_angle_axis(R_a[k] @ R_b[k].T)
        assert angles[k] == pytest.approx(np.degrees(np.linalg.norm(relative)), abs=1e-10)
    R_stack = angle_axis_to_rotmat(np.zeros((4, 5, 3)))
    assert R_stack.shape == (4, 5, 3, 3) and rotation_angle_deg(R_stack, R_stack).shape == (4, 5)


def test_skew_is_the_cross_product() -> None:
    rng = np.random.default_rng(5)
    v, x = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    np.testing.assert_allclose((skew(v) @ x[:, :, None])[:, :, 0], np.cross(v, x), atol=1e-15)
    np.testing.assert_array_equal(skew(v), -np.swapaxes(skew(v), -1, -2))


# --- bundle adjustment through the table ---------------------------------------------------------

def _look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-to-camera rotation of a camera at ``center`` looking at ``target``."""
    z = (target - center) / np.linalg.norm(target - center)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def test_bundle_adjustment_recovers_a_fisheye_lens() -> None:
    """Bundle adjustment knows OPENCV_FISHEYE through the table alone: 8 cameras of a lens
    seeing up to ~88 degrees off its axis, started at focal +5 %, the principal point 8 px
    off and no distortion, end at the true lens within the noise."""
    truth = np.array([560.0, 565.0, 803.0, 597.0, -0.04, 0.01, -3e-3, 5e-4])
    rng = np.random.default_rng(0)
    n_images, n_points = 8, 600
    angles = np.radians(np.linspace(-30, 30, n_images))
    centers = np.column_stack([3 * np.sin(angles), 0.3 * np.cos(2 * angles),
                               -3 * np.cos(angles)])
    R = np.stack([_look_at(c, np.zeros(3)) for c in centers])
    t = -(R @ centers[:, :, None])[:, :, 0]
    points = rng.uniform([-6, -4, -1.0], [6, 4, 3.0], (n_points, 3))
    obs_image = np.repeat(np.arange(n_images), n_points)
    obs_point = np.tile(np.arange(n_points), n_images)
    x_cam = (R[obs_image] @ points[obs_point][:, :, None])[:, :, 0] + t[obs_image]
    front = x_cam[:, 2] > 0.2
    xy = np.full((len(x_cam), 2), -1.0)
    xy[front] = cm.project("OPENCV_FISHEYE", truth, x_cam[front])
    seen = front & np.all((xy > 0) & (xy < [1600, 1200]), axis=1)
    off_axis = np.degrees(np.arctan2(np.linalg.norm(x_cam[seen, :2], axis=1), x_cam[seen, 2]))
    assert off_axis.max() > 80  # a fisheye's field of view, where a pinhole model cannot go

    w = rng.normal(size=(n_images, 3))
    w *= np.radians(1.0) / np.linalg.norm(w, axis=1, keepdims=True)
    R0, t0 = angle_axis_to_rotmat(w) @ R, t + 0.03 * rng.normal(size=t.shape)
    R0[0], t0[0] = R[0], t[0]  # the gauge: image 0 and one coordinate of image 1
    coord = int(np.argmax(np.abs(t[1])))
    t0[1, coord] = t[1, coord]
    start = truth.copy()
    start[:2] *= 1.05
    start[2:4] += (6.0, -5.0)
    start[4:] = 0.0
    fixed = np.zeros(n_images, bool)
    fixed[0] = True
    problem = BAProblem(
        camera_models=["OPENCV_FISHEYE"], camera_params=[start],
        image_camera=np.zeros(n_images, np.int64), R=R0, t=t0,
        points=points + rng.normal(0, 0.05, points.shape), obs_image=obs_image[seen],
        obs_point=obs_point[seen], obs_xy=xy[seen] + rng.normal(0, 0.5, (int(seen.sum()), 2)),
        fixed_images=fixed, fixed_points=None, refine_params=[np.arange(8)],
        fixed_scale_image=1, fixed_scale_coord=coord)
    summary = bundle_adjust(problem, BAOptions(loss="trivial"))
    assert summary.initial_rmse_px > 20 and summary.final_rmse_px < 0.75
    found = problem.camera_params[0]
    np.testing.assert_allclose(found[:4], truth[:4], atol=1.5)  # pixels
    np.testing.assert_allclose(found[4:], truth[4:], atol=2e-3)
    assert rotation_angle_deg(problem.R, R).max() < 0.1


# --- cameras of images ---------------------------------------------------------------------------

def test_camera_per_folder_gives_each_sub_folder_its_camera() -> None:
    """COLMAP's single_camera_per_folder: alike images share one camera by default, and with
    --camera-per-folder the two sub-folders get one each (the folder of the image's name)."""
    images = [ImageSize(name, 640, 480, 700.0, "Cam X") for name in
              ("left/0001.jpg", "left/0002.jpg", "right/0001.jpg", "right/0002.jpg")]
    camera_of, cameras = assign_cameras(images, CameraOptions())
    assert len(cameras) == 1
    opts = CameraOptions(camera_per_folder=True)
    opts.check()
    camera_of, cameras = assign_cameras(images, opts)
    assert len(cameras) == 2
    assert camera_of["left/0001.jpg"] == camera_of["left/0002.jpg"] != \
        camera_of["right/0001.jpg"] == camera_of["right/0002.jpg"]
    assert all(cam.prior_source == "exif" and cam.params[0] == 700.0
               for cam in cameras.values())
    # images at the top level are a folder of their own
    top = [ImageSize("a.jpg", 640, 480), ImageSize("b.jpg", 640, 480)]
    assert len(assign_cameras(top + images, opts)[1]) == 3


def test_camera_per_folder_refuses_two_sizes_in_a_folder_and_single_camera() -> None:
    images = [ImageSize("left/0001.jpg", 640, 480), ImageSize("left/0002.jpg", 480, 640)]
    with pytest.raises(SfmError, match="folder 'left' holds images of two sizes.*0002.jpg "
                                       "480 x 640"):
        assign_cameras(images, CameraOptions(camera_per_folder=True))
    with pytest.raises(SfmError, match="exclude each other"):
        CameraOptions(camera_per_folder=True, single_camera=True).check()
