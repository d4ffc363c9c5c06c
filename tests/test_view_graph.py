"""Rotation averaging and the view graph filter: wrong two-view geometries found by the loops
of the view graph, on synthetic graphs with known rotations (noise and outliers included)."""

import numpy as np
import pytest

from sfm_cli.geometry.rotation import angle_axis_to_rotmat, rotation_angle_deg
from sfm_cli.geometry.rotation_averaging import (
    average_rotations,
    maximum_spanning_tree,
    rotation_residuals_deg,
)
from sfm_cli.geometry.two_view import essential_from_pose, fundamental_8point, pose_from_essential
from sfm_cli.scene.view_graph import find_inconsistent_pairs


def random_rotations(rng, n: int, spread: float = np.pi) -> np.ndarray:
    return angle_axis_to_rotmat(rng.uniform(-spread, spread, (n, 3)) / np.sqrt(3))


def noisy(R: np.ndarray, rng, noise_deg: float) -> np.ndarray:
    return angle_axis_to_rotmat(rng.normal(0, np.radians(noise_deg), (len(R), 3))) @ R


def view_graph(rng, n: int = 30, outlier_fraction: float = 0.3, noise_deg: float = 0.5):
    """A ring of n views, each linked to its 4 next ones (so loops close everywhere), with a
    fraction of the edges given a random (wrong) relative rotation."""
    R = random_rotations(rng, n)
    edges = np.array([(i, (i + d) % n) for i in range(n) for d in (1, 2, 3, 4)])
    edges = np.sort(edges, axis=1)
    R_rel = noisy(R[edges[:, 1]] @ np.swapaxes(R[edges[:, 0]], 1, 2), rng, noise_deg)
    # Wrong pairs are the weak ones, never a ring's consecutive link (as in a real ring,
    # whose neighbours share the most matches).
    weak = np.flatnonzero(np.abs(edges[:, 1] - edges[:, 0]) % (n - 2) > 1)
    wrong = rng.choice(weak, int(outlier_fraction * len(edges)), replace=False)
    R_rel[wrong] = random_rotations(rng, len(wrong))
    weights = np.where(np.abs(edges[:, 1] - edges[:, 0]) % (n - 2) == 1, 500.0, 60.0)
    weights[wrong] = rng.uniform(15, 120, len(wrong))
    is_wrong = np.zeros(len(edges), bool)
    is_wrong[wrong] = True
    return R, edges, R_rel, weights, is_wrong


def relative_errors_deg(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Over every two views, the error of their relative rotation (free of the gauge)."""
    a, b = np.triu_indices(len(R_true), 1)
    return rotation_angle_deg(R_est[b] @ np.swapaxes(R_est[a], 1, 2),
                              R_true[b] @ np.swapaxes(R_true[a], 1, 2))


def test_graphs_averaged_together_equal_each_averaged_alone():
    """Several graphs of the same edges and weights (the view graph's focal scales) at once:
    each as alone, including the ones that converge at another iteration."""
    rng = np.random.default_rng(5)
    _, edges, R_rel, weights, _ = view_graph(rng, n=12)
    stacked = np.stack([R_rel, noisy(R_rel, rng, 3.0), noisy(R_rel, rng, 0.01)])
    together, reached = average_rotations(12, edges, stacked, weights)
    assert together.shape == (3, 12, 3, 3) and reached.all()
    for graph, R_together in zip(stacked, together):
        np.testing.assert_allclose(R_together, average_rotations(12, edges, graph, weights)[0],
                                   atol=1e-12)


def test_maximum_spanning_tree_takes_the_heaviest_edges_and_spans_each_component():
    edges = np.array([(0, 1), (1, 2), (0, 2), (3, 4)])
    in_tree = maximum_spanning_tree(5, edges, np.array([5.0, 1.0, 3.0, 2.0]))
    assert in_tree.tolist() == [True, False, True, True]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_averaging_recovers_the_rotations_despite_thirty_percent_wrong_pairs(seed):
    rng = np.random.default_rng(seed)
    R, edges, R_rel, weights, is_wrong = view_graph(rng)
    R_est, reached = average_rotations(len(R), edges, R_rel, weights)
    assert reached.all()
    # As good as the average of the true pairs alone (the noise drifts along the ring).
    R_clean, _ = average_rotations(len(R), edges[~is_wrong], R_rel[~is_wrong],
                                   weights[~is_wrong])
    assert np.median(relative_errors_deg(R_est, R)) <= \
        1.2 * np.median(relative_errors_deg(R_clean, R)) + 0.05
    residual = rotation_residuals_deg(R_est, edges, R_rel)
    assert residual[~is_wrong].max() < 3.0
    assert residual[is_wrong].min() > 5.0


def test_each_component_keeps_its_own_gauge_and_a_lone_view_is_not_reached():
    rng = np.random.default_rng(3)
    R = random_rotations(rng, 7)
    edges = np.array([(0, 1), (1, 2), (0, 2), (3, 4), (4, 5), (3, 5)])
    R_rel = R[edges[:, 1]] @ np.swapaxes(R[edges[:, 0]], 1, 2)
    R_est, reached = average_rotations(7, edges, R_rel, np.ones(6))
    assert reached.tolist() == [True] * 6 + [False]
    np.testing.assert_allclose(R_est[[0, 3, 6]], np.tile(np.eye(3), (3, 1, 1)), atol=1e-12)
    assert rotation_residuals_deg(R_est, edges, R_rel).max() < 1e-6


def pair_points(rng, R_rel: np.ndarray, t_rel: np.ndarray, true_over_prior: float,
                n: int = 80):
    """Normalised coordinates of points in front of both cameras of a pair, under a focal
    prior ``1 / true_over_prior`` times the truth (prior-normalised = true-normalised *
    true_over_prior)."""
    X = np.c_[rng.uniform(-4, 4, (4 * n, 2)), rng.uniform(6, 12, 4 * n)]
    X1 = X @ R_rel.T + t_rel
    front = np.flatnonzero(X1[:, 2] > 1.0)[:n]
    y0, y1 = X[front, :2] / X[front, 2:], X1[front, :2] / X1[front, 2:]
    return y0 * true_over_prior, y1 * true_over_prior


@pytest.mark.parametrize("true_over_prior", [1.0, 0.75, 1.35])
def test_filter_finds_the_prior_focal_scale_and_drops_the_wrong_pairs(true_over_prior):
    """Priors 25 % too long or 35 % too short bend every relative rotation; the filter finds
    the scale under which the loops close and then tells the wrong pairs from the true."""
    rng = np.random.default_rng(4)
    n = 16
    angles = np.radians(np.arange(n) * 360.0 / n)
    centers = np.c_[3 * np.cos(angles), np.zeros(n), 3 * np.sin(angles)]
    # Cameras on a ring looking outward, as in a courtyard.
    R = np.array([angle_axis_to_rotmat(np.array([0.0, -a - np.pi / 2, 0.0])) for a in angles])
    edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n)
                      if min(j - i, n - j + i) <= 3])
    wrong = rng.choice(len(edges), 8, replace=False)
    wrong = wrong[np.abs(edges[wrong, 1] - edges[wrong, 0]) != 1]
    R_rel, points = [], []
    for k, (i, j) in enumerate(edges):
        Rij = R[j] @ R[i].T
        tij = R[j] @ (centers[i] - centers[j])
        if k in wrong:  # a look-alike wall: a plausible pose, but not this pair's
            axis = rng.normal(size=3)
            angle = np.radians(rng.uniform(30, 120))
            Rij = angle_axis_to_rotmat(angle * axis / np.linalg.norm(axis)) @ Rij
        y0, y1 = pair_points(rng, Rij, tij, true_over_prior)
        R_rel.append(Rij if true_over_prior == 1.0 else np.full((3, 3), np.nan))
        points.append((y0, y1))
    R_rel = np.array(R_rel)
    if true_over_prior != 1.0:
        # What the match stage would store: the pose under the prior.
        R_rel = np.array([pose_from_essential(fundamental_8point(*p), *p)[0] for p in points])
    prior_camera = np.full(n, 1 if true_over_prior != 1.0 else -1)
    focals = np.full(len(edges), 500.0)  # px: the epipolar threshold's scale
    verdict = find_inconsistent_pairs(edges, R_rel, np.full(len(edges), 100.0), points, focals,
                                      prior_camera, n, max_rotation_error=5.0)
    is_wrong = np.isin(np.arange(len(edges)), wrong)
    assert not verdict.kept[is_wrong].any()
    assert verdict.kept[~is_wrong].all()
    assert verdict.focal_scale == pytest.approx(true_over_prior, rel=0.03)
    if true_over_prior != 1.0:
        # Two cameras of unknown focal length: one scale would not fit both, so their pairs
        # are not judged; those of the known cameras still are.
        prior_camera[: n // 2] = 2
        prior_camera[-2:] = -1
        verdict = find_inconsistent_pairs(edges, R_rel, np.full(len(edges), 100.0), points, focals,
                                          prior_camera, n, max_rotation_error=5.0)
        unjudged = (prior_camera[edges] >= 0).any(axis=1)
        assert verdict.kept[unjudged].all() and np.isnan(verdict.residual_deg[unjudged]).all()
        assert verdict.focal_scale == 1.0


def test_fundamental_of_exact_correspondences_is_the_essential_matrix():
    rng = np.random.default_rng(5)
    R = angle_axis_to_rotmat(np.array([0.05, 0.2, -0.03]))
    t = np.array([1.0, 0.1, 0.2]) / np.linalg.norm([1.0, 0.1, 0.2])
    y0, y1 = pair_points(rng, R, t, 1.0)
    F = fundamental_8point(y0, y1)
    E = essential_from_pose(R, t)
    F, E = F / np.linalg.norm(F), E / np.linalg.norm(E)
    assert min(np.abs(F - E).max(), np.abs(F + E).max()) < 1e-6


def test_a_true_pair_with_a_poor_pose_of_its_own_is_kept():
    """A pair whose stored rotation is 20 deg off (a plane's other pose) but whose matches are
    right fits the averaged rotation and stays; the same pair with look-alike matches (points
    of another pose) goes."""
    rng = np.random.default_rng(6)
    n = 12
    R = random_rotations(rng, n, spread=0.4)
    centers = rng.normal(0, 1, (n, 3))
    edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n) if j - i <= 3])
    R_rel, points = [], []
    for i, j in edges:
        Rij = R[j] @ R[i].T
        points.append(pair_points(rng, Rij, R[j] @ (centers[i] - centers[j]), 1.0))
        R_rel.append(Rij)
    R_rel = np.array(R_rel)
    poor, lookalike = 4, 9
    R_rel[poor] = angle_axis_to_rotmat(np.radians([0.0, 20.0, 0.0])) @ R_rel[poor]
    off = angle_axis_to_rotmat(np.radians([0.0, 20.0, 0.0])) @ R_rel[lookalike]
    R_rel[lookalike] = off
    points[lookalike] = pair_points(rng, off, np.array([1.0, 0.0, 0.0]), 1.0)
    verdict = find_inconsistent_pairs(edges, R_rel, np.full(len(edges), 100.0), points,
                                      np.full(len(edges), 500.0), np.full(n, -1), n, 5.0)
    assert verdict.residual_deg[poor] > 15 and verdict.residual_deg[lookalike] > 15
    assert verdict.kept[poor] and not verdict.kept[lookalike]
    assert verdict.kept.sum() == len(edges) - 1
