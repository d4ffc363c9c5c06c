"""Statistics of a reconstruction, computed from the model itself (not from its files)."""

from __future__ import annotations

import math

import numpy as np

from ..geometry.camera_models import project
from .reconstruction import Reconstruction


def observation_errors(rec: Reconstruction) -> np.ndarray:
    """Pixel reprojection error of every observation (inf behind the camera)."""
    err = np.full(rec.num_observations, np.inf)
    by_image = rec.observations_by_image()
    for image_id, im in rec.images.items():
        sel = by_image.get(image_id)
        if sel is None:
            continue
        Xc = rec.xyz[rec.obs_point[sel]] @ im.R.T + im.t
        front = Xc[:, 2] > 0
        cam = rec.cameras[im.camera_id]
        uv = project(cam.model, cam.params, Xc[front])
        err[sel[front]] = np.linalg.norm(uv - im.keypoints[rec.obs_keypoint[sel[front]]], axis=1)
    return err


def mean_reprojection_error(rec: Reconstruction) -> float:
    """Mean pixel error over the observations in front of their camera; NaN if there are none.

    Over observations, so that every residual counts once, as bundle adjustment weighs them;
    COLMAP's ``ComputeMeanReprojectionError`` is the mean over points of their track's mean.
    """
    err = observation_errors(rec)
    err = err[np.isfinite(err)]
    return float(err.mean()) if len(err) else math.nan
