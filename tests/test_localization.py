"""Localization of tracked frames against a finished model (sfm_cli.sfm.localization), on a
synthetic model: points, two posed keyframes, frames between them known only by tracks."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from sfm_cli.geometry.rotation import angle_axis_to_rotmat, rotation_angle_deg
from sfm_cli.options import MapperOptions
from sfm_cli.scene.reconstruction import Camera, Image, Reconstruction
from sfm_cli.sfm.localization import localize_by_tracks

F, W, H = 500.0, 640, 480


def project(R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = X @ R.T + t
    return F * x[:, :2] / x[:, 2:] + [W / 2, H / 2]


def test_frames_between_keyframes_are_localized_through_their_tracks():
    rng = np.random.default_rng(1)
    X = rng.uniform([-3, -2, 6], [3, 2, 12], (200, 3))
    poses = [(angle_axis_to_rotmat(np.array([0.0, 0.02 * k, 0.0])), np.array([-0.3 * k, 0, 0]))
             for k in range(4)]
    tracks = 1000 + np.arange(200)  # point j is track 1000 + j
    rec = Reconstruction(cameras={1: Camera(1, "PINHOLE", W, H, np.array([F, F, W / 2, H / 2]))})
    keypoints = [project(R, t, X) for R, t in poses]
    keypoints[2][150:] += rng.uniform(20, 40, (50, 2))  # outliers among the tracked positions
    track_ids = {f"{k}.png": tracks for k in range(4)}
    track_ids["3.png"] = tracks[:20]  # frame 3 follows too few of the model's tracks
    keypoints[3] = keypoints[3][:20]
    for k in (0, 1):  # the keyframes of the model
        rec.images[k + 1] = Image(k + 1, f"{k}.png", 1, *poses[k], keypoints[k])
    rec.add_points(X, np.zeros((200, 3), np.uint8), np.zeros(200),
                   np.tile(np.arange(200), 2), np.repeat([1, 2], 200), np.tile(np.arange(200), 2))
    graph = SimpleNamespace(names=[f"{k}.png" for k in range(4)], image_camera=np.ones(4, int),
                            keypoints=keypoints, image_id=lambda i: i + 1)
    failed = localize_by_tracks(rec, graph, track_ids, MapperOptions(), max_error=4.0)
    assert sorted(im.name for im in rec.images.values()) == ["0.png", "1.png", "2.png"]
    assert "3.png" in failed and "20 of its tracks" in failed["3.png"]
    im = rec.images[3]
    assert rotation_angle_deg(im.R, poses[2][0]) < 1e-6 and np.allclose(im.t, poses[2][1])
    # the inliers became observations of their points, the outliers did not
    mine = rec.obs_image == 3
    assert np.array_equal(np.sort(rec.obs_keypoint[mine]), np.arange(150))
    assert np.array_equal(rec.obs_point[mine], rec.obs_keypoint[mine])
