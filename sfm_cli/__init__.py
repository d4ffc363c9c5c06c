"""sfm-cli: a staged structure-from-motion pipeline with plain files between stages.

Conventions, stated once for the whole package:

- Poses are world-to-camera: ``x_cam = R @ X + t``; the camera centre is ``C = -R.T @ t``.
- Camera models are COLMAP's, with COLMAP's ids, names and parameter order, in one table
  (``sfm_cli.geometry.camera_models.CAMERA_MODELS``). The pipeline projects
  ``SIMPLE_PINHOLE: f, cx, cy``; ``PINHOLE: fx, fy, cx, cy``; ``SIMPLE_RADIAL: f, cx, cy, k``;
  ``RADIAL: f, cx, cy, k1, k2``; ``OPENCV: fx, fy, cx, cy, k1, k2, p1, p2``. COLMAP models
  with COLMAP's other cameras (fisheye, ...) are read and written, and refused where a
  projection is needed.
- Pixel coordinates are COLMAP's: the centre of the top-left pixel is (0.5, 0.5), x to the
  right, y down. OpenCV's keypoints (centre of top-left pixel at (0, 0)) are shifted by +0.5
  once, when they are stored.
- Rotations are 3x3 matrices in memory, quaternions (w, x, y, z) only in COLMAP files.
"""

__version__ = "0.1.0"

# The version of the workspace file layout (features.h5, matches.h5, reports). A workspace
# written with another layout version is refused with a clear error instead of misread.
WORKSPACE_FORMAT_VERSION = 2
