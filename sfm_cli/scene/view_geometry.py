"""Where the cameras of a reconstruction look: frusta, the scene's size and a viewing frame.

    names, centers, corners = camera_frusta(rec)     # corners (N, 4, 3) at 4 % of the scene
    basis = view_basis(rec)                          # rows (e1, e2, up) for a top/side view

Shared by ``sfm report`` (matplotlib figures) and ``sfm view`` (open3d).
"""

from __future__ import annotations

import numpy as np

from ..geometry.camera_models import pixel_to_normalized
from .reconstruction import Camera, Reconstruction


def _image_corner_rays(cam: Camera) -> np.ndarray:
    """Normalized (x/z, y/z) directions of the 4 image corners (4, 2), clockwise from top-left."""
    w, h = float(cam.width), float(cam.height)
    corners = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
    try:
        rays = pixel_to_normalized(cam.model, cam.params, corners)
        if np.all(np.isfinite(rays)):
            return rays
    except ValueError:  # a model camera_models does not know (fisheye, ...): a plain pinhole
        pass
    f = float(cam.params[0]) if len(cam.params) and cam.params[0] > 0 else 1.2 * max(w, h)
    return (corners - [w / 2, h / 2]) / f


def scene_scale(rec: Reconstruction) -> float:
    """A robust size of the scene: the diagonal of the 2-98 % box of points and camera centres."""
    centers = np.array([im.center for im in rec.images.values()]).reshape(-1, 3)
    xyz = np.concatenate([rec.xyz, centers])
    if len(xyz) < 2:
        return 1.0
    lo, hi = np.percentile(xyz, [2, 98], axis=0)
    size = float(np.linalg.norm(hi - lo))
    return size if size > 0 else 1.0


def camera_frusta(rec: Reconstruction, depth: float | None = None
                  ) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Names (sorted), centres (N, 3) and image corners (N, 4, 3) in world coordinates.

    The corners are the image corners back-projected to ``depth`` (default 4 % of the scene).
    """
    depth = 0.04 * scene_scale(rec) if depth is None else depth
    images = sorted(rec.images.values(), key=lambda im: im.name)
    centers = np.zeros((len(images), 3))
    corners = np.zeros((len(images), 4, 3))
    for i, im in enumerate(images):
        rays = np.c_[_image_corner_rays(rec.cameras[im.camera_id]), np.ones(4)]
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        centers[i] = im.center
        corners[i] = im.center + depth * rays @ im.R  # camera-frame rays to world: R.T @ ray
    return [im.name for im in images], centers, corners


def up_axis(rec: Reconstruction) -> np.ndarray:
    """The world direction of "up": the mean image-up (-y) axis of the cameras.

    Falls back to the normal of the points' best-fit plane, then to +z.
    """
    if rec.images:
        up = -np.mean([im.R[1] for im in rec.images.values()], axis=0)  # R[1] = R.T @ e_y
        if np.linalg.norm(up) > 0.2:
            return up / np.linalg.norm(up)
    if rec.num_points >= 3:
        _, _, vt = np.linalg.svd(rec.xyz - rec.xyz.mean(axis=0), full_matrices=False)
        return vt[2]
    return np.array([0.0, 0.0, 1.0])


def view_basis(rec: Reconstruction) -> np.ndarray:
    """Rows (e1, e2, up), right-handed: e1 is the main horizontal direction of the scene."""
    up = up_axis(rec)
    pts = np.concatenate([rec.xyz, [im.center for im in rec.images.values()]]).reshape(-1, 3)
    flat = pts - pts.mean(axis=0) if len(pts) else np.zeros((0, 3))
    flat = flat - np.outer(flat @ up, up)
    e1 = np.linalg.svd(flat, full_matrices=False)[2][0] if len(flat) >= 2 else np.zeros(3)
    e1 = e1 - (e1 @ up) * up
    if np.linalg.norm(e1) < 1e-9:  # no horizontal spread: any direction orthogonal to up
        e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1), up])
