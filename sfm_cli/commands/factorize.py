"""`sfm factorize -w WS [--frames A:B] -o MODEL`: an initial model of a sequence by
Tomasi-Kanade factorization, upgraded to the perspective camera by bundle adjustment.

    report = run(ws, opts, "0:10", Path("ws/factorized"))
    # then: sfm register -w WS --input ws/factorized

1. The window: images A..B-1 of the sequence (the images of features.h5 in some track, in
   name order: the keyframes of `sfm track`); without
   ``--frames``, from the first image as long as at least ``MIN_WINDOW_POINTS`` tracks are
   seen in every image of it. The tracks are the mapper's (verified matches of matches.h5,
   from `sfm track` or `sfm match`); only those seen in every image of the window are used.
2. :func:`sfm_cli.geometry.factorization.factorize` on their keypoints in normalised
   coordinates (the camera prior's K): rotations, scales and points under a scaled
   orthographic camera; its reprojection error (in pixels: times the focal length) is the
   report's ``affine_rmse_px``.
3. The perspective upgrade: each camera at depth 1 / scale (the affine scale), then
   :func:`sfm_cli.geometry.bundle_adjustment.bundle_adjust` of poses and points (and of the
   focal length when K is a prior and ``refine_focal``), the first image held and one
   translation coordinate of the second (the gauge). Both solutions of the affine reflection
   are adjusted; the one of lower cost is kept (``perspective_rmse_px``).
4. A COLMAP model of those images, their keypoints as in features.h5 (ids and point2D indices
   as the mapper writes them), so `sfm register --input MODEL` continues from it.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SfmError
from ..geometry import camera_models
from ..geometry.bundle_adjustment import (
    BAOptions,
    BAProblem,
    bundle_adjust,
    reprojection_errors,
)
from ..geometry.factorization import (
    MIN_FRAMES,
    DegenerateInput,
    Factorization,
    factorize,
    mirrored,
    perspective_poses,
)
from ..geometry.triangulation import point_depths, refine_points, triangulate_dlt
from ..io.colmap_model import write_model
from ..options import Options
from ..scene.correspondence_graph import CorrespondenceGraph, load_correspondence_graph
from ..scene.reconstruction import Camera, Image, Reconstruction
from ..workspace import Workspace

MIN_WINDOW_POINTS = 50  # the default window grows while this many tracks are in all of it
STAGE = "factorize"


def parse_frames(text: str, num_images: int) -> tuple[int, int]:
    """``A:B`` -> (A, B), Python slice bounds over the images (either may be left out)."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        a = int(parts[0]) if parts[0].strip() else 0
        b = int(parts[1]) if parts[1].strip() else num_images
    except ValueError:
        raise SfmError(f"--frames {text!r}: expected A:B (image indices, B excluded)") from None
    a, b, _ = slice(a, b).indices(num_images)
    if b - a < MIN_FRAMES:
        raise SfmError(f"--frames {text}: {max(0, b - a)} image(s) of {num_images}; "
                       f"factorization needs at least {MIN_FRAMES}")
    return a, b


def sequence(graph: CorrespondenceGraph) -> np.ndarray:
    """The images in some track, in name order: the sequence the windows are cut from (the
    frames of `sfm track` between keyframes have no pairs, hence no tracks)."""
    return np.unique(graph.tracks.elem_image)


def complete_tracks(graph: CorrespondenceGraph, images: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(tracks (P,), keypoint indices (F, P)) of the tracks seen in each of the F images."""
    tr = graph.tracks
    row = np.full(graph.num_images, -1, np.int64)
    row[images] = np.arange(len(images))
    inside = row[tr.elem_image] >= 0
    counts = np.bincount(tr.elem_track[inside], minlength=tr.num_tracks)
    tracks = np.flatnonzero(counts == len(images))
    keypoints = np.full((len(images), len(tracks)), -1, np.int64)
    column = np.full(tr.num_tracks, -1, np.int64)
    column[tracks] = np.arange(len(tracks))
    sel = inside & (column[tr.elem_track] >= 0)
    keypoints[row[tr.elem_image[sel]], column[tr.elem_track[sel]]] = tr.elem_kp[sel]
    return tracks, keypoints


def default_window(graph: CorrespondenceGraph, seq: np.ndarray) -> tuple[int, int]:
    """From the first image of ``seq``, the longest window whose complete tracks number at
    least MIN_WINDOW_POINTS (at least MIN_FRAMES images)."""
    b = min(MIN_FRAMES, len(seq))
    while b < len(seq) and len(complete_tracks(graph, seq[:b + 1])[0]) >= MIN_WINDOW_POINTS:
        b += 1
    return 0, b


def _calibration(graph: CorrespondenceGraph, image: int) -> np.ndarray:
    cam = graph.cameras[int(graph.image_camera[image])]
    return camera_models.to_K(cam.model, cam.params)


def measurements(graph: CorrespondenceGraph, images: np.ndarray, keypoints: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(W in pixels, W normalised by each image's K), both (2F, P)."""
    pixels, normalised = [], []
    for k, row in enumerate(keypoints):
        xy = graph.keypoints[images[k]][row]
        K = _calibration(graph, images[k])
        pixels.append(xy.T)
        normalised.append(np.vstack([(xy[:, 0] - K[0, 2]) / K[0, 0],
                                     (xy[:, 1] - K[1, 2]) / K[1, 1]]))
    return np.vstack(pixels), np.vstack(normalised)


def _initial_points(fac: Factorization, R: np.ndarray, t: np.ndarray, W: np.ndarray
                    ) -> np.ndarray:
    """The points triangulated with the perspective cameras (W normalised), where they come
    out in front of every camera; the affine points elsewhere. The affine depths of points are
    fixed by how much the frames rotate, little along a sequence, while the cameras' depths
    (the affine scales) and offsets are well determined."""
    frames, points = W.shape[0] // 2, W.shape[1]
    obs_point = np.tile(np.arange(points), frames)
    R_obs, t_obs = np.repeat(R, points, axis=0), np.repeat(t, points, axis=0)
    y = W.reshape(frames, 2, points).transpose(0, 2, 1).reshape(-1, 2)
    X = refine_points(triangulate_dlt(obs_point, R_obs, t_obs, y, points), obs_point, R_obs,
                      t_obs, y)
    depth = point_depths(X, obs_point, R_obs, t_obs).reshape(frames, points)
    good = np.all(np.isfinite(X), axis=1) & np.all(depth > 0, axis=0)
    return np.where(good[:, None], X, fac.points)


def _upgrade(graph: CorrespondenceGraph, opts: Options, images: np.ndarray, fac: Factorization,
             W: np.ndarray, W_normalised: np.ndarray) -> tuple[BAProblem, Any]:
    """Bundle adjustment of the perspective cameras initialised from ``fac``."""
    frames, points = W.shape[0] // 2, W.shape[1]
    R, t = perspective_poses(fac)
    X = _initial_points(fac, R, t, W_normalised)
    ids = sorted({int(graph.image_camera[images[k]]) for k in range(frames)})
    cams = [graph.cameras[c] for c in ids]
    refine = []
    for c, cam in zip(ids, cams):
        focal = camera_models.CAMERA_MODELS[cam.model].focal
        free = opts.bundle_adjust.refine_focal and not graph.known_intrinsics[c]
        refine.append(np.array(focal if free else [], np.int64))
    problem = BAProblem(
        camera_models=[c.model for c in cams], camera_params=[c.params.copy() for c in cams],
        image_camera=np.array([ids.index(int(graph.image_camera[images[k]]))
                               for k in range(frames)]),
        R=R, t=t, points=X,
        obs_image=np.repeat(np.arange(frames), points),
        obs_point=np.tile(np.arange(points), frames),
        obs_xy=W.reshape(frames, 2, points).transpose(0, 2, 1).reshape(-1, 2),
        fixed_images=np.arange(frames) == 0, fixed_points=None, refine_params=refine,
        fixed_scale_image=1, fixed_scale_coord=int(np.argmax(np.abs(t[1] - t[0]))))
    summary = bundle_adjust(problem, BAOptions(loss=opts.bundle_adjust.loss,
                                               loss_scale=opts.bundle_adjust.loss_scale,
                                               max_iterations=opts.bundle_adjust.max_iterations))
    return problem, summary


def _model(graph: CorrespondenceGraph, images: np.ndarray, problem: BAProblem,
           keypoints: np.ndarray, errors: np.ndarray) -> Reconstruction:
    """The COLMAP model of the window: image ids and keypoints as the mapper writes them."""
    frames, points = keypoints.shape
    ids = sorted({int(graph.image_camera[images[k]]) for k in range(frames)})
    cameras = {c: Camera(c, graph.cameras[c].model, graph.cameras[c].width,
                         graph.cameras[c].height, problem.camera_params[ids.index(c)])
               for c in ids}
    posed = {graph.image_id(int(i)): Image(graph.image_id(int(i)), graph.names[i],
                                           int(graph.image_camera[i]), problem.R[k],
                                           problem.t[k], graph.keypoints[i])
             for k, i in enumerate(images)}
    rgb = graph.colors[images[0]][keypoints[0]]
    rec = Reconstruction(cameras=cameras, images=posed)
    rec.add_points(problem.points, rgb, errors,
                   obs_point=np.tile(np.arange(points), frames),
                   obs_image=np.repeat([graph.image_id(int(i)) for i in images], points),
                   obs_keypoint=keypoints.reshape(-1))
    return rec


def run(ws: Workspace, opts: Options, frames: str, output: Path, text: bool = False
        ) -> dict[str, Any]:
    """Factorize the window of ``frames`` (default: see :func:`default_window`) and write
    the upgraded model to ``output``; the report."""
    start = time.perf_counter()
    opts.bundle_adjust.check()
    graph = load_correspondence_graph(ws)
    seq = sequence(graph)
    a, b = parse_frames(frames, len(seq)) if frames else default_window(graph, seq)
    images = seq[a:b]
    tracks, keypoints = complete_tracks(graph, images)
    W_px, W = measurements(graph, images, keypoints)
    window = f"{graph.names[images[0]]} .. {graph.names[images[-1]]}"
    try:
        fac = factorize(W)
    except DegenerateInput as err:
        raise SfmError(f"{ws.matches_path}: images {a}:{b} ({window}): {err}") from None
    focal = float(np.mean([_calibration(graph, i)[0, 0] for i in images]))
    upgraded = [_upgrade(graph, opts, images, candidate, W_px, W)
                for candidate in (fac, mirrored(fac))]
    chosen = int(np.argmin([summary.final_cost for _, summary in upgraded]))
    problem, summary = upgraded[chosen]
    per_point = reprojection_errors(problem).reshape(b - a, -1).mean(axis=0)
    rec = _model(graph, images, problem, keypoints, per_point)
    write_model(rec, Path(output), text=text)
    report = {
        "output": str(output), "window": [a, b], "images": [graph.names[i] for i in images],
        "counts": {"frames": b - a, "points": len(tracks),
                   "affine_rmse_px": round(fac.rmse * focal, 4),
                   "perspective_rmse_px": round(summary.final_rmse_px, 4),
                   "reflection": ("as factorized", "mirrored")[chosen]},
        "singular_values": fac.singular_values[:6].tolist(),
        "bundle_adjustment": summary.as_dict(),
        "options": opts.as_dict(("bundle_adjust",)),
        "timings": {"factorize": time.perf_counter() - start},
    }
    ws.write_report(STAGE, report)
    return report

