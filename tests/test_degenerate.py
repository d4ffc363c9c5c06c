"""Degenerate two-view geometry on synthetic scenes with known answers.

Every scene is built here with numpy: random 3D points, a known K, world-to-camera poses
(``x_cam = R X + t``) and pixels in COLMAP's convention (the principal point of a W x H image
is (W/2, H/2)), with Gaussian keypoint noise. The code under test is the real one: the match
stage's verification (:func:`sfm_cli.features.verification.verify_pair`), and the mapper
(``find_initial_pairs``, ``register_initial_pair`` and, for the multi-view cases, the stage
functions bootstrap -> triangulate -> register -> bundle-adjust) on a workspace written with
the project's own writers (features.h5 and matches.h5, the matches being the verdicts of
``verify_pair``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
from conftest import copy_workspace

from sfm_cli.errors import SfmError
from sfm_cli.features.verification import VerifyOptions, verify_pair
from sfm_cli.geometry.rotation import angle_axis_to_rotmat, rotation_angle_deg
from sfm_cli.io.colmap_model import read_model
from sfm_cli.io.features import ImageFeatures, write_features
from sfm_cli.io.files import atomic_path
from sfm_cli.io.matches import PairMatches, write_matches
from sfm_cli.options import Options
from sfm_cli.scene.camera_prior import CameraPrior
from sfm_cli.scene.correspondence_graph import GraphCache, load_correspondence_graph
from sfm_cli.sfm import incremental_mapper, incremental_pipeline
from sfm_cli.sfm.incremental_mapper import IncrementalMapper
from sfm_cli.sfm.incremental_pipeline import initialize
from sfm_cli.stages import bootstrap, bundle_adjust, register, triangulate
from sfm_cli.stages.common import StageContext
from sfm_cli.workspace import Workspace

W, H = 640, 480
FOCAL = 500.0
K = np.array([[FOCAL, 0.0, W / 2], [0.0, FOCAL, H / 2], [0.0, 0.0, 1.0]])
NOISE_PX = 0.7
VERIFY = VerifyOptions(max_error=4.0)  # the match stage's default threshold


# --- synthetic scenes -----------------------------------------------------------------------
def look_at(C: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) of a camera at C looking at target (world y down, as images)."""
    C, target = np.asarray(C, float), np.asarray(target, float)
    z = target - C
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ C


def project(R: np.ndarray, t: np.ndarray, X: np.ndarray, focal: float = FOCAL
            ) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) of world points and whether each is in front and inside the image."""
    Xc = X @ R.T + t
    z = Xc[:, 2]
    uv = focal * Xc[:, :2] / np.where(np.abs(z) > 1e-12, z, 1e-12)[:, None] + [W / 2, H / 2]
    inside = (z > 0.1) & (uv[:, 0] >= 1) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 1) \
        & (uv[:, 1] <= H - 1)
    return uv, inside


@dataclass
class View:
    name: str
    R: np.ndarray
    t: np.ndarray
    keypoints: np.ndarray  # (N, 2) noisy pixels
    point: np.ndarray  # (N,) index of the 3D point each keypoint observes

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


def make_views(X: np.ndarray, poses: list[tuple[np.ndarray, np.ndarray]], rng,
               noise: float = NOISE_PX, focal: float = FOCAL) -> list[View]:
    """Each camera sees the points inside its image, keypoints in a shuffled order."""
    views = []
    for k, (R, t) in enumerate(poses):
        uv, inside = project(R, t, X, focal)
        idx = rng.permutation(np.flatnonzero(inside))
        kp = uv[idx] + rng.normal(0, noise, (len(idx), 2))
        views.append(View(f"im{k:02d}.png", R, t, kp, idx))
    return views


def true_matches(v0: View, v1: View) -> np.ndarray:
    """(K, 2) keypoint indices of the points both views observe."""
    common, i0, i1 = np.intersect1d(v0.point, v1.point, return_indices=True)
    return np.column_stack([i0, i1]).astype(np.int32)


def camera(focal: float = FOCAL, known: bool = True) -> CameraPrior:
    if known:
        return CameraPrior(1, "PINHOLE", W, H, [focal, focal, W / 2, H / 2], "intrinsics_file",
                           True)
    return CameraPrior(1, "SIMPLE_RADIAL", W, H, [focal, W / 2, H / 2, 0.0], "default", False)


def verify(v0: View, v1: View, putative: np.ndarray, cam: CameraPrior, seed: int = 3
           ) -> PairMatches:
    """The match stage's verification of one pair."""
    return verify_pair(v0.keypoints, v1.keypoints, putative, cam, cam, VERIFY, seed,
                       v0.name, v1.name)


def relative_pose(v0: View, v1: View) -> tuple[np.ndarray, np.ndarray]:
    """The true relative pose x1 = R x0 + t, t of unit length (zero for no baseline)."""
    R = v1.R @ v0.R.T
    t = v1.t - R @ v0.t
    n = np.linalg.norm(t)
    return R, t / n if n > 1e-12 else t


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def pose_errors(pm: PairMatches, v0: View, v1: View) -> tuple[float, float]:
    """(rotation error, baseline direction error) in degrees of a verified pair's pose."""
    R, t = relative_pose(v0, v1)
    return float(rotation_angle_deg(pm.R, R)), angle_deg(pm.t, t)


def write_workspace(root: Path, views: list[View], cam: CameraPrior | list[CameraPrior],
                    pairs: dict[tuple[int, int], np.ndarray] | None = None) -> Workspace:
    """features.h5 and matches.h5 of the views, the matches verified by ``verify_pair``.

    ``cam`` is the camera of every view, or one per view; ``pairs`` maps (i, j) to putative
    matches; by default every pair with its true matches.
    """
    cams = cam if isinstance(cam, list) else [cam] * len(views)
    ws = Workspace(root)
    ws.root.mkdir(parents=True, exist_ok=True)
    if pairs is None:
        pairs = {(i, j): true_matches(views[i], views[j])
                 for i in range(len(views)) for j in range(i + 1, len(views))}
    images = []
    for k, v in enumerate(views):
        n = len(v.keypoints)
        kp = np.column_stack([v.keypoints, np.ones(n), np.zeros(n)]).astype(np.float32)
        images.append(ImageFeatures(v.name, W, H, f"hash{k}", cams[k].camera_id, float("nan"),
                                    kp, np.zeros((n, 128), np.uint8),
                                    np.full((n, 3), 128, np.uint8)))
    with atomic_path(ws.features_path) as tmp:
        features_hash = write_features(tmp, images, {c.camera_id: c for c in cams},
                                       {"synthetic": True})
    verdicts = [verify_pair(views[i].keypoints, views[j].keypoints, putative, cams[i], cams[j],
                            VERIFY, 7 + 31 * i + j, views[i].name, views[j].name)
                for (i, j), putative in sorted(pairs.items())]
    with atomic_path(ws.matches_path) as tmp:
        write_matches(tmp, verdicts, {"synthetic": True}, features_hash)
    return ws


def options(**mapper):
    opts = Options()
    for key, value in mapper.items():
        setattr(opts.mapper, key, value)
    return opts


def mapper_of(ws: Workspace, opts=None) -> IncrementalMapper:
    opts = opts or options()
    return IncrementalMapper(load_correspondence_graph(ws), opts.mapper, opts.bundle_adjust)


def reconstruct(ws: Workspace, opts=None):
    """The pipeline's stages after matching: bootstrap, triangulate, register, bundle-adjust."""
    opts = opts or options()
    ctx = StageContext(graphs=GraphCache())  # one graph for the four stages, as in sfm run
    boot = bootstrap.run(ws, opts, ctx)
    triangulate.run(ws, opts, ctx)
    register.run(ws, opts, ctx)
    bundle_adjust.run(ws, opts, ctx)
    return boot, read_model(ws.sparse_dir(0))


def model_errors(rec, views: list[View]) -> tuple[float, float]:
    """Worst relative-rotation error and worst error of the centres (after a similarity
    alignment, relative to the extent of the true centres) over the registered images."""
    by_name = {v.name: v for v in views}
    ims = sorted(rec.images.values(), key=lambda im: im.name)
    rot = max(float(rotation_angle_deg(a.R @ b.R.T, by_name[a.name].R @ by_name[b.name].R.T))
              for a in ims for b in ims if a.name < b.name)
    from sfm_cli.geometry.similarity import align_similarity

    C_est = np.array([-im.R.T @ im.t for im in ims])
    C_true = np.array([by_name[im.name].center for im in ims])
    s, R, t = align_similarity(C_est, C_true)
    err = np.linalg.norm(C_est @ R.T * s + t - C_true, axis=1)
    extent = np.linalg.norm(C_true - C_true.mean(0), axis=1).max()
    return rot, float(err.max() / extent)


def inlier_flags(putative: np.ndarray, pm: PairMatches) -> np.ndarray:
    """Per putative match, whether the verification kept it."""
    kept = {(int(a), int(b)) for a, b in pm.inliers}
    return np.array([(int(a), int(b)) in kept for a, b in putative])


def box_scene(rng, n=600):
    return rng.uniform([-4, -3, 6], [4, 3, 12], (n, 3))


# --- (a) pure rotation ----------------------------------------------------------------------
def rotation_scene():
    """Cameras 0 and 1 share their centre (10 deg apart); camera 2 has a 1.5 m baseline."""
    rng = np.random.default_rng(0)
    X = box_scene(rng)
    poses = [look_at([0, 0, 0], [0, 0, 9]), look_at([0, 0, 0], [1.5, 0.3, 9]),
             look_at([1.5, 0, 0.2], [0, 0, 9])]
    return make_views(X, poses, rng)


def test_pure_rotation_pair_is_panoramic_and_does_not_bootstrap(tmp_path):
    """The pure-rotation pair has by far the most matches (the proper pairs keep 200), is
    classified H-dominant with a near-zero triangulation angle, is not a candidate initial
    pair, fails when forced, and the bootstrap takes a pair with a baseline."""
    views = rotation_scene()
    cam = camera()
    pm = verify(views[0], views[1], true_matches(views[0], views[1]), cam)
    assert pm.model == "H" and pm.config == "planar_or_panoramic"
    assert pm.num_inliers > 0.95 * len(true_matches(views[0], views[1]))
    assert pm.median_tri_angle_deg < 0.5  # rays are parallel after the rotation
    assert rotation_angle_deg(pm.R, relative_pose(views[0], views[1])[0]) < 0.5

    pairs = {(0, 1): true_matches(views[0], views[1]),
             (0, 2): true_matches(views[0], views[2])[:200],
             (1, 2): true_matches(views[1], views[2])[:200]}
    ws = write_workspace(tmp_path / "ws", views, cam, pairs)
    mapper = mapper_of(ws)
    by_images = {p.images: p for p in mapper.graph.pairs}
    assert len(by_images[(0, 1)].inliers) > 2 * len(by_images[(0, 2)].inliers)
    candidates = mapper.find_initial_pairs()
    assert (0, 1) not in candidates and candidates
    assert not mapper.register_initial_pair(0, 1)  # forced: the angle check refuses it
    assert not mapper.registered.any() and not mapper.triangulated.any()
    pair = initialize(mapper)
    assert pair in {(0, 2), (1, 2)}
    i, j = pair
    R_rel = mapper.R[j] @ mapper.R[i].T
    R_true, t_true = relative_pose(views[i], views[j])
    assert rotation_angle_deg(R_rel, R_true) < 0.5
    assert angle_deg(mapper.t[j] - R_rel @ mapper.t[i], t_true) < 2.0


def test_panorama_alone_is_refused_with_a_clear_error(tmp_path):
    """Three cameras with one centre: no pair can start a model, and the stage says why."""
    rng = np.random.default_rng(1)
    X = box_scene(rng)
    views = make_views(X, [look_at([0, 0, 0], target) for target in
                           ([0, 0, 9], [1.2, 0, 9], [0.4, 1.0, 9])], rng)
    ws = write_workspace(tmp_path / "ws", views, camera())
    graph = load_correspondence_graph(ws)
    assert len(graph.pairs) == 3
    assert all(p.config == "planar_or_panoramic" for p in graph.pairs)
    assert mapper_of(ws).find_initial_pairs() == []
    with pytest.raises(SfmError, match="no image pair is a good initial pair.*no baseline"):
        bootstrap.run(ws, options())


# --- (b) planar scene -----------------------------------------------------------------------
def planar_scene(seed: int = 0, n: int = 800):
    """Points on a tilted plane 8 m away, six cameras spread over 4 m looking at it."""
    rng = np.random.default_rng(seed)
    normal = np.array([0.2, -0.1, -1.0]) / np.linalg.norm([0.2, -0.1, -1.0])
    a = np.cross(normal, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    X = np.array([0, 0, 8.0]) + rng.uniform(-5, 5, (n, 1)) * a + rng.uniform(-4, 4, (n, 1)) * b
    poses = [look_at([-2.0 + 0.8 * k, 0.3 * np.sin(k), 0.4 * np.cos(k)], [0.1 * k, 0, 8.0])
             for k in range(6)]
    return X, make_views(X, poses, rng)


@pytest.mark.parametrize("seed", [0, 2])
def test_planar_pairs_give_the_true_relative_pose(seed):
    """With known K every pair of the plane is H-dominant and its verified pose is the true
    one. Before the homography candidates were weighed, pairs (0, 3), (0, 5) and (2, 3) got
    the other essential matrix a plane allows (rotation errors of 5-29 deg)."""
    _, views = planar_scene(seed)
    cam = camera()
    for i, j in [(0, 1), (0, 3), (0, 5), (2, 3), (1, 4)]:
        pm = verify(views[i], views[j], true_matches(views[i], views[j]), cam)
        assert pm.config == "planar_or_panoramic", (i, j)
        rot, direction = pose_errors(pm, views[i], views[j])
        assert rot < 1.0 and direction < 3.0, (i, j, rot, direction)
        C_i, C_j = views[i].center, views[j].center
        X_mid = np.array([0.05 * (i + j), 0, 8.0])
        true_angle = angle_deg(X_mid - C_i, X_mid - C_j)
        assert abs(pm.median_tri_angle_deg - true_angle) < 0.3 * true_angle + 0.5, (i, j)


def test_planar_scene_reconstructs_from_a_planar_pair(tmp_path):
    """A scene that is all plane has only H-dominant pairs; as in COLMAP, a planar pair with
    enough triangulation angle starts the model, and all six views are recovered."""
    _, views = planar_scene(0)
    ws = write_workspace(tmp_path / "ws", views, camera())
    boot, rec = reconstruct(ws)
    graph = load_correspondence_graph(ws)
    names = tuple(boot["initial_pair"])
    pair = next(p for p in graph.pairs if tuple(graph.names[k] for k in p.images) == names)
    assert pair.config == "planar_or_panoramic"
    assert len(rec.images) == len(views)
    rot, centre = model_errors(rec, views)
    assert rot < 0.5 and centre < 0.02


# --- (c) forward motion ---------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_forward_motion(seed, tmp_path):
    """Camera 1 moves 2 m along the optical axis: the epipole is inside the image, near
    its centre; the pose and the points (in front of both cameras) are recovered."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-5, -4, 5], [5, 4, 14], (800, 3))
    R1 = angle_axis_to_rotmat(np.array([0.01, -0.02, 0.015]))
    C1 = np.array([0.05, -0.03, 2.0])
    views = make_views(X, [(np.eye(3), np.zeros(3)), (R1, -R1 @ C1)], rng)
    epipole, inside = project(np.eye(3), np.zeros(3), C1[None])
    assert inside[0] and np.linalg.norm(epipole[0] - [W / 2, H / 2]) < 50
    matches = true_matches(*views)
    pm = verify(views[0], views[1], matches, camera())
    assert pm.config == "calibrated"
    rot, direction = pose_errors(pm, *views)
    assert rot < 1.0 and direction < 5.0
    assert pm.num_inliers > 0.95 * len(matches)

    ws = write_workspace(tmp_path / "ws", views, camera())
    # The angles of forward motion are small (median ~3.7 deg): below the default 4 deg.
    mapper = mapper_of(ws, options(init_min_tri_angle=2.0))
    assert mapper.find_initial_pairs() == [(0, 1)]
    assert mapper.register_initial_pair(0, 1)
    R_true, t_true = relative_pose(*views)
    assert rotation_angle_deg(mapper.R[1], R_true) < 1.0
    assert angle_deg(mapper.t[1], t_true) < 5.0
    Xs = mapper.xyz[mapper.triangulated]
    assert len(Xs) > 0.8 * len(matches)
    assert np.all(Xs[:, 2] > 0) and np.all((Xs @ mapper.R[1].T + mapper.t[1])[:, 2] > 0)
    # The structure is right too, up to the scale of the unit baseline.
    obs = mapper.observations()
    tr = mapper.graph.tracks
    obs = obs[tr.elem_image[obs] == 0]
    truth = X[views[0].point[tr.elem_kp[obs]]]
    est = mapper.xyz[tr.elem_track[obs]] * np.linalg.norm(C1)
    assert np.median(np.linalg.norm(est - truth, axis=1) / truth[:, 2]) < 0.02


# --- (d) focal prior wrong by a factor 2 ----------------------------------------------------
def test_focal_prior_twice_the_truth_is_refined(tmp_path):
    """Uncalibrated (the camera is not ``known``), prior focal 1000 px for a true 500 px:
    verification, bootstrap, triangulation, registration and bundle adjustment (the stage
    functions) bring the shared focal back to within 1 % of the truth."""
    rng = np.random.default_rng(0)
    target = np.array([0, 0, 10.0])
    X = rng.uniform([-2.5, -2, -2.5], [2.5, 2, 2.5], (900, 3)) + target
    poses = []
    for k in range(8):
        a = np.radians(-35 + 10 * k)
        C = target + 10 * np.array([np.sin(a), 0.1 * np.sin(3 * a), -np.cos(a)])
        poses.append(look_at(C, target + rng.normal(0, 0.3, 3)))
    views = make_views(X, poses, rng)
    prior = camera(2 * FOCAL, known=False)
    ws = write_workspace(tmp_path / "ws", views, prior)
    assert not load_correspondence_graph(ws).known_intrinsics[1]
    _, rec = reconstruct(ws)
    assert len(rec.images) == len(views)
    focal = rec.cameras[1].params[0]
    assert abs(focal / FOCAL - 1) < 0.01, focal
    rot, centre = model_errors(rec, views)
    assert rot < 0.5 and centre < 0.02


# --- (e) 30 % outliers ----------------------------------------------------------------------
@pytest.mark.parametrize("known", [True, False])
@pytest.mark.parametrize("seed", [0, 1])
def test_thirty_percent_outliers_are_rejected(seed, known):
    rng = np.random.default_rng(seed)
    views = make_views(box_scene(rng), [look_at([0, 0, 0], [0, 0, 9]),
                                        look_at([1.5, 0.2, 0.3], [0, 0, 9])], rng)
    good = true_matches(*views)
    n_out = int(round(0.3 / 0.7 * len(good)))  # 30 % of all the putative matches
    bad = np.column_stack([rng.integers(0, len(v.keypoints), n_out) for v in views])
    putative = np.vstack([good, bad]).astype(np.int32)
    planted = np.r_[np.zeros(len(good), bool), np.ones(n_out, bool)]
    planted &= views[0].point[putative[:, 0]] != views[1].point[putative[:, 1]]
    order = rng.permutation(len(putative))
    putative, planted = putative[order], planted[order]
    assert 0.28 < planted.mean() < 0.31
    pm = verify(views[0], views[1], putative, camera(known=known))
    assert pm.config == ("calibrated" if known else "uncalibrated")
    kept = inlier_flags(putative, pm)
    # Random matches within the 4 px threshold of their epipolar line cannot be told from
    # inliers: about 4 % of them here.
    assert (~kept[planted]).mean() >= 0.9
    assert kept[~planted].mean() >= 0.97
    rot, direction = pose_errors(pm, *views)
    assert rot < 1.0 and direction < 3.0


# --- (f) repeated structure -----------------------------------------------------------------
PERIOD = 1.2


def facade(rng, along: str, n_cell: int = 60, copies: int = 9):
    """A 40 cm deep relief of ``n_cell`` random points repeated ``copies`` times with a
    period of 1.2 m along x (``along="x"``, the direction the cameras move in) or y, 10 m
    away. Point ``p`` of copy ``m`` has index ``m * n_cell + p``."""
    cell = rng.uniform([0, -2.5, -0.4], [PERIOD, 2.5, 0.4], (n_cell, 3))
    X = np.concatenate([cell + [PERIOD * (m - copies // 2) - PERIOD / 2, 0, 10]
                        for m in range(copies)])
    return X if along == "x" else X[:, [1, 0, 2]]


def shifted_matches(v0: View, v1: View, n_cell: int, fraction: float, rng
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The true matches with ``fraction`` of them replaced by the same point of the next
    copy: consistent (they are a rigid motion of the scene) but wrong. Returns the
    matches and which ones are wrong."""
    index1 = {int(p): k for k, p in enumerate(v1.point)}
    matches, wrong = [], []
    for a, b in true_matches(v0, v1):
        q = int(v0.point[a]) + n_cell
        if rng.random() < fraction and q in index1:
            matches.append((a, index1[q]))
            wrong.append(True)
        else:
            matches.append((a, b))
            wrong.append(False)
    return np.array(matches, np.int32), np.array(wrong)


def facade_views(along: str, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = facade(rng, along)
    poses = [look_at([0.9 * k - 2.2, 0.1 * np.sin(k), 0.2 * np.cos(k)],
                     [0.5 * (0.9 * k - 2.2), 0, 10]) for k in range(6)]
    return make_views(X, poses, rng), rng


def test_repeated_structure_along_the_baseline_is_not_detected_by_two_views():
    """Known limitation, stated as what happens: shifted by one period ALONG the baseline,
    a wrong match lies on (within a pixel or two of) its epipolar line, so no two-view test
    can reject it: the verification keeps them all as inliers. They hardly bias the pose
    (they fit the true epipolar geometry), but they would triangulate at a wrong depth; only
    other views reject them (see the mapper test below)."""
    views, rng = facade_views("x")
    putative, wrong = shifted_matches(views[0], views[2], 60, 0.4, rng)
    assert wrong.mean() > 0.3
    pm = verify(views[0], views[2], putative, camera())
    kept = inlier_flags(putative, pm)
    assert kept[wrong].mean() > 0.9  # accepted: the limitation
    rot, direction = pose_errors(pm, views[0], views[2])
    assert rot < 1.5 and direction < 5.0


@pytest.mark.xfail(strict=True, reason="known limitation: on a shallow (near-planar) "
                   "repeated facade an essential matrix 10 deg off explains the true and the "
                   "period-shifted matches together (90 % of all) better than the true one "
                   "explains its 60 %: RANSAC takes the wrong geometry")
def test_repeated_structure_across_the_baseline_is_rejected_by_two_views():
    """Shifted by one period ACROSS the baseline, the wrong matches are off their epipolar
    lines by far more than the threshold for a deep scene, but this facade is only 40 cm
    deep at 10 m: not handled, the pair's pose is wrong by ~10 deg (rotation) and ~90 deg
    (baseline direction), while the mapper still gets the model right (next test)."""
    views, rng = facade_views("y")
    putative, wrong = shifted_matches(views[0], views[2], 60, 0.4, rng)
    pm = verify(views[0], views[2], putative, camera())
    assert (~inlier_flags(putative, pm)[wrong]).mean() >= 0.9
    rot, direction = pose_errors(pm, views[0], views[2])
    assert rot < 1.0 and direction < 5.0


@pytest.mark.parametrize("along", ["x", "y"])
def test_repeated_structure_does_not_spoil_the_model(along, tmp_path):
    """Six views of the repeated facade; pair (0, 2) has 40 % period-shifted matches (and,
    across the baseline, a wrong verified pose). The other pairs constrain every view: the
    model has every camera within 1 deg and 3 % of the true poses. What this does not show:
    a scene where the wrong matches are in the majority of several pairs, which no
    verification or mapper step here would detect."""
    views, rng = facade_views(along)
    pairs = {(i, j): true_matches(views[i], views[j])
             for i in range(len(views)) for j in range(i + 1, len(views))}
    pairs[(0, 2)], _ = shifted_matches(views[0], views[2], 60, 0.4, rng)
    ws = write_workspace(tmp_path / "ws", views, camera(), pairs)
    _, rec = reconstruct(ws)
    assert len(rec.images) == len(views)
    rot, centre = model_errors(rec, views)
    assert rot < 1.0 and centre < 0.03


# --- (g) principal point off the image centre -----------------------------------------------
PP_TRUE = np.array([W / 2 + 25, H / 2 - 15])


def offset_views(X: np.ndarray, poses: list[tuple[np.ndarray, np.ndarray]], rng, focal: float,
                 pp: np.ndarray = PP_TRUE) -> list[View]:
    """As ``make_views``, through a camera whose principal point is ``pp``."""
    views = []
    for k, (R, t) in enumerate(poses):
        Xc = X @ R.T + t
        z = Xc[:, 2]
        uv = focal * Xc[:, :2] / np.where(np.abs(z) > 1e-12, z, 1e-12)[:, None] + pp
        inside = (z > 0.1) & np.all((uv >= 1) & (uv <= [W - 1, H - 1]), axis=1)
        idx = rng.permutation(np.flatnonzero(inside))
        kp = uv[idx] + rng.normal(0, NOISE_PX, (len(idx), 2))
        views.append(View(f"im{k:02d}.png", R, t, kp, idx))
    return views


def principal_point_scene(focal: float, seed: int = 0, n: int = 1500,
                          pp: np.ndarray = PP_TRUE) -> list[View]:
    """Eight cameras on a 60-degree arc (and a little up and down) around a deep box of
    points that fills the images: as deep as it is far (depths 0.4 to 1.5 times the
    distance), the distance scaled with the focal so that the images look alike."""
    rng = np.random.default_rng(seed)
    dist = 12.0 * focal / (0.6 * W)
    target = np.array([0, 0, dist])
    half = 0.5 * W / focal * dist  # the half width an image covers at the target
    X = rng.uniform([-1.2 * half, -0.9 * half, -0.6 * dist],
                    [1.2 * half, 0.9 * half, 0.5 * dist], (n, 3)) + target
    poses = []
    for k in range(8):
        a = np.radians(-30 + 60 * k / 7)
        C = target + dist * np.array([np.sin(a), 0.5 * np.sin(3 * a), -np.cos(a)])
        poses.append(look_at(C, target + rng.normal(0, 0.02 * dist, 3)))
    return offset_views(X, poses, rng, focal, pp)


class Registered:
    """A workspace after bootstrap, triangulate and register (a focal prior 10 % off, the
    principal point at the image centre), on which the bundle-adjust stage is run with
    different options (each run replaces sparse/ and the report; the results are cached)."""

    def __init__(self, root: Path, focal: float, pp: np.ndarray = PP_TRUE):
        self.focal = focal
        self.views = principal_point_scene(focal, pp=pp)
        self.ws = write_workspace(root, self.views, camera(1.1 * focal, known=False))
        assert not load_correspondence_graph(self.ws).known_intrinsics[1]
        # The final adjustment's choice is what these fixtures test: the registration leaves
        # the principal point at the prior.
        opts = options(registration_principal_points=False)
        self.ctx = StageContext(graphs=GraphCache())  # one graph for every stage run here
        bootstrap.run(self.ws, opts, self.ctx)
        triangulate.run(self.ws, opts, self.ctx)
        register.run(self.ws, opts, self.ctx)
        registered = read_model(self.ws.registered_dir(0))
        np.testing.assert_array_equal(registered.cameras[1].params[1:3], [W / 2, H / 2])
        self._runs: dict[tuple, tuple] = {}

    def adjust(self, **bundle):
        """(the stage's report of model 0, the final model) with these bundle_adjust options."""
        key = tuple(sorted(bundle.items()))
        if key not in self._runs:
            opts = options()
            for name, value in bundle.items():
                setattr(opts.bundle_adjust, name, value)
            report = bundle_adjust.run(self.ws, opts, self.ctx)
            self._runs[key] = report["models"][0], read_model(self.ws.sparse_dir(0))
        return self._runs[key]


@pytest.fixture(scope="module")
def wide_field(tmp_path_factory) -> Registered:
    """Focal 0.6 x the image width (a 94-degree field of view)."""
    return Registered(tmp_path_factory.mktemp("wide") / "ws", 0.6 * W)


@pytest.fixture(scope="module")
def narrow_field(tmp_path_factory) -> Registered:
    """Focal 4 x the image width (a 14-degree field of view)."""
    return Registered(tmp_path_factory.mktemp("narrow") / "ws", 4.0 * W)


@pytest.fixture(scope="module")
def centred_field(tmp_path_factory) -> Registered:
    """As wide_field, with the true principal point at the image centre (the prior's)."""
    return Registered(tmp_path_factory.mktemp("centred") / "ws", 0.6 * W,
                      pp=np.array([W / 2, H / 2]))


def principal_point(rec) -> np.ndarray:
    return np.asarray(rec.cameras[1].params[1:3], dtype=float)


@pytest.mark.parametrize("field, moves", [("wide_field", True), ("centred_field", False),
                                          ("narrow_field", False)])
def test_registration_frees_a_determined_principal_point(field, moves, request, tmp_path):
    """By default the registration's global adjustments apply the final adjustment's test:
    the wide field's principal point leaves the prior for the truth already in the
    registered model; a centred or narrow field's stays at the prior."""
    fixture = request.getfixturevalue(field)
    ws = Workspace(copy_workspace(fixture.ws.root, tmp_path / "ws"))
    register.run(ws, options(), StageContext(graphs=GraphCache()))
    pp = principal_point(read_model(ws.registered_dir(0)))
    prior = np.array([W / 2, H / 2])
    if moves:
        assert np.linalg.norm(pp - PP_TRUE) < 0.25 * np.linalg.norm(PP_TRUE - prior), pp
    else:
        np.testing.assert_array_equal(pp, prior)


def test_wide_field_principal_point_is_refined(wide_field):
    """A wide field of view over a deep scene determines the principal point to well under a
    pixel: the report says refined, the camera moves from the image centre most of the way
    to the truth, 29 px away, and the poses are better for it."""
    entry, rec = wide_field.adjust()
    assert len(rec.images) == len(wide_field.views)
    pp = entry["principal_points"]
    assert pp["max_std_px"] == 1.0
    cam = pp["cameras"][1]
    assert cam["refined"] is True
    assert len(cam["std_px"]) == 2 and all(0 < s <= 1.0 for s in cam["std_px"])
    assert len(cam["principal_point"]) == 2 and np.all(np.isfinite(cam["principal_point"]))
    error = np.linalg.norm(principal_point(rec) - PP_TRUE)
    assert error < 0.25 * np.linalg.norm(PP_TRUE - [W / 2, H / 2]), principal_point(rec)
    assert abs(rec.cameras[1].params[0] / wide_field.focal - 1) < 0.005
    rot, centre = model_errors(rec, wide_field.views)
    _, off = wide_field.adjust(principal_point_max_std=0.0)
    rot_off, centre_off = model_errors(off, wide_field.views)
    assert rot < 0.5 * rot_off and centre < centre_off


def test_wide_field_principal_point_is_recovered_within_3_px(wide_field):
    entry, rec = wide_field.adjust()
    std = np.array(entry["principal_points"]["cameras"][1]["std_px"])
    error = principal_point(rec) - PP_TRUE
    assert np.linalg.norm(error) < 3.0, error
    assert np.all(np.abs(error) < 4 * std), (error, std)


def test_wide_field_principal_point_with_every_observation_kept(wide_field):
    """With the final filter at the mapper's 4 px (no observation dropped before the
    principal point moves), the refined principal point is the truth within 3 px and
    within 4 of its predicted standard deviations."""
    entry, rec = wide_field.adjust(filter_max_reproj_error=4.0)
    cam = entry["principal_points"]["cameras"][1]
    assert cam["refined"] is True
    error = principal_point(rec) - PP_TRUE
    assert np.linalg.norm(error) < 3.0, error
    assert np.all(np.abs(error) < 4 * np.array(cam["std_px"])), (error, cam["std_px"])


def test_principal_point_refinement_off_keeps_the_centre(wide_field):
    entry, rec = wide_field.adjust(principal_point_max_std=0.0)
    assert entry["principal_points"] is None
    np.testing.assert_array_equal(principal_point(rec), [W / 2, H / 2])
    # The focal and the distortion are refined still.
    assert rec.cameras[1].params[0] != pytest.approx(1.1 * wide_field.focal, rel=0.01)


def test_narrow_field_principal_point_is_not_refined(narrow_field, wide_field):
    """A 14-degree field of view cannot tell the principal point from a rotation: its std is
    several pixels, so neither the default 1 px nor a tiny 0.01 px accept it; the camera
    keeps the centre and the model is exactly the one without the refinement."""
    _, off = narrow_field.adjust(principal_point_max_std=0.0)
    for max_std in (1.0, 0.01):
        entry, rec = narrow_field.adjust(principal_point_max_std=max_std)
        pp = entry["principal_points"]
        assert pp["max_std_px"] == max_std
        cam = pp["cameras"][1]
        assert cam["refined"] is False
        std = np.array(cam["std_px"])
        assert std.shape == (2,) and np.all(np.isfinite(std)) and np.all(std > 1.0), std
        np.testing.assert_array_equal(principal_point(rec), [W / 2, H / 2])
        assert len(rec.images) == len(off.images) == len(narrow_field.views)
        np.testing.assert_array_equal(rec.cameras[1].params, off.cameras[1].params)
        for k, im in rec.images.items():
            np.testing.assert_array_equal(im.R, off.images[k].R)
            np.testing.assert_array_equal(im.t, off.images[k].t)
        np.testing.assert_array_equal(rec.xyz, off.xyz)
    # The std is that of the field of view: the wide one's is several times smaller.
    wide_std = wide_field.adjust()[0]["principal_points"]["cameras"][1]["std_px"]
    assert np.all(std > 4 * np.array(wide_std)), (std, wide_std)


def test_centred_principal_point_is_not_moved_by_noise(centred_field, wide_field):
    """Determined as well as the wide field's, but the data would move it only within its
    noise (less than 3 std): it stays exactly at the centre, the prior."""
    entry, rec = centred_field.adjust()
    cam = entry["principal_points"]["cameras"][1]
    std, step = np.array(cam["std_px"]), np.array(cam["step_px"])
    assert cam["refined"] is False and np.all(std < 1.0), cam
    assert np.max(np.abs(step) / std) < 3.0, cam
    np.testing.assert_array_equal(principal_point(rec), [W / 2, H / 2])
    # the offset scene's step is significant and towards the truth (one Gauss-Newton step
    # from the prior: most of the way, the poses and the focal absorbing some of it)
    moved = wide_field.adjust()[0]["principal_points"]["cameras"][1]
    step, offset = np.array(moved["step_px"]), PP_TRUE - [W / 2, H / 2]
    assert np.max(np.abs(step) / np.array(moved["std_px"])) > 10.0, moved
    assert step @ offset / (np.linalg.norm(step) * np.linalg.norm(offset)) > 0.95, step
    assert 0.5 < np.linalg.norm(step) / np.linalg.norm(offset) < 1.5, step


def test_narrow_field_principal_point_is_refined_when_any_std_is_accepted(narrow_field,
                                                                         monkeypatch):
    """The gates are what keep the centre: accepting any std and any step, the principal
    point moves (towards the truth, within a few of its large standard deviations)."""
    monkeypatch.setattr(incremental_mapper, "PRINCIPAL_POINT_MIN_SIGNIFICANCE", 0.0)
    narrow_field._runs.clear()  # the cached runs were made with the gate
    entry, rec = narrow_field.adjust(principal_point_max_std=1e6)
    narrow_field._runs.clear()
    cam = entry["principal_points"]["cameras"][1]
    assert cam["refined"] is True
    error = principal_point(rec) - PP_TRUE
    assert np.linalg.norm(error) < 0.5 * np.linalg.norm(PP_TRUE - [W / 2, H / 2]), error
    assert np.all(np.abs(error) < 3 * np.array(cam["std_px"])), (error, cam["std_px"])


def test_principal_point_of_a_known_camera_is_never_refined(wide_field):
    """Only priors are candidates: with K known, nothing is refined, whatever max_std."""
    mapper = mapper_of(wide_field.ws)
    # a copy of the graph: its known flags are the loaded files' (a cache may share them)
    mapper.graph = replace(mapper.graph,
                           known_intrinsics={**mapper.graph.known_intrinsics, 1: True})
    mapper.load_reconstruction(read_model(wide_field.ws.registered_dir(0)))
    params = mapper.cameras[1].params.copy()
    result = mapper.select_principal_points(1e6)
    assert result["cameras"] == {}
    np.testing.assert_array_equal(mapper.cameras[1].params, params)
    assert mapper.principal_point_cameras == set()


# --- (h) look-alike walls around a courtyard ------------------------------------------------
def courtyard(seed: int = 0, n_views: int = 24, n_wall: int = 1000, n_alike: int = 300):
    """Four walls 7-10.5 m from the centre of a courtyard, each with ``n_wall`` relief points
    of which ``n_alike`` are the same on every wall (the windows of strecha-castle-P19's four
    look-alike facades, turned by 90 deg). Twenty-four cameras on a ring off the centre look
    outward, all around. Returns the views and ``lookalike``: point index -> the same point
    on the other walls (empty for a wall's own points)."""
    rng = np.random.default_rng(seed)

    def relief(n: int) -> np.ndarray:
        return np.c_[rng.uniform(-7.5, 7.5, n), rng.uniform(-3, 3, n), rng.uniform(0, 0.8, n)]

    def turn(X: np.ndarray, k: int) -> np.ndarray:
        a = np.radians(90.0 * k)
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        return X @ R.T

    # Not a symmetry of the whole scene (under which wrong pairs would agree with each other
    # as well as the true ones do): the walls stand at other distances and the windows sit
    # at other places along them.
    distance, shift = [8.0, 9.5, 7.0, 10.5], [0.0, 1.5, -2.0, 0.8]
    windows = relief(n_alike)
    X = np.concatenate([turn(np.concatenate([windows, relief(n_wall - n_alike)])
                             + [shift[k], 0.0, distance[k]], k) for k in range(4)])
    centre = np.array([0.9, 0.0, -0.6])
    poses = []
    for k in range(n_views):
        heading = np.radians(360.0 * k / n_views + rng.uniform(-4, 4))
        C = centre + 1.5 * np.array([np.sin(heading), 0.05 * rng.normal(), np.cos(heading)])
        poses.append(look_at(C, C + [np.sin(heading), 0.0, np.cos(heading)]))
    views = make_views(X, poses, rng)
    wall, index = np.divmod(np.arange(len(X)), n_wall)
    lookalike = {p: [int(w * n_wall + index[p]) for w in range(4) if w != wall[p]]
                 if index[p] < n_alike else [] for p in range(len(X))}
    return views, lookalike


def lookalike_matches(v0: View, v1: View, lookalike: dict[int, list[int]]) -> np.ndarray:
    """What a descriptor matcher with a ratio test finds: a keypoint of v0 whose point v1
    sees matches it; one whose point v1 does not see matches the keypoint of v1 on the same
    spot of another wall, if there is one (only one: two would fail the ratio test)."""
    index1 = {int(p): k for k, p in enumerate(v1.point)}
    matches = []
    for a, p in enumerate(v0.point):
        if int(p) in index1:
            matches.append((a, index1[int(p)]))
        else:
            q = next((q for q in lookalike[int(p)] if q in index1), None)
            if q is not None:
                matches.append((a, index1[q]))
    return np.array(matches, np.int32).reshape(-1, 2)


def test_lookalike_walls_wrong_pairs_are_rejected_and_the_ring_closes(tmp_path):
    """Every two views get their true matches and their look-alike matches, as SIFT gives
    them on castle-P19. Pairs facing different walls verify a wrong pose from the look-alike
    matches alone; the view graph drops no true pair and nearly every wrong one, and the
    model holds all twenty-four views with the true poses. (A wrong pair of few inliers on a
    near-planar wall can fit the true rotation through a free baseline and stay: 1 of the
    203 here, where castle-P19's wrong pairs fit it with at most 56 % of their inliers.)"""
    views, lookalike = courtyard()
    pairs = {}
    for i in range(len(views)):
        for j in range(i + 1, len(views)):
            putative = lookalike_matches(views[i], views[j], lookalike)
            if len(putative):
                pairs[(i, j)] = putative
    ws = write_workspace(tmp_path / "ws", views, camera(), pairs)
    unfiltered = load_correspondence_graph(ws)
    errors = {p.images: rotation_angle_deg(p.R, relative_pose(views[p.images[0]],
                                                              views[p.images[1]])[0])
              for p in unfiltered.pairs if np.isfinite(p.R).all()}
    wrong = {ij for ij, e in errors.items() if e > 10.0}
    right = {ij for ij, e in errors.items() if e < 2.0}
    assert len(wrong) >= 10 and len(right) >= len(views)  # the failure it is about
    boot, rec = reconstruct(ws)
    index = {v.name: k for k, v in enumerate(views)}
    rejected = {(index[a], index[b]) for a, b in
                (r["images"] for r in boot["view_graph"]["rejected"])}
    assert len(wrong - rejected) <= 0.02 * len(wrong)
    assert not rejected & right
    assert len(rec.images) == len(views)
    rot, centre = model_errors(rec, views)
    assert rot < 0.5 and centre < 0.03


# --- (i) cameras of different focal lengths -------------------------------------------------
@pytest.mark.parametrize("focals", [(420.0, 560.0, 760.0), (400.0, 1000.0, 1800.0)])
def test_three_focal_lengths_each_camera_its_own_prior(tmp_path, focals):
    """Twelve views from three cameras, each image its own camera with the 1.2 x width prior
    (768 px): every view registers, every focal length is found within 2 %, and the poses
    are the true ones. At 1800 px the prior is 2.3 times off: PnP must search the focal
    (with the prior alone that view registered 0.4 units off, its focal stuck at 768)."""
    rng = np.random.default_rng(8)
    X = box_scene(rng, 1500)
    views = []
    for k in range(12):
        C = [-3.0 + 0.55 * k, 0.3 * np.sin(k), 0.4 * np.cos(k)]
        R, t = look_at(C, [0.2 * k - 1.0, 0, 9])
        views += make_views(X, [(R, t)], rng, focal=focals[k % 3])
        views[-1].name = f"im{k:02d}.png"
    priors = [CameraPrior(k + 1, "SIMPLE_RADIAL", W, H, [1.2 * W, W / 2, H / 2, 0.0],
                          "default", False) for k in range(len(views))]
    ws = write_workspace(tmp_path / "ws", views, priors)
    _, rec = reconstruct(ws)
    assert len(rec.images) == len(views)
    rot, centre = model_errors(rec, views)
    assert rot < 0.5 and centre < 0.03
    for im in rec.images.values():
        k = int(im.name[2:4])
        focal = rec.cameras[im.camera_id].params[0]
        assert focal == pytest.approx(focals[k % 3], rel=0.02), im.name


# --- (j) no pair passes the initial pair's thresholds ---------------------------------------
def test_initial_pair_thresholds_are_relaxed_when_no_pair_passes(tmp_path):
    """A sparse scene: every pair shares its 85 points, under init_min_inliers = 100. As in
    COLMAP the inliers are halved and the model starts; the report lists both attempts."""
    rng = np.random.default_rng(9)
    X = box_scene(rng, 85)
    views = make_views(X, [look_at([-2.0 + 0.8 * k, 0.2 * np.sin(k), 0.3 * np.cos(k)],
                                   [0.1 * k, 0, 9]) for k in range(6)], rng)
    ws = write_workspace(tmp_path / "ws", views, camera())
    assert max(len(p.inliers) for p in load_correspondence_graph(ws).pairs) < 100
    boot, rec = reconstruct(ws)
    first, second = boot["initialization"][:2]
    assert (first["init_min_inliers"], first["candidate_pairs"], first["pair"]) == (100, 0, None)
    assert second["init_min_inliers"] == 50 and second["pair"] == boot["initial_pair"]
    assert len(rec.images) == len(views)
    rot, centre = model_errors(rec, views)
    assert rot < 0.5 and centre < 0.02


# --- (k) re-triangulation that never settles -------------------------------------------------
def test_refinement_rounds_are_bounded_when_retriangulation_keeps_adding_points():
    """Tracks that adjustment filters out and re-triangulation brings back: once no image
    registers, the rounds of re-triangulation and global adjustment stop after
    MAX_GLOBAL_REFINEMENTS (they ran on and on for kitti-vo-seq1), and at once when they add
    under MIN_REFINEMENT_CHANGE of the points."""

    class Stuck:
        """No image left to register; every re-triangulation adds ``adds`` tracks."""

        def __init__(self, adds: int):
            self.adds, self.global_ba, self.num_triangulated = adds, 0, 10_000
            self.graph = type("Graph", (), {"num_images": 3})()

        def num_visible_points(self, images):
            return np.zeros(3)

        def find_next_images(self):
            return []

        def retriangulate(self) -> int:
            return self.adds

        def adjust_global_bundle(self) -> None:
            self.global_ba += 1
            assert self.global_ba < 50, "the refinement rounds do not stop"

    churning, settled = Stuck(adds=100), Stuck(adds=3)
    incremental_pipeline.reconstruct(churning)
    incremental_pipeline.reconstruct(settled)
    assert churning.global_ba == incremental_pipeline.MAX_GLOBAL_REFINEMENTS
    assert settled.global_ba == 1  # 3 of 10,000 points is under the change that counts


# --- (l) two models that share images but no point -------------------------------------------
def split_model(full: IncrementalMapper, s: float, R: np.ndarray, t: np.ndarray):
    """Two copies of a model: views 0-4 with the even tracks, and views 3-7 with the odd ones
    in another frame (X' = s R X + t); they share views 3 and 4 and no point."""
    import copy

    first, second = copy.deepcopy(full), copy.deepcopy(full)
    tracks = np.arange(len(full.triangulated))
    first.registered[5:] = False
    first.triangulated &= tracks % 2 == 0
    second.registered[:3] = False
    second.triangulated &= tracks % 2 == 1
    second.xyz = s * second.xyz @ R.T + t
    second.R = second.R @ R.T  # x_cam = R_i R^T (X' - t) / s + t_i, times s
    second.t = s * second.t - second.R @ t
    return first, second


def test_models_that_share_images_but_no_point_merge_through_the_images(tmp_path):
    """COLMAP merges models through their common images: two models sharing two views and
    no point merge into one of all eight views, in the first model's frame, with the true
    poses; a second model whose shared views' rotations disagree by 20 deg does not merge."""
    rng = np.random.default_rng(12)
    X = box_scene(rng, 800)
    views = make_views(X, [look_at([-2.0 + 0.6 * k, 0.2 * np.sin(k), 0.3 * np.cos(k)],
                                   [0.1 * k, 0, 9]) for k in range(8)], rng)
    ws = write_workspace(tmp_path / "ws", views, camera())
    full = mapper_of(ws)
    assert initialize(full) is not None
    incremental_pipeline.triangulate_all(full)
    incremental_pipeline.reconstruct(full)
    assert full.registered.all()
    R_frame = angle_axis_to_rotmat(np.array([0.3, -0.5, 0.2]))
    first, second = split_model(full, 2.5, R_frame, np.array([1.0, -4.0, 2.0]))
    assert not (first.triangulated & second.triangulated).any()
    assert first.merge_model(second)
    assert first.registered.all() and first.stats.merged_models == 1
    for i in range(8):  # the first model's frame is the full model's
        assert rotation_angle_deg(first.R[i], full.R[i]) < 0.05
    extent = np.ptp(full.centers(), axis=0).max()
    assert np.abs(first.centers() - full.centers()).max() < 0.01 * extent

    first, second = split_model(full, 2.5, R_frame, np.array([1.0, -4.0, 2.0]))
    second.R[4] = angle_axis_to_rotmat(np.radians([0.0, 20.0, 0.0])) @ second.R[4]
    assert not first.merge_model(second)
    assert not first.registered[5:].any()  # nothing taken
