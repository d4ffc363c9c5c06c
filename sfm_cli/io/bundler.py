"""Bundler's ``bundle.out`` (v0.3) with its ``list.txt``, and VisualSFM's ``NVM_V3``: writers
and the readers that check them.

Bundler (its manual; COLMAP's ExportBundler writes the same)::

    # Bundle file v0.3
    <num_cameras> <num_points>
    per camera:  f k1 k2 / R (3 rows) / t       camera looks down -z, y up
    per point:   x y z / r g b / n (camera key x y)*n

A point projects as P = R X + t, p = -P / P.z, x = f (1 + k1 |p|^2 + k2 |p|^4) p: COLMAP's
RADIAL model with R's and t's second and third rows negated. Observations are in pixels
relative to the principal point, y up. ``list.txt`` holds the image names, one a line.

NVM (VisualSFM)::

    NVM_V3
    <num_cameras>
    per camera:  name f qw qx qy qz cx cy cz r 0    R as a quaternion, C the camera centre
    <num_points>
    per point:   x y z r g b n (image feature x y)*n

in COLMAP's camera axes (looking down +z, y down), observations in pixels relative to the
principal point. VisualSFM's lens model undistorts the measurement: an observation m projects
as f X/Z = m (1 + r |m|^2) (r in 1/pixel^2). Our models distort the projection instead, so r
is the least-squares fit of that model to the camera's distortion over the image.

Neither format has a principal point (readers put it at the image centre) nor tangential
distortion: cameras with tangential distortion are refused (`sfm undistort` them first), and
two focal lengths are written as their mean, as COLMAP does.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import SfmError
from ..geometry.camera_models import (
    CAMERA_MODELS,
    PROJECTED_MODELS,
    focal_length,
    opencv_distortion,
    pixel_to_normalized,
    principal_point_indices,
)
from ..geometry.rotation import quaternion_to_rotmat, rotmat_to_quaternion
from ..scene.reconstruction import Camera, Reconstruction
from .files import atomic_path

_FLIP = np.diag([1.0, -1.0, -1.0])  # COLMAP's camera axes to Bundler's


@dataclass
class ViewSet:
    """What a Bundler or NVM file holds, as the file stores it (each in its own camera axes and
    image axes): per camera (in file order) its image name, focal length, distortion and
    world-to-camera R, t; per point its position and colour; per observation (point row,
    camera index, key index, x, y)."""

    names: list[str]
    focal: np.ndarray  # (C,)
    distortion: np.ndarray  # (C, 2): Bundler's k1, k2; NVM's r and 0
    R: np.ndarray  # (C, 3, 3)
    t: np.ndarray  # (C, 3)
    xyz: np.ndarray  # (P, 3)
    rgb: np.ndarray  # (P, 3) uint8
    obs_point: np.ndarray  # (O,)
    obs_camera: np.ndarray  # (O,)
    obs_key: np.ndarray  # (O,)
    obs_xy: np.ndarray  # (O, 2)


def _radial(cam: Camera) -> tuple[float, float]:
    """COLMAP's k1, k2 of a camera with radial distortion only; SfmError otherwise."""
    if cam.model not in PROJECTED_MODELS or not CAMERA_MODELS[cam.model].opencv_compatible:
        raise SfmError(f"camera {cam.camera_id}: {cam.model} cannot be written to Bundler or "
                       "NVM files; run `sfm undistort` and export its model (--model DIR/sparse)")
    k1, k2, p1, p2 = opencv_distortion(cam.model, cam.params)
    if p1 or p2:
        raise SfmError(f"camera {cam.camera_id}: {cam.model} has tangential distortion, which "
                       "Bundler and NVM cannot hold; run `sfm undistort` and export its model "
                       "(--model DIR/sparse)")
    return float(k1), float(k2)


def _principal_point(cam: Camera) -> np.ndarray:
    return cam.params[list(principal_point_indices(cam.model))]


def _fmt(values) -> str:
    return " ".join(repr(float(v)) for v in np.ravel(values))


def _ordered(rec: Reconstruction) -> tuple[list[int], dict[int, int]]:
    ids = sorted(rec.images)
    return ids, {iid: k for k, iid in enumerate(ids)}


def _observations(rec: Reconstruction, index: dict[int, int]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Observations sorted by point: point rows, camera indices, key indices, pixel offsets
    from the principal point (COLMAP's axes)."""
    order = np.lexsort((rec.obs_keypoint, rec.obs_image, rec.obs_point))
    point, image, key = rec.obs_point[order], rec.obs_image[order], rec.obs_keypoint[order]
    xy = np.empty((len(order), 2))
    for iid in np.unique(image).tolist():
        sel = image == iid
        im = rec.images[iid]
        xy[sel] = im.keypoints[key[sel]] - _principal_point(rec.cameras[im.camera_id])
    camera = np.array([index[i] for i in image.tolist()], np.int64)
    return point, camera, key, xy


def _point_lines(rec: Reconstruction, point: np.ndarray, camera: np.ndarray, key: np.ndarray,
                 xy: np.ndarray, separator: str) -> list[str]:
    starts = np.searchsorted(point, np.arange(rec.num_points + 1))
    lines = []
    for p in range(rec.num_points):
        s, e = starts[p], starts[p + 1]
        views = " ".join(f"{c} {k} {x!r} {y!r}" for c, k, (x, y) in
                         zip(camera[s:e].tolist(), key[s:e].tolist(), xy[s:e].tolist()))
        rgb = " ".join(map(str, rec.rgb[p].tolist()))
        lines.append(f"{_fmt(rec.xyz[p])}{separator}{rgb}{separator}{e - s} {views}".rstrip())
    return lines


def write_bundler(rec: Reconstruction, bundle_path: Path, list_path: Path) -> None:
    """``bundle.out`` and ``list.txt`` of the model (registered images, in id order)."""
    ids, index = _ordered(rec)
    lines = ["# Bundle file v0.3", f"{len(ids)} {rec.num_points}"]
    for iid in ids:
        im = rec.images[iid]
        cam = rec.cameras[im.camera_id]
        k1, k2 = _radial(cam)
        lines.append(_fmt([focal_length(cam.model, cam.params), k1, k2]))
        lines += [_fmt(row) for row in _FLIP @ im.R]
        lines.append(_fmt(_FLIP @ im.t))
    point, camera, key, xy = _observations(rec, index)
    lines += _point_lines(rec, point, camera, key, xy * [1.0, -1.0], "\n")
    with atomic_path(Path(bundle_path)) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    with atomic_path(Path(list_path)) as tmp:
        tmp.write_text("".join(f"{rec.images[i].name}\n" for i in ids))


def nvm_radial(cam: Camera) -> float:
    """VisualSFM's r (1/pixel^2) closest to the camera's radial distortion: the least-squares
    fit of u = m (1 + r |m|^2) (m distorted, u undistorted, both in pixels from the principal
    point) over a grid of the image's pixels."""
    if not any(_radial(cam)):
        return 0.0
    xs = np.linspace(0.5, cam.width - 0.5, 33)
    ys = np.linspace(0.5, cam.height - 0.5, 33)
    pixels = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    f = focal_length(cam.model, cam.params)
    undistorted = f * pixel_to_normalized(cam.model, cam.params, pixels)
    m = pixels - _principal_point(cam)
    ok = np.isfinite(undistorted).all(axis=1)
    m, undistorted = m[ok], undistorted[ok]
    basis = (m * (m ** 2).sum(axis=1, keepdims=True)).ravel()
    return float(basis @ (undistorted - m).ravel() / (basis @ basis))


def write_nvm(rec: Reconstruction, path: Path) -> None:
    """An ``NVM_V3`` file of the model (one model, registered images in id order)."""
    ids, index = _ordered(rec)
    lines = ["NVM_V3", "", str(len(ids))]
    for iid in ids:
        im = rec.images[iid]
        cam = rec.cameras[im.camera_id]
        values = [focal_length(cam.model, cam.params), *rotmat_to_quaternion(im.R), *im.center,
                  nvm_radial(cam)]
        lines.append(f"{im.name} {_fmt(values)} 0")
    lines += ["", str(rec.num_points)]
    lines += _point_lines(rec, *_observations(rec, index), " ")
    with atomic_path(Path(path)) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


# --- reading ----------------------------------------------------------------------------------
def _views(rows: list[list[str]], start: int, num_points: int, per_point: int
           ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Points of ``per_point`` lines each (position, colour, views or all on one line)."""
    xyz, rgb, views = [], [], []
    for p in range(num_points):
        fields = sum(rows[start + per_point * p:start + per_point * (p + 1)], [])
        xyz.append([float(v) for v in fields[:3]])
        rgb.append([int(v) for v in fields[3:6]])
        n = int(fields[6])
        views.append(np.array(fields[7:7 + 4 * n], np.float64).reshape(n, 4))
    return np.array(xyz).reshape(-1, 3), np.array(rgb, np.uint8).reshape(-1, 3), views


def _view_set(names, focal, distortion, R, t, xyz, rgb, views) -> ViewSet:
    flat = np.concatenate([np.zeros((0, 4)), *views])
    return ViewSet(names, np.array(focal), np.array(distortion).reshape(-1, 2),
                   np.array(R).reshape(-1, 3, 3), np.array(t).reshape(-1, 3), xyz, rgb,
                   np.repeat(np.arange(len(views)), [len(v) for v in views]),
                   flat[:, 0].astype(np.int64), flat[:, 1].astype(np.int64), flat[:, 2:])


def read_bundler(bundle_path: Path, list_path: Path) -> ViewSet:
    """A bundle.out and its list.txt."""
    try:
        rows = [line.split() for line in Path(bundle_path).read_text().splitlines()
                if line.strip() and not line.startswith("#")]
        names = [line.split()[0] for line in Path(list_path).read_text().splitlines()
                 if line.strip()]
        num_cameras, num_points = map(int, rows[0])
        cams = [np.array(rows[1 + 5 * c:6 + 5 * c], np.float64) for c in range(num_cameras)]
        xyz, rgb, views = _views(rows, 1 + 5 * num_cameras, num_points, 3)
    except (OSError, ValueError, IndexError) as err:
        raise SfmError(f"{bundle_path}: not a Bundler v0.3 file ({err})") from err
    return _view_set(names[:num_cameras], [c[0, 0] for c in cams], [c[0, 1:3] for c in cams],
                     [c[1:4] for c in cams], [c[4] for c in cams], xyz, rgb, views)


def read_nvm(path: Path) -> ViewSet:
    """The first model of an NVM_V3 file."""
    try:
        rows = [line.split() for line in Path(path).read_text().splitlines() if line.strip()]
        if rows[0][0] != "NVM_V3":
            raise ValueError("no NVM_V3 header")
        num_cameras = int(rows[1][0])
        cams = rows[2:2 + num_cameras]
        values = np.array([c[1:11] for c in cams], np.float64).reshape(-1, 10)
        num_points = int(rows[2 + num_cameras][0])
        xyz, rgb, views = _views(rows, 3 + num_cameras, num_points, 1)
    except (OSError, ValueError, IndexError) as err:
        raise SfmError(f"{path}: not an NVM_V3 file ({err})") from err
    R = np.array([quaternion_to_rotmat(q) for q in values[:, 1:5]]).reshape(-1, 3, 3)
    t = -np.einsum("nij,nj->ni", R, values[:, 5:8])
    return _view_set([c[0] for c in cams], values[:, 0],
                     np.column_stack([values[:, 8], np.zeros(len(values))]), R, t, xyz, rgb,
                     views)
