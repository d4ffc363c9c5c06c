"""Property tests (hypothesis) of the pure geometry in sfm_cli/geometry.

Each property holds for every input in a sane range: rotations of any angle, cameras with
small distortion, random two-view and multi-view scenes in front of the cameras. Examples
are derandomized, so a run (and CI) is reproducible; scenes are drawn from a seed hypothesis
chooses, the quantities that matter (angles, distortion, scale) by hypothesis itself.
"""

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from sfm_cli.geometry.camera_models import (
    PROJECTED_MODELS,
    distortion_indices,
    focal_indices,
    num_params,
    pixel_to_normalized,
    principal_point_indices,
    project,
    project_jacobians,
)
from sfm_cli.geometry.rotation import (
    angle_axis_to_rotmat,
    rotation_angle_deg,
    rotmat_to_angle_axis,
    skew,
)
from sfm_cli.geometry.similarity import align_similarity, robust_align
from sfm_cli.geometry.triangulation import (
    max_triangulation_angle,
    pairs_within_groups,
    refine_points,
    triangulate_dlt,
    triangulate_two_view,
)
from sfm_cli.geometry.two_view import (
    cheirality_mask,
    decompose_essential,
    essential_from_pose,
    pose_from_essential,
    refine_relative_pose,
    sampson_error,
)


def prop(max_examples: int = 60):
    return settings(max_examples=max_examples, deadline=None, derandomize=True)


seeds = st.integers(0, 2**32 - 1)
unit = st.floats(-1.0, 1.0, allow_nan=False)


@st.composite
def unit_vectors(draw):
    v = np.array([draw(unit), draw(unit), draw(unit)])
    assume(np.linalg.norm(v) > 0.1)
    return v / np.linalg.norm(v)


@st.composite
def angle_axes(draw, max_angle: float = np.pi):
    """Angle-axis vectors with angles in [0, max_angle], including exact 0 and tiny ones."""
    angle = draw(st.one_of(st.just(0.0), st.floats(0.0, 1e-5),
                           st.floats(0.0, max_angle, allow_nan=False)))
    return angle * draw(unit_vectors())


@st.composite
def rotations(draw, max_angle: float = np.pi):
    return angle_axis_to_rotmat(draw(angle_axes(max_angle)))


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


# --- rotation.py --------------------------------------------------------------------------
@prop(200)
@given(angle_axes())
def test_rotation_is_orthonormal_and_proper(w):
    R = angle_axis_to_rotmat(w)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0, atol=1e-12)
    assert np.allclose(R @ w, w, atol=1e-12)  # the axis is fixed


@prop(200)
@given(angle_axes())
def test_angle_axis_round_trip(w):
    w_back = rotmat_to_angle_axis(angle_axis_to_rotmat(w))
    angle = np.linalg.norm(w)
    assert np.linalg.norm(w_back) <= np.pi + 1e-12
    if angle < np.pi - 1e-3:
        assert np.allclose(w_back, w, atol=1e-9)
    else:  # at pi, +n and -n are the same rotation
        assert min(np.linalg.norm(w_back - w), np.linalg.norm(w_back + w)) < 1e-6
    assert np.allclose(angle_axis_to_rotmat(w_back), angle_axis_to_rotmat(w), atol=1e-9)


@prop(100)
@given(st.floats(np.pi, 4 * np.pi), unit_vectors())
def test_angles_beyond_pi_come_back_as_the_same_rotation(angle, axis):
    R = angle_axis_to_rotmat(angle * axis)
    w = rotmat_to_angle_axis(R)
    assert np.linalg.norm(w) <= np.pi + 1e-12
    assert np.allclose(angle_axis_to_rotmat(w), R, atol=1e-9)


@prop(100)
@given(angle_axes(), angle_axes())
def test_rotation_angle_is_the_angle_of_the_relative_rotation(w_a, w_b):
    R_a, R_b = angle_axis_to_rotmat(w_a), angle_axis_to_rotmat(w_b)
    expected = np.degrees(np.linalg.norm(rotmat_to_angle_axis(R_a @ R_b.T)))
    assert np.isclose(rotation_angle_deg(R_a, R_b), expected, atol=1e-7)
    assert np.isclose(rotation_angle_deg(R_a, R_b), rotation_angle_deg(R_b, R_a), atol=1e-9)
    assert rotation_angle_deg(R_a, R_a) < 1e-6


@prop(100)
@given(angle_axes(), angle_axes())
def test_skew_is_the_cross_product(v, x):
    v, x = 3.0 * v, -2.0 * x
    assert np.allclose(skew(v) @ x, np.cross(v, x), atol=1e-12)
    assert np.allclose(skew(v), -skew(v).T)


# --- camera_models.py ---------------------------------------------------------------------
MODELS = list(PROJECTED_MODELS)
# Small distortion, as calibrated lenses have: monotonic over the normalized range used below.
DISTORTION_RANGE = {"k1": 0.15, "k2": 0.05, "p": 0.01}


@st.composite
def cameras(draw):
    model = draw(st.sampled_from(MODELS))
    params = np.zeros(num_params(model))
    f = draw(st.floats(200.0, 3000.0))
    focal = focal_indices(model)
    params[list(focal)] = [f * draw(st.floats(0.9, 1.1)) if k else f for k in range(len(focal))]
    params[list(principal_point_indices(model))] = (draw(st.floats(100.0, 2000.0)),
                                                    draw(st.floats(100.0, 2000.0)))
    ranges = {"SIMPLE_RADIAL": ["k1"], "RADIAL": ["k1", "k2"],
              "OPENCV": ["k1", "k2", "p", "p"], "SIMPLE_RADIAL_FISHEYE": ["k1"],
              "RADIAL_FISHEYE": ["k1", "k2"], "OPENCV_FISHEYE": ["k1", "k2", "k2", "k2"],
              "FULL_OPENCV": ["k1", "k2", "p", "p", "k2", "k1", "k2", "k2"],
              "THIN_PRISM_FISHEYE": ["k1", "k2", "p", "p", "k2", "k2", "p", "p"]
              }.get(model, [])
    for index, name in zip(distortion_indices(model), ranges):
        r = DISTORTION_RANGE[name]
        params[index] = draw(st.floats(-r, r))
    return model, params


def camera_points(seed: int, n: int = 50) -> np.ndarray:
    """Points in front of the camera within a normalized field of view of +-0.6."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.5, 50.0, n)
    uv = rng.uniform(-0.6, 0.6, (n, 2))
    return np.column_stack([uv * z[:, None], z])


@prop(150)
@given(cameras(), seeds)
def test_project_then_pixel_to_normalized_round_trip(camera, seed):
    model, params = camera
    X = camera_points(seed)
    uv = pixel_to_normalized(model, params, project(model, params, X))
    assert np.all(np.isfinite(uv))
    assert np.allclose(uv, X[:, :2] / X[:, 2:], atol=1e-9)


@prop(60)
@given(cameras(), seeds)
def test_projection_jacobians_match_central_differences(camera, seed):
    model, params = camera
    X = camera_points(seed, 20)
    xy, J_point, J_params = project_jacobians(model, params, X)
    assert np.allclose(xy, project(model, params, X))
    for j in range(3):
        h = 1e-6 * np.maximum(np.abs(X[:, j]), 1.0)
        dX = np.zeros_like(X)
        dX[:, j] = h
        numeric = (project(model, params, X + dX) - project(model, params, X - dX)) \
            / (2 * h[:, None])
        assert np.allclose(J_point[:, :, j], numeric, rtol=1e-5, atol=1e-5)
    for k in range(len(params)):
        h = 1e-6 * max(abs(params[k]), 1.0)
        dp = np.zeros_like(params)
        dp[k] = h
        numeric = (project(model, params + dp, X) - project(model, params - dp, X)) / (2 * h)
        assert np.allclose(J_params[:, :, k], numeric, rtol=1e-5, atol=1e-4)


# --- two_view.py --------------------------------------------------------------------------
@st.composite
def two_view_scenes(draw):
    """Camera 0 at the origin, camera 1 = (R, t) looking at the same points, which lie in
    front of both; the baseline is 0.05 to 5 times the distance to the scene's centre."""
    R = draw(rotations(max_angle=np.radians(60)))
    seed = draw(seeds)
    rng = np.random.default_rng(seed)
    distance = draw(st.floats(2.0, 20.0))
    centre = np.array([0.0, 0.0, distance])
    X = centre + rng.uniform(-0.3, 0.3, (60, 3)) * distance
    # camera 1's centre: a sideways step from camera 0, looking back at the scene
    C = draw(unit_vectors()) * distance * draw(st.floats(0.05, 1.0))
    t = -R @ C
    Xc1 = X @ R.T + t
    assume(np.all(X[:, 2] > 0.1 * distance) and np.all(Xc1[:, 2] > 0.1 * distance))
    y0 = X[:, :2] / X[:, 2:]
    y1 = Xc1[:, :2] / Xc1[:, 2:]
    assume(np.all(np.abs(y0) < 2.0) and np.all(np.abs(y1) < 2.0))
    return R, t, X, y0, y1


@prop(150)
@given(two_view_scenes())
def test_essential_satisfies_the_epipolar_constraint(scene):
    R, t, _, y0, y1 = scene
    E = essential_from_pose(R, t)
    h0 = np.column_stack([y0, np.ones(len(y0))])
    h1 = np.column_stack([y1, np.ones(len(y1))])
    scale = np.linalg.norm(E)
    assert np.allclose(np.einsum("ij,jk,ik->i", h1, E, h0) / scale, 0.0, atol=1e-10)
    assert np.all(sampson_error(E / scale, y0, y1) < 1e-10)


@prop(150)
@given(two_view_scenes(), st.floats(0.01, 100.0), st.booleans())
def test_decompose_essential_contains_the_true_pose_and_cheirality_picks_it(scene, scale, flip):
    """E is defined up to scale and sign: any multiple gives the same four candidates."""
    R, t, X, y0, y1 = scene
    t_unit = t / np.linalg.norm(t)
    E = (-scale if flip else scale) * essential_from_pose(R, t)
    candidates = decompose_essential(E)
    assert len(candidates) == 4
    for Rc, tc in candidates:
        assert np.allclose(Rc.T @ Rc, np.eye(3), atol=1e-9)
        assert np.isclose(np.linalg.det(Rc), 1.0, atol=1e-9)
        assert np.isclose(np.linalg.norm(tc), 1.0)
    errors = [rotation_angle_deg(Rc, R) + angle_between_deg(tc, t_unit) for Rc, tc in candidates]
    assert min(errors) < 1e-5
    true = int(np.argmin(errors))
    assert cheirality_mask(*candidates[true], y0, y1).all()
    for k, (Rc, tc) in enumerate(candidates):
        if k != true:
            assert cheirality_mask(Rc, tc, y0, y1).sum() < len(y0)
    R_best, t_best, mask = pose_from_essential(E, y0, y1)
    assert mask.all()
    assert rotation_angle_deg(R_best, R) < 1e-5 and angle_between_deg(t_best, t_unit) < 1e-5


@prop(40)
@given(two_view_scenes())
def test_refining_the_true_relative_pose_keeps_it(scene):
    R, t, _, y0, y1 = scene
    R_ref, t_ref = refine_relative_pose(R, t, y0, y1)
    assert rotation_angle_deg(R_ref, R) < 1e-5
    assert angle_between_deg(t_ref, t) < 1e-5


# --- triangulation.py ---------------------------------------------------------------------
@prop(100)
@given(two_view_scenes())
def test_two_view_triangulation_of_exact_projections_recovers_the_points(scene):
    R, t, X, y0, y1 = scene
    X_tri = triangulate_two_view(np.eye(3), np.zeros(3), R, t, y0, y1)
    scale = np.linalg.norm(X, axis=1, keepdims=True)
    assert np.allclose(X_tri / scale, X / scale, atol=1e-7)


def look_at(C: np.ndarray) -> np.ndarray:
    """The rotation of a camera at C looking at the origin, its y axis towards world +y."""
    z = -C / np.linalg.norm(C)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


@st.composite
def multi_view_scenes(draw):
    """2 to 6 cameras on an arc around a cloud of points, 5 to 40 degrees apart, each
    looking at the cloud (give or take 5 degrees); every point seen by 2 or more of them."""
    num_cams = draw(st.integers(2, 6))
    rng = np.random.default_rng(draw(seeds))
    distance = draw(st.floats(2.0, 50.0))
    spacing = np.radians(draw(st.floats(5.0, 40.0)))
    elevation = np.radians(draw(st.floats(-30.0, 30.0)))
    X = rng.uniform(-0.3, 0.3, (40, 3)) * distance
    R, t = [], []
    for k in range(num_cams):
        azimuth = k * spacing
        C = distance * np.array([np.sin(azimuth) * np.cos(elevation), np.sin(elevation),
                                 -np.cos(azimuth) * np.cos(elevation)])
        Rc = draw(rotations(max_angle=np.radians(5))) @ look_at(C)
        R.append(Rc)
        t.append(-Rc @ C)
    R, t = np.array(R), np.array(t)
    obs_point, obs_img = [], []
    for p in range(len(X)):
        views = rng.choice(num_cams, size=rng.integers(2, num_cams + 1), replace=False)
        obs_point += [p] * len(views)
        obs_img += list(views)
    obs_point, obs_img = np.array(obs_point), np.array(obs_img)
    Xc = np.einsum("mij,mj->mi", R[obs_img], X[obs_point]) + t[obs_img]
    y = Xc[:, :2] / Xc[:, 2:]
    centers = -np.einsum("mji,mj->mi", R, t)
    assert np.allclose(centers[0], -R[0].T @ t[0])
    assume(np.all(Xc[:, 2] > 0.2 * distance))
    # a baseline for every point: rays at least a degree apart
    assume(np.all(max_triangulation_angle(X, obs_point, centers[obs_img]) > 1.0))
    return X, R, t, centers, obs_point, obs_img, y


@prop(100)
@given(multi_view_scenes())
def test_dlt_of_exact_projections_recovers_the_points(scene):
    X, R, t, _, obs_point, obs_img, y = scene
    X_tri = triangulate_dlt(obs_point, R[obs_img], t[obs_img], y, len(X))
    scale = np.linalg.norm(t, axis=1).max()
    assert np.allclose(X_tri / scale, X / scale, atol=1e-7)
    # refinement starts at the answer: it stays there
    X_ref = refine_points(X_tri, obs_point, R[obs_img], t[obs_img], y)
    assert np.allclose(X_ref / scale, X / scale, atol=1e-9)


@prop(60)
@given(multi_view_scenes(), seeds)
def test_refinement_converges_back_from_a_perturbed_start(scene, seed):
    X, R, t, _, obs_point, obs_img, y = scene
    scale = np.linalg.norm(t, axis=1).max()
    rng = np.random.default_rng(seed)
    start = X + rng.normal(0.0, 0.002 * scale, X.shape)
    X_ref = refine_points(start, obs_point, R[obs_img], t[obs_img], y, iterations=10)
    assert np.allclose(X_ref / scale, X / scale, atol=1e-8)


@prop(60)
@given(multi_view_scenes())
def test_max_triangulation_angle_is_the_largest_pairwise_ray_angle(scene):
    X, _, _, centers, obs_point, obs_img, _ = scene
    angles = max_triangulation_angle(X, obs_point, centers[obs_img])
    for p in range(0, len(X), 7):
        rays = centers[obs_img[obs_point == p]] - X[p]
        expected = max(angle_between_deg(a, b) for k, a in enumerate(rays) for b in rays[k + 1:])
        assert np.isclose(angles[p], expected, atol=1e-6)


@prop(100)
@given(st.lists(st.integers(0, 6), max_size=30))
def test_pairs_within_groups_are_all_pairs_of_equal_values(values):
    groups = np.sort(np.array(values, np.int64))
    first, second = pairs_within_groups(groups)
    expected = {(i, j) for i in range(len(groups)) for j in range(i + 1, len(groups))
                if groups[i] == groups[j]}
    assert set(zip(first.tolist(), second.tolist())) == expected
    assert len(first) == len(expected)


# --- similarity.py ------------------------------------------------------------------------
@st.composite
def similarities(draw):
    s = draw(st.floats(0.01, 100.0))
    R = draw(rotations())
    t = np.array([draw(st.floats(-100.0, 100.0)) for _ in range(3)])
    return s, R, t


@prop(150)
@given(similarities(), seeds, st.integers(3, 50))
def test_align_similarity_recovers_a_random_similarity(sim, seed, n):
    s, R, t = sim
    src = np.random.default_rng(seed).normal(0.0, 1.0, (n, 3))
    # well spread: not (nearly) collinear, or the rotation about the line is free
    assume(np.linalg.svd(src - src.mean(0), compute_uv=False)[1] > 0.05 * np.sqrt(n))
    dst = s * src @ R.T + t
    s_est, R_est, t_est = align_similarity(src, dst)
    assert np.isclose(s_est, s, rtol=1e-9)
    assert rotation_angle_deg(R_est, R) < 1e-6
    assert np.allclose(t_est, t, atol=1e-8 * max(1.0, s) * 100)
    assert np.isclose(np.linalg.det(R_est), 1.0)


@prop(40)
@given(similarities(), seeds)
def test_robust_align_ignores_a_minority_of_outliers(sim, seed):
    s, R, t = sim
    rng = np.random.default_rng(seed)
    src = rng.normal(0.0, 1.0, (12, 3))  # 220 triplets: all are tried
    dst = s * src @ R.T + t
    outliers = rng.choice(12, 4, replace=False)
    dst[outliers] += rng.normal(0.0, 2.0 * s, (4, 3)) + 3.0 * s
    s_est, R_est, t_est, inliers = robust_align(src, dst)
    assert np.isclose(s_est, s, rtol=1e-6)
    assert rotation_angle_deg(R_est, R) < 1e-4
    assert not inliers[outliers].any() and inliers.sum() == 8
