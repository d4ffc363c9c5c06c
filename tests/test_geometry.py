"""Two-view, triangulation, absolute pose and tracks on synthetic scenes with known answers."""

import numpy as np
import pytest

from sfm_cli.geometry.absolute_pose import (
    estimate_pose_and_focal_ransac,
    estimate_pose_ransac,
    refine_pose,
)
from sfm_cli.geometry.rotation import (
    angle_axis_to_rotmat,
    quaternion_to_rotmat,
    rotation_angle_deg,
    rotmat_to_quaternion,
)
from sfm_cli.geometry.triangulation import (
    max_triangulation_angle,
    pairs_within_groups,
    refine_points,
    triangulate_dlt,
    triangulate_two_view,
)
from sfm_cli.geometry.two_view import (
    decompose_essential,
    essential_from_pose,
    estimate_essential,
    evenly_spaced,
    fractions_fitting_rotations,
    pose_from_essential,
    refine_relative_pose,
    rotations_from_essentials,
)
from sfm_cli.scene.tracks import build_tracks, connected_components

FOCAL = 800.0


def project(R, t, X):
    Xc = X @ R.T + t
    return Xc[:, :2] / Xc[:, 2:]


def scene(rng, n=300):
    X = rng.uniform([-2, -2, 4], [2, 2, 8], size=(n, 3))
    R = angle_axis_to_rotmat(np.array([0.05, -0.3, 0.02]))
    C = np.array([1.5, 0.1, 0.3])  # camera 1's centre: a sideways baseline
    return X, R, -R @ C


def test_decompose_essential_contains_true_pose():
    rng = np.random.default_rng(1)
    _, R, t = scene(rng)
    candidates = decompose_essential(essential_from_pose(R, t))
    t_unit = t / np.linalg.norm(t)
    errors = [rotation_angle_deg(Rc, R) + np.degrees(np.arccos(np.clip(tc @ t_unit, -1, 1)))
              for Rc, tc in candidates]
    assert min(errors) < 1e-6
    # The four candidates are distinct: the cheirality test has something to decide.
    assert sorted(errors)[1] > 1.0


def test_cheirality_picks_the_true_pose_with_noise_and_outliers():
    rng = np.random.default_rng(2)
    X, R, t = scene(rng)
    y0 = project(np.eye(3), np.zeros(3), X) + rng.normal(0, 0.5 / FOCAL, (len(X), 2))
    y1 = project(R, t, X) + rng.normal(0, 0.5 / FOCAL, (len(X), 2))
    outliers = rng.random(len(X)) < 0.3
    y1[outliers] = rng.uniform(-0.4, 0.4, (outliers.sum(), 2))
    E, inliers = estimate_essential(y0, y1, threshold=2.0 / FOCAL, seed=0)
    assert E is not None
    # RANSAC separates the planted outliers.
    assert (inliers & outliers).sum() <= 3
    assert (inliers & ~outliers).sum() > 0.9 * (~outliers).sum()
    R_est, t_est, in_front = pose_from_essential(E, y0[inliers], y1[inliers])
    # The cheirality test picks the right one of the four poses ...
    assert rotation_angle_deg(R_est, R) < 2.0
    assert np.degrees(np.arccos(t_est @ t / np.linalg.norm(t))) < 5.0
    # ... and refinement on the Sampson error keeps it at the accuracy of the noise (USAC's
    # local optimisation has already brought it there).
    R_ref, t_ref = refine_relative_pose(R_est, t_est, y0[inliers], y1[inliers])
    assert rotation_angle_deg(R_ref, R) < 0.2
    assert rotation_angle_deg(R_ref, R) < rotation_angle_deg(R_est, R) + 0.01
    t_est = t_ref
    assert np.degrees(np.arccos(t_est @ t / np.linalg.norm(t))) < 1.0
    assert in_front.mean() > 0.95


def test_evenly_spaced_takes_every_kth_of_each_pair():
    index, pair = evenly_spaced(np.array([5, 0, 12, 3]), 4)
    # steps 1, 1, 3, 1: 0..4 of the first; none of the empty one; 0, 3, 6, 9 of the third
    assert index.tolist() == [0, 1, 2, 3, 4, 5, 8, 11, 14, 17, 18, 19]
    assert pair.tolist() == [0] * 5 + [2] * 4 + [3] * 3


def noisy_pairs(rng, n_pairs: int, n_points: int = 150):
    """Pairs of views of random scenes, each with its own pose, laid end to end."""
    Rs, ts, y0s, y1s = [], [], [], []
    for _ in range(n_pairs):
        X = rng.uniform([-2, -2, 4], [2, 2, 8], size=(n_points, 3))
        R = angle_axis_to_rotmat(rng.normal(0, 0.3, 3))
        t = -R @ rng.uniform([-1.5, -0.3, -0.3], [1.5, 0.3, 0.3])
        Rs.append(R)
        ts.append(t)
        y0s.append(project(np.eye(3), np.zeros(3), X) + rng.normal(0, 0.5 / FOCAL, (n_points, 2)))
        y1s.append(project(R, t, X) + rng.normal(0, 0.5 / FOCAL, (n_points, 2)))
    pair = np.repeat(np.arange(n_pairs), n_points)
    return np.array(Rs), np.array(ts), np.concatenate(y0s), np.concatenate(y1s), pair


def test_rotations_from_essentials_pick_each_pairs_pose_as_the_cheirality_test_does():
    rng = np.random.default_rng(11)
    R, t, y0, y1, pair = noisy_pairs(rng, 6)
    E = np.array([essential_from_pose(R[k], t[k]) for k in range(6)])
    E[1] *= -1.0  # E is defined up to sign: the choice must not depend on it
    R_batch = rotations_from_essentials(E, y0, y1, pair)
    for k in range(6):
        sel = pair == k
        assert rotation_angle_deg(R_batch[k], R[k]) < 1e-6
        np.testing.assert_allclose(R_batch[k], pose_from_essential(E[k], y0[sel], y1[sel])[0],
                                   atol=1e-12)


def test_fractions_fitting_rotations_tell_the_true_rotation_from_a_wrong_one():
    rng = np.random.default_rng(12)
    R, _, y0, y1, pair = noisy_pairs(rng, 4)
    wrong = angle_axis_to_rotmat(np.array([0.0, 0.35, 0.0])) @ R  # 20 deg off
    threshold = np.full(4, 3.0 / FOCAL)  # 0.5 px noise: all fit ...
    threshold[2] = 0.3 / FOCAL  # ... but a part within 0.3 px, each pair its own threshold
    right = fractions_fitting_rotations(R, y0, y1, pair, threshold)
    assert right[[0, 1, 3]].min() > 0.95
    assert 0.2 < right[2] < 0.7
    assert fractions_fitting_rotations(wrong, y0, y1, pair, threshold).max() < 0.3
    # Fewer than 3 correspondences: nothing to fit.
    few = np.r_[np.flatnonzero(pair == 0)[:2], np.flatnonzero(pair == 1)]
    assert fractions_fitting_rotations(R[:2], y0[few], y1[few], pair[few], threshold[:2])[0] == 0.0


def test_essential_is_reproducible_with_a_seed():
    rng = np.random.default_rng(3)
    X, R, t = scene(rng)
    y0 = project(np.eye(3), np.zeros(3), X)
    y1 = project(R, t, X) + rng.normal(0, 1.0 / FOCAL, (len(X), 2))
    E1, m1 = estimate_essential(y0, y1, 2.0 / FOCAL, seed=5)
    E2, m2 = estimate_essential(y0, y1, 2.0 / FOCAL, seed=5)
    np.testing.assert_array_equal(E1, E2)
    np.testing.assert_array_equal(m1, m2)


def test_two_view_triangulation_recovers_points():
    rng = np.random.default_rng(4)
    X, R, t = scene(rng)
    Xt = triangulate_two_view(np.eye(3), np.zeros(3), R, t,
                              project(np.eye(3), np.zeros(3), X), project(R, t, X))
    np.testing.assert_allclose(Xt, X, atol=1e-8)


def test_multiview_triangulation_with_noise_is_refined_towards_least_error():
    rng = np.random.default_rng(5)
    X = rng.uniform([-2, -2, 5], [2, 2, 9], size=(200, 3))
    n_views = 5
    Rs = angle_axis_to_rotmat(np.column_stack([np.zeros(n_views),
                                               np.linspace(-0.3, 0.3, n_views),
                                               np.zeros(n_views)]))
    Cs = np.column_stack([np.linspace(-2, 2, n_views), np.zeros(n_views), np.zeros(n_views)])
    ts = -np.einsum("nij,nj->ni", Rs, Cs)
    # Tracks of varying length: point p is seen by views 0..k_p (k_p >= 1).
    lengths = rng.integers(2, n_views + 1, size=len(X))
    obs_point = np.repeat(np.arange(len(X)), lengths)
    obs_view = np.concatenate([np.arange(k) for k in lengths])
    sigma = 0.5 / FOCAL
    y = np.einsum("mij,mj->mi", Rs[obs_view], X[obs_point]) + ts[obs_view]
    y = y[:, :2] / y[:, 2:] + rng.normal(0, sigma, (len(obs_point), 2))

    X_dlt = triangulate_dlt(obs_point, Rs[obs_view], ts[obs_view], y, len(X))
    X_ref = refine_points(X_dlt, obs_point, Rs[obs_view], ts[obs_view], y)

    def rms(Xe):
        r = np.einsum("mij,mj->mi", Rs[obs_view], Xe[obs_point]) + ts[obs_view]
        return np.sqrt(np.mean((r[:, :2] / r[:, 2:] - y) ** 2))

    assert rms(X_ref) <= rms(X_dlt) + 1e-12
    assert rms(X_ref) < 1.2 * sigma
    assert np.median(np.linalg.norm(X_ref - X, axis=1)) < 0.02


def test_triangulation_angle_of_known_geometry():
    # A point at distance 1 in front of two centres 2*tan(30 deg) apart: 60 degrees.
    X = np.array([[0.0, 0.0, 1.0]])
    half = np.tan(np.radians(30))
    centers = np.array([[-half, 0, 0], [half, 0, 0], [0, 0, 0]])
    angle = max_triangulation_angle(X, np.array([0, 0, 0]), centers)
    np.testing.assert_allclose(angle, [60.0], atol=1e-9)


def test_pairs_within_groups_enumerates_all_pairs():
    groups = np.array([0, 0, 0, 3, 5, 5])
    first, second = pairs_within_groups(groups)
    pairs = set(zip(first.tolist(), second.tolist()))
    assert pairs == {(0, 1), (0, 2), (1, 2), (4, 5)}


def test_pnp_recovers_pose_with_noise_and_outliers():
    rng = np.random.default_rng(6)
    X = rng.uniform([-3, -3, 6], [3, 3, 12], size=(400, 3))
    R = angle_axis_to_rotmat(np.array([0.1, 0.4, -0.05]))
    t = np.array([0.5, -0.2, 1.0])
    y = project(R, t, X) + rng.normal(0, 0.7 / FOCAL, (len(X), 2))
    outliers = rng.random(len(X)) < 0.4
    y[outliers] = rng.uniform(-0.5, 0.5, (outliers.sum(), 2))
    result = estimate_pose_ransac(X, y, threshold=4.0 / FOCAL, seed=0)
    assert result is not None
    R_est, t_est, inliers = result
    assert (inliers & outliers).sum() <= 5
    R_ref, t_ref = refine_pose(R_est, t_est, X[inliers], y[inliers], huber=1.0 / FOCAL)
    assert rotation_angle_deg(R_ref, R) < 0.05
    C, C_ref = -R.T @ t, -R_ref.T @ t_ref
    assert np.linalg.norm(C_ref - C) < 0.02
    assert rotation_angle_deg(R_ref, R) <= rotation_angle_deg(R_est, R) + 0.01


@pytest.mark.parametrize("seed", range(8))
def test_pnp_finds_the_true_inliers_at_a_large_focal_and_many_outliers(seed):
    """At a focal of 2760 px the threshold of 8 px is 3e-3 in normalised units, where a
    scoring that assumes pixels (MAGSAC) loses the true pose; every true inlier is found."""
    rng = np.random.default_rng(100 + seed)
    focal = 2760.0
    n = int(rng.integers(60, 1500))
    X = rng.uniform([-3, -3, 5], [3, 3, 15], size=(n, 3))
    R = angle_axis_to_rotmat(rng.normal(0, 0.2, 3))
    t = rng.normal(size=3)
    y = project(R, t, X) + rng.normal(0, 1.0 / focal, (n, 2))
    outliers = rng.random(n) < rng.uniform(0.2, 0.85)
    y[outliers] = rng.uniform(-0.5, 0.5, (outliers.sum(), 2))
    result = estimate_pose_ransac(X, y, threshold=8.0 / focal, seed=seed)
    assert result is not None
    found = result[2]
    assert (found & ~outliers).sum() >= 0.98 * (~outliers).sum()
    assert rotation_angle_deg(result[0], R) < 0.5


@pytest.mark.parametrize("true_scale", [0.4, 1.0, 2.5])
def test_pnp_finds_the_focal_of_a_wrong_prior(true_scale):
    """Normalised by a prior focal of 800 px when the true one is 0.4, 1 or 2.5 times it
    (40 % outliers): the scale is found within a sixteenth of an octave (the prior itself
    when it is right) and the pose, for points normalised by the found focal, is the true
    one."""
    rng = np.random.default_rng(7)
    prior = 800.0
    n = 400
    X = rng.uniform([-3, -3, 5], [3, 3, 15], size=(n, 3))
    R = angle_axis_to_rotmat(rng.normal(0, 0.2, 3))
    t = rng.normal(size=3)
    y = (project(R, t, X) + rng.normal(0, 1.0 / (true_scale * prior), (n, 2))) * true_scale
    outliers = rng.random(n) < 0.4
    y[outliers] = rng.uniform(-0.5, 0.5, (outliers.sum(), 2)) * true_scale
    R_found, _, inliers, scale = estimate_pose_and_focal_ransac(X, y, 8.0 / prior, seed=0)
    if true_scale == 1.0:
        assert scale == 1.0
    assert abs(np.log2(scale / true_scale)) <= 1 / 16
    # A focal 4 % off moves the edge of the image by tens of pixels: most inliers, not all.
    assert (inliers & ~outliers).sum() >= 0.9 * (~outliers).sum()
    assert rotation_angle_deg(R_found, R) < 1.0


def test_pnp_gives_up_on_too_few_points():
    X = np.random.default_rng(0).normal(size=(4, 3)) + [0, 0, 5]
    assert estimate_pose_ransac(X, X[:, :2] / X[:, 2:], 0.01, seed=0) is None


def test_tracks_join_chains_and_split_conflicts():
    # Image 0 kp 0 <-> image 1 kp 0 <-> image 2 kp 0: one track of three.
    # Image 0 kp 1 <-> image 1 kp 1 and image 1 kp 2 <-> image 2 kp 1 <-> image 0 kp 2,
    # plus a wrong match image 1 kp 1 <-> image 2 kp 1 that merges them into one component
    # holding two keypoints of images 0 and 1: only one per image may stay.
    pairs = np.array([[0, 1], [1, 2], [0, 2]])
    matches = [np.array([[0, 0], [1, 1]]), np.array([[0, 0], [2, 1], [1, 1]]),
               np.array([[2, 1]])]
    tracks = build_tracks(np.array([3, 3, 2]), pairs, matches)
    lengths = tracks.lengths()
    assert sorted(lengths.tolist()) == [3, 3]
    for k in range(tracks.num_tracks):
        images = tracks.elem_image[tracks.elems_of(k)]
        assert len(set(images.tolist())) == len(images)
    first = tracks.elems_of(int(tracks.elem_track[(tracks.elem_image == 0)
                                                  & (tracks.elem_kp == 0)][0]))
    assert set(zip(tracks.elem_image[first].tolist(), tracks.elem_kp[first].tolist())) == \
        {(0, 0), (1, 0), (2, 0)}


@pytest.mark.parametrize("seed", [0, 1])
def test_tracks_are_sorted_by_track(seed):
    rng = np.random.default_rng(seed)
    pairs = np.array([[0, 1], [1, 2], [0, 2]])
    matches = [np.unique(rng.integers(0, 50, (40, 2)), axis=0) for _ in pairs]
    tracks = build_tracks(np.array([50, 50, 50]), pairs, matches)
    assert np.all(np.diff(tracks.elem_track) >= 0)
    assert tracks.track_start[-1] == len(tracks.elem_track)
    assert np.all(tracks.lengths() >= 2)


def _components_by_search(num_nodes, a, b):
    """The smallest node of each node's component, by breadth-first search."""
    neighbours = [[] for _ in range(num_nodes)]
    for u, v in zip(a.tolist(), b.tolist()):
        neighbours[u].append(v)
        neighbours[v].append(u)
    labels = [-1] * num_nodes
    for start in range(num_nodes):
        if labels[start] < 0:
            labels[start], queue = start, [start]
            while queue:
                for v in neighbours[queue.pop()]:
                    if labels[v] < 0:
                        labels[v] = start
                        queue.append(v)
    return np.array(labels, np.int64)


@pytest.mark.parametrize("num_nodes, num_edges", [(1, 0), (30, 10), (2000, 1500), (500, 3000)])
def test_connected_components_match_a_search(num_nodes, num_edges):
    rng = np.random.default_rng(num_edges)
    a, b = rng.integers(0, num_nodes, (2, num_edges))
    assert np.array_equal(connected_components(num_nodes, a, b),
                          _components_by_search(num_nodes, a, b))


def test_connected_components_of_a_long_chain_in_any_order():
    # A path through 5000 nodes in random order: the hooks make chains that path halving
    # must collapse to one root.
    order = np.random.default_rng(3).permutation(5000)
    labels = connected_components(5001, order[:-1], order[1:])
    assert np.all(labels[:5000] == 0) and labels[5000] == 5000


def test_no_matches_make_no_tracks():
    tracks = build_tracks(np.array([0, 5, 3]), np.zeros((0, 2), np.int64), [])
    assert tracks.num_tracks == 0 and len(tracks.elem_track) == 0


def test_quaternion_helpers() -> None:
    rng = np.random.default_rng(1)
    q = rng.normal(size=(200, 4))
    q[:3] = [[0, 1, 0, 0], [0, 0, 0, 1], [1e-9, 0.6, 0.8, 0]]  # 180 degrees and next to it
    R = quaternion_to_rotmat(q)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)
    back = rotmat_to_quaternion(R)
    unit = q / np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_allclose(back, unit * np.sign(unit[:, :1] + (unit[:, :1] == 0)), atol=1e-12)
    assert (back[:, 0] >= 0).all()
    # A rotation about z by 90 degrees, checked against the closed form.
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(rotmat_to_quaternion(Rz), [np.sqrt(0.5), 0, 0, np.sqrt(0.5)],
                               atol=1e-15)
