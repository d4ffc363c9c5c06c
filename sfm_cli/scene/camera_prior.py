"""A camera as the pipeline knows it before any pose: its model, size, parameters, where they
came from, and whether the user gave them (known: kept fixed) or they are a prior to refine.

    cam = CameraPrior(1, "SIMPLE_RADIAL", 640, 480, [720.0, 320.0, 240.0, 0.0], "default", False)
    cam.focal, cam.principal_point, cam.calibration_matrix(), cam.distortion()
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import camera_models

# Where a camera's parameters came from, in the order they are preferred.
PRIOR_SOURCES = ("camera_params", "intrinsics_file", "exif", "default")


@dataclass
class CameraPrior:
    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray  # float64, COLMAP order
    prior_source: str
    known: bool

    def __post_init__(self) -> None:
        self.params = np.asarray(self.params, dtype=np.float64).reshape(-1)

    # focal and principal_point index the table directly: matching asks for them on every
    # pair, where building K each time would cost more than the lookup.
    @property
    def focal(self) -> tuple[float, float]:
        """(fx, fy) from the params (f twice for the one-focal models)."""
        focal = camera_models.CAMERA_MODELS[self.model].focal
        return float(self.params[focal[0]]), float(self.params[focal[-1]])

    @property
    def principal_point(self) -> tuple[float, float]:
        cx, cy = camera_models.CAMERA_MODELS[self.model].principal_point
        return float(self.params[cx]), float(self.params[cy])

    def calibration_matrix(self) -> np.ndarray:
        """The 3x3 K of the pinhole part (COLMAP pixel convention)."""
        return camera_models.to_K(self.model, self.params)

    def distortion(self) -> np.ndarray:
        """OpenCV's (k1, k2, p1, p2) of the model: zeros for the pinhole models."""
        return camera_models.opencv_distortion(self.model, self.params)
