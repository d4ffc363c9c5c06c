"""nerfstudio's ``transforms.json``, as ``ns-process-data`` writes it from a COLMAP model
(nerfstudio/process_data/colmap_utils.py, ``colmap_to_json``):

    {"w", "h", "fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2", "camera_model",  # one camera
     "frames": [{"file_path": "images/<name>", "transform_matrix": 4x4, "colmap_im_id": id,
                 (the camera's fields here instead when there are several cameras)}, ...],
     "applied_transform": 3x4, "ply_file_path": "sparse_pc.ply"}

``transform_matrix`` is camera-to-world in OpenGL's camera axes (x right, y up, looking down
-z): COLMAP's ``inverse([R t])`` with its y and z columns negated, then nerfstudio's world
change ``applied_transform`` (world y and z swapped, then z negated, so that COLMAP's usual
"y down" becomes "z up"). The point cloud ``sparse_pc.ply`` is written in that world too.

    data = transforms(rec)           # the dict above
    A = applied_transform()          # (3, 4)
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import SfmError
from ..geometry.camera_models import CAMERA_MODELS
from ..scene.reconstruction import Camera, Reconstruction

PLY_NAME = "sparse_pc.ply"
IMAGES_FOLDER = "images"

# nerfstudio's camera models and which COLMAP models they hold: the OpenCV one (radial k1, k2
# and tangential p1, p2) and the fisheye one (k1..k4 of the angle).
_PERSPECTIVE = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
_FISHEYE = ("OPENCV_FISHEYE", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE")


def applied_transform() -> np.ndarray:
    """nerfstudio's change of world axes, (3, 4): x' = x, y' = z, z' = -y."""
    return np.eye(4)[[0, 2, 1]][:, :4] * np.array([[1.0], [1.0], [-1.0]])


def camera_fields(cam: Camera) -> dict[str, Any]:
    """The intrinsics of one camera under nerfstudio's names."""
    if cam.model not in _PERSPECTIVE + _FISHEYE:
        raise SfmError(f"camera {cam.camera_id}: nerfstudio has no camera model for "
                       f"{cam.model}; run `sfm undistort` and export its model "
                       "(--model DIR/sparse)")
    layout = CAMERA_MODELS[cam.model]
    values = dict(zip(layout.param_names, cam.params.tolist()))
    fx, fy = cam.params[layout.focal[0]], cam.params[layout.focal[-1]]
    cx, cy = cam.params[list(layout.principal_point)]
    out: dict[str, Any] = {"w": int(cam.width), "h": int(cam.height), "fl_x": float(fx),
                           "fl_y": float(fy), "cx": float(cx), "cy": float(cy)}
    if cam.model in _PERSPECTIVE:
        names = ("k1", "k2", "p1", "p2")
        values.setdefault("k1", values.get("k", 0.0))
        out["camera_model"] = "OPENCV"
    else:
        names = ("k1", "k2", "k3", "k4")
        values.setdefault("k1", values.get("k", 0.0))
        out["camera_model"] = "OPENCV_FISHEYE"
    out.update({name: float(values.get(name, 0.0)) for name in names})
    return out


def camera_to_world_opengl(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 4x4 camera-to-world matrix in nerfstudio's world and OpenGL camera axes."""
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ t
    c2w[:3, 1:3] *= -1  # OpenCV camera axes (y down, z forward) to OpenGL's
    c2w[:3] = applied_transform()[:, :3] @ c2w[:3]
    return c2w


def transforms(rec: Reconstruction, ply_name: str = PLY_NAME) -> dict[str, Any]:
    """transforms.json of the model: one camera's intrinsics at the top, several per frame."""
    cameras = {im.camera_id for im in rec.images.values()}
    single = len(cameras) == 1
    out: dict[str, Any] = camera_fields(rec.cameras[next(iter(cameras))]) if single else {}
    frames = []
    for iid in sorted(rec.images):
        im = rec.images[iid]
        frame: dict[str, Any] = {"file_path": f"{IMAGES_FOLDER}/{im.name}",
                                 "transform_matrix": camera_to_world_opengl(im.R, im.t).tolist(),
                                 "colmap_im_id": int(iid)}
        if not single:
            frame.update(camera_fields(rec.cameras[im.camera_id]))
        frames.append(frame)
    out["frames"] = frames
    out["applied_transform"] = applied_transform().tolist()
    out["ply_file_path"] = ply_name
    return out


def points_in_nerfstudio_world(xyz: np.ndarray) -> np.ndarray:
    """The model's points in the world of ``transform_matrix`` (for sparse_pc.ply)."""
    A = applied_transform()
    return np.asarray(xyz, np.float64) @ A[:, :3].T + A[:, 3]
