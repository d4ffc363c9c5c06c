"""The scale benchmark's scene (scripts/make_street_views.py): neighbouring views share content
that the ground truth explains, views across the street's ring share none, and rendering is
reproducible. Small images (320x240) of a 40-view street keep it fast."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import load_script

VIEWS, FAR = 40, 20  # view 20 is across the ring from view 0


def _module():
    return load_script("make_street_views")


@pytest.fixture(scope="module")
def street():
    """The module, the scene and views 0, 1 and FAR rendered (image, inverse depth)."""
    module = _module()
    scene = module.make_street(VIEWS, 320, 240)
    return module, scene, {i: module.render_view(scene, i) for i in (0, 1, FAR)}


def _relative(scene, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    (Ri, ti), (Rj, tj) = scene.poses[i], scene.poses[j]
    R = Rj @ Ri.T
    return R, tj - R @ ti


def _consistent_matches(scene, views, i: int, j: int) -> tuple[int, int]:
    """SIFT matches (ratio test) between views i and j, and how many lie within 1 px of the
    epipolar lines that the ground-truth poses give."""
    sift = cv2.SIFT_create()
    kp, desc = {}, {}
    for k in (i, j):
        grey = cv2.cvtColor(views[k][0], cv2.COLOR_BGR2GRAY)
        points, desc[k] = sift.detectAndCompute(grey, None)
        # OpenCV's pixel centres are integers; the scene's K is in COLMAP's (+0.5)
        kp[k] = np.array([p.pt for p in points]) + 0.5
    pairs = cv2.BFMatcher().knnMatch(desc[i], desc[j], k=2)
    good = [m for m, n in pairs if m.distance < 0.8 * n.distance]
    if not good:
        return 0, 0
    x1 = np.c_[kp[i][[m.queryIdx for m in good]], np.ones(len(good))]
    x2 = np.c_[kp[j][[m.trainIdx for m in good]], np.ones(len(good))]
    R, t = _relative(scene, i, j)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Kinv = np.linalg.inv(scene.K)
    F = Kinv.T @ tx @ R @ Kinv
    lines = x1 @ F.T  # epipolar lines in j
    dist = np.abs(np.sum(lines * x2, axis=1)) / np.hypot(lines[:, 0], lines[:, 1])
    return len(good), int(np.sum(dist < 1.0))


def test_neighbours_match_as_the_ground_truth_says_and_far_views_do_not(street):
    module, scene, views = street
    matches, consistent = _consistent_matches(scene, views, 0, 1)
    assert consistent >= 60 and consistent >= 0.8 * matches, (matches, consistent)
    _, far = _consistent_matches(scene, views, 0, FAR)
    assert far < 10, far


def test_known_points_project_onto_the_same_texture(street):
    """Points of view 0 (its pixels back-projected by the rendered depth) seen by view 1 where
    the ground truth projects them: the patches there correlate."""
    module, scene, views = street
    points = module.sample_points(scene, 0, views[0][1])
    points = points[np.isfinite(points).all(axis=1)]
    assert len(points) > 0.8 * np.prod(module.SAMPLE_GRID)  # mostly not sky
    grey = {k: cv2.cvtColor(views[k][0], cv2.COLOR_BGR2GRAY).astype(np.float64) for k in (0, 1)}
    scores = []
    for X in points:
        pix = []
        for k in (0, 1):
            R, t = scene.poses[k]
            x = scene.K @ (R @ X + t)
            pix.append(x[:2] / x[2] - 0.5)  # OpenCV pixel of COLMAP's coordinates
        u1, v1 = np.round(pix[1]).astype(int)
        if not (6 <= u1 < scene.width - 6 and 6 <= v1 < scene.height - 6):
            continue
        inv = views[1][1][v1, u1]
        R, t = scene.poses[1]
        if abs(1 / (R @ X + t)[2] - inv) > 0.05 * inv:  # occluded in view 1
            continue
        u0, v0 = np.round(pix[0]).astype(int)
        a = grey[0][v0 - 5:v0 + 6, u0 - 5:u0 + 6].ravel()
        b = grey[1][v1 - 5:v1 + 6, u1 - 5:u1 + 6].ravel()
        if a.shape == b.shape == (121,) and a.std() > 5 and b.std() > 5:
            scores.append(np.corrcoef(a, b)[0, 1])
    assert len(scores) >= 40, len(scores)
    assert np.median(scores) > 0.8, np.median(scores)


def test_overlaps_hold_the_neighbours_only(street):
    module, scene, views = street
    sub = module.Street([], [scene.poses[i] for i in (0, 1, FAR)], scene.K, scene.width,
                        scene.height, scene.seed, scene.radius)
    points = np.array([module.sample_points(scene, i, views[i][1]) for i in (0, 1, FAR)])
    depths = np.array([views[i][1] for i in (0, 1, FAR)])
    shared = module.overlaps(sub, points, depths)
    assert set(shared) == {(0, 1)} and shared[(0, 1)] > 0.3, shared


def test_rendering_is_reproducible(street):
    module, scene, views = street
    again = module.make_street(VIEWS, 320, 240)
    assert all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
               for a, b in zip(scene.poses, again.poses))
    image, inv_depth = module.render_view(again, FAR)
    assert np.array_equal(image, views[FAR][0]) and np.array_equal(inv_depth, views[FAR][1])
