"""Localization of tracked frames against a finished model: the frames of a sequence that the
KLT tracker did not make keyframes (and keyframes the mapper left out) get a pose from the
model's points that their tracks reach, with the points left as they are.

    failed = localize_by_tracks(rec, graph, track_ids, opts.mapper, max_error=4.0)
    # rec now holds the localized images and their observations

Each frame: its keypoints whose track is a point of the model (a track's point is the one
its keyframes' observations belong to) are 2D-3D correspondences; PnP-RANSAC on them (the
mapper's threshold and inlier counts, as ``IncrementalMapper.register_next_image``), then a
pose-only refinement (``refine_pose``: Gauss-Newton with Huber weights). The inliers that
reproject within ``max_error`` px become observations of their points. Keeping the points
fixed is what the localization is for: the frames between keyframes add little baseline, and
a bundle adjustment of them all would cost what keyframes saved.
"""

from __future__ import annotations

import numpy as np

from ..geometry import camera_models
from ..geometry.absolute_pose import estimate_pose_ransac, refine_pose
from ..options import MapperOptions
from ..scene.correspondence_graph import CorrespondenceGraph
from ..scene.reconstruction import Image, Reconstruction


def point_of_track(rec: Reconstruction, track_ids: dict[str, np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(sorted track ids, the point row of each) over the model's observations in images
    with track ids; a track observed as two points keeps the first."""
    tracks, rows = [], []
    for im in rec.images.values():
        ids = track_ids.get(im.name)
        if ids is None:
            continue
        sel = np.flatnonzero(rec.obs_image == im.image_id)
        tracks.append(ids[rec.obs_keypoint[sel]])
        rows.append(rec.obs_point[sel])
    if not tracks:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    all_tracks, all_rows = np.concatenate(tracks), np.concatenate(rows)
    unique, first = np.unique(all_tracks, return_index=True)
    return unique, all_rows[first]


def localize_by_tracks(rec: Reconstruction, graph: CorrespondenceGraph,
                       track_ids: dict[str, np.ndarray], options: MapperOptions,
                       max_error: float) -> dict[str, str]:
    """Add to ``rec`` every image of ``track_ids`` that it lacks and that PnP localizes;
    the others, name -> why not."""
    tracks, rows = point_of_track(rec, track_ids)
    failed: dict[str, str] = {}
    new_obs: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
    in_model = {im.name for im in rec.images.values()}
    for i, name in enumerate(graph.names):
        if name in in_model or name not in track_ids:
            continue
        cid = int(graph.image_camera[i])
        if cid not in rec.cameras:
            failed[name] = "its camera is in no image of the model"
            continue
        cam = rec.cameras[cid]
        ids = track_ids[name]
        pos = np.clip(np.searchsorted(tracks, ids), 0, max(len(tracks) - 1, 0))
        kps = np.flatnonzero(tracks[pos] == ids) if len(tracks) else np.zeros(0, np.int64)
        if len(kps) < options.abs_pose_min_inliers:
            failed[name] = f"{len(kps)} of its tracks are points of the model"
            continue
        X = rec.xyz[rows[pos[kps]]]
        xy = graph.keypoints[i][kps]
        y = camera_models.pixel_to_normalized(cam.model, cam.params, xy)
        f = float(camera_models.focal_length(cam.model, cam.params))
        result = estimate_pose_ransac(X, y, options.abs_pose_max_error / f,
                                      options.seed + 7919 * (i + 1))
        if result is None:
            failed[name] = "PnP found no pose"
            continue
        R, t, inliers = result
        if inliers.sum() < options.abs_pose_min_inliers \
                or inliers.mean() < options.abs_pose_min_inlier_ratio:
            failed[name] = f"PnP: {int(inliers.sum())} inliers of {len(kps)}"
            continue
        R, t = refine_pose(R, t, X[inliers], y[inliers], huber=1.0 / f)
        Xc = X @ R.T + t
        front = Xc[:, 2] > 0
        err = np.full(len(X), np.inf)
        err[front] = np.linalg.norm(camera_models.project(cam.model, cam.params, Xc[front])
                                    - xy[front], axis=1)
        keep = np.flatnonzero(inliers & (err <= max_error))
        image_id = graph.image_id(i)
        rec.images[image_id] = Image(image_id, name, cid, R, t, graph.keypoints[i])
        new_obs.append((image_id, rows[pos[kps[keep]]], kps[keep], err[keep]))
    _add_observations(rec, new_obs)
    return failed


def _add_observations(rec: Reconstruction,
                      new_obs: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]) -> None:
    """Append the localized images' observations; each point's mean error takes them in."""
    if not new_obs:
        return
    counts = np.bincount(rec.obs_point, minlength=rec.num_points).astype(np.float64)
    total = rec.errors * counts
    for image_id, point_rows, kps, err in new_obs:
        rec.obs_point = np.concatenate([rec.obs_point, point_rows])
        rec.obs_image = np.concatenate([rec.obs_image,
                                        np.full(len(point_rows), image_id, np.int64)])
        rec.obs_keypoint = np.concatenate([rec.obs_keypoint, kps.astype(np.int64)])
        np.add.at(counts, point_rows, 1.0)
        np.add.at(total, point_rows, err)
    rec.errors = total / np.maximum(counts, 1.0)
