"""Undistortion: the PINHOLE camera that replaces a distorted one, and the pixel maps between
them, as COLMAP's image undistorter computes them (src/colmap/image/undistortion.cc).

    opts = UndistortOptions(max_image_size=2000)
    width, height, pinhole = undistorted_camera("OPENCV", params, 1600, 1200, opts)
    xy_u = undistort_points("OPENCV", params, pinhole, keypoints)          # (N, 2)
    map_x, map_y = warp_maps("OPENCV", params, "PINHOLE", pinhole_at_source, 1600, 1200)
    # cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR): the undistorted image

The undistorted camera keeps the focal lengths and the principal point, then scales the image
size (not the focal length) so that the result holds no blank pixels (``blank_pixels`` 0, the
default) or every source pixel (``blank_pixels`` 1), clamped to [min_scale, max_scale]; then
``max_image_size`` shrinks the whole camera. Pixels are COLMAP's (top-left centre at 0.5, 0.5);
the maps are OpenCV's (centre at 0, 0). Every model that ``camera_models`` projects is
supported, through its ``pixel_to_normalized`` and ``normalized_to_pixel``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera_models import (
    CAMERA_MODELS,
    focal_indices,
    normalized_to_pixel,
    pixel_to_normalized,
    principal_point_indices,
)

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")  # models without distortion
_MAP_CHUNK_PIXELS = 1 << 20  # pixels per block of warp_maps: bounds its temporaries


@dataclass(frozen=True)
class UndistortOptions:
    """COLMAP's ``UndistortCameraOptions``, with its defaults."""

    blank_pixels: float = 0.0  # 0: crop to no blank pixels; 1: keep every source pixel
    min_scale: float = 0.2  # the least and most the image size may change to do so
    max_scale: float = 2.0
    max_image_size: int = -1  # largest side of the undistorted image; <= 0: no limit
    # The region of interest as fractions of the source image: (min_x, min_y, max_x, max_y).
    roi: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0)

    def check(self) -> None:
        """Raise ValueError on values COLMAP refuses."""
        x0, y0, x1, y1 = self.roi
        if not 0.0 <= self.blank_pixels <= 1.0:
            raise ValueError(f"blank_pixels must be in [0, 1], got {self.blank_pixels}")
        if not 0.0 < self.min_scale <= self.max_scale:
            raise ValueError(f"need 0 < min_scale <= max_scale, got {self.min_scale}, "
                             f"{self.max_scale}")
        if not (0.0 <= x0 < x1 <= 1.0 and 0.0 <= y0 < y1 <= 1.0):
            raise ValueError(f"the roi must satisfy 0 <= min < max <= 1, got {self.roi}")

    @property
    def roi_enabled(self) -> bool:
        return tuple(self.roi) != (0.0, 0.0, 1.0, 1.0)


def is_undistorted(model: str, params: np.ndarray) -> bool:
    """Whether the camera has no distortion (COLMAP's IsUndistorted: every extra |p| <= 1e-8;
    a fisheye model never is, its projection is not a pinhole's whatever its parameters)."""
    if model in PINHOLE_MODELS:
        return True
    if CAMERA_MODELS[model].fisheye:
        return False
    extra = np.delete(np.asarray(params, np.float64),
                      list(focal_indices(model)) + list(principal_point_indices(model)))
    return bool(np.all(np.abs(extra) <= 1e-8))


def pinhole_of(model: str, params: np.ndarray) -> np.ndarray:
    """(fx, fy, cx, cy) of a camera, its distortion left out."""
    params = np.asarray(params, np.float64)
    focal, pp = focal_indices(model), principal_point_indices(model)
    return np.array([params[focal[0]], params[focal[-1]], params[pp[0]], params[pp[1]]])


def rescale_pinhole(pinhole: np.ndarray, width: int, height: int, new_width: int,
                    new_height: int) -> np.ndarray:
    """PINHOLE parameters of the same camera at another image size (COLMAP's Rescale)."""
    sx, sy = new_width / width, new_height / height
    fx, fy, cx, cy = pinhole
    return np.array([fx * sx, fy * sy, cx * sx, cy * sy])


def _to_pinhole_pixels(pinhole: np.ndarray, uv: np.ndarray) -> np.ndarray:
    fx, fy, cx, cy = pinhole
    return np.stack([fx * uv[:, 0] + cx, fy * uv[:, 1] + cy], axis=-1)


def undistort_points(model: str, params: np.ndarray, pinhole: np.ndarray, xy: np.ndarray
                     ) -> np.ndarray:
    """Pixels (N, 2) of the distorted camera to pixels of the PINHOLE camera ``pinhole``;
    NaN where the distortion cannot be inverted (past the fold of a strong lens)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if len(xy) == 0:
        return xy.copy()
    out = _to_pinhole_pixels(pinhole, pixel_to_normalized(model, params, xy))
    out[~np.isfinite(out).all(axis=1)] = np.nan
    return out


def _roi_pixels(opts: UndistortOptions, width: int, height: int) -> tuple[int, int, int, int]:
    """The integer region of interest (min_x, min_y, max_x, max_y), never empty."""
    if not opts.roi_enabled:
        return 0, 0, width, height
    x0, y0, x1, y1 = (round(f * s) for f, s in zip(opts.roi, (width, height, width, height)))
    x0, y0 = min(x0, width - 1), min(y0, height - 1)
    return x0, y0, max(x1, x0 + 1), max(y1, y0 + 1)


def _border_extent(model: str, params: np.ndarray, pinhole: np.ndarray, xy: np.ndarray,
                   axis: int) -> tuple[float, float]:
    """Least and largest undistorted coordinate ``axis`` of the border pixels ``xy``."""
    values = undistort_points(model, params, pinhole, xy)[:, axis]
    values = values[np.isfinite(values)]
    if len(values) == 0:
        raise ValueError(f"{model}: no pixel of the image border can be undistorted")
    return float(values.min()), float(values.max())


def undistorted_camera(model: str, params: np.ndarray, width: int, height: int,
                       opts: UndistortOptions | None = None
                       ) -> tuple[int, int, np.ndarray]:
    """The PINHOLE camera (width, height, (fx, fy, cx, cy)) that replaces a distorted one."""
    opts = opts or UndistortOptions()
    opts.check()
    pinhole = pinhole_of(model, params)
    x0, y0, x1, y1 = _roi_pixels(opts, width, height)
    new_w, new_h = x1 - x0, y1 - y0
    pinhole[2:] -= (x0, y0)

    if opts.roi_enabled or model not in PINHOLE_MODELS:
        # Where the borders of the region land once undistorted. COLMAP samples the source
        # image's own left and right columns; we sample the region's, so that a region of
        # interest is what is kept (the same when there is none, the default).
        ys = np.arange(y0, y1) + 0.5
        xs = np.arange(x0, x1) + 0.5
        left_min, left_max = _border_extent(
            model, params, pinhole, np.stack([np.full_like(ys, x0 + 0.5), ys], 1), 0)
        right_min, right_max = _border_extent(
            model, params, pinhole, np.stack([np.full_like(ys, x1 - 0.5), ys], 1), 0)
        top_min, top_max = _border_extent(
            model, params, pinhole, np.stack([xs, np.full_like(xs, y0 + 0.5)], 1), 1)
        bottom_min, bottom_max = _border_extent(
            model, params, pinhole, np.stack([xs, np.full_like(xs, y1 - 0.5)], 1), 1)
        cx, cy = pinhole[2], pinhole[3]
        with np.errstate(divide="ignore"):
            # The scale that keeps every source pixel, and the one that leaves no blank pixel.
            keep_x = min(cx / (cx - left_min), (new_w - 0.5 - cx) / (right_max - cx))
            keep_y = min(cy / (cy - top_min), (new_h - 0.5 - cy) / (bottom_max - cy))
            full_x = max(cx / (cx - left_max), (new_w - 0.5 - cx) / (right_min - cx))
            full_y = max(cy / (cy - top_max), (new_h - 0.5 - cy) / (bottom_min - cy))
        b = opts.blank_pixels
        scale_x = np.clip(1.0 / (keep_x * b + full_x * (1.0 - b)), opts.min_scale, opts.max_scale)
        scale_y = np.clip(1.0 / (keep_y * b + full_y * (1.0 - b)), opts.min_scale, opts.max_scale)
        old_w, old_h = new_w, new_h
        new_w, new_h = int(max(1.0, scale_x * old_w)), int(max(1.0, scale_y * old_h))
        # The image grows or shrinks around the same focal length: only the principal point
        # follows the new size.
        pinhole[2] *= new_w / old_w
        pinhole[3] *= new_h / old_h

    if opts.max_image_size > 0:
        scale = min(opts.max_image_size / new_w, opts.max_image_size / new_h)
        if scale < 1.0:
            w, h = round(scale * new_w), round(scale * new_h)
            pinhole = rescale_pinhole(pinhole, new_w, new_h, w, h)
            new_w, new_h = w, h
    return int(new_w), int(new_h), pinhole


def warp_maps(source_model: str, source_params: np.ndarray, target_model: str,
              target_params: np.ndarray, width: int, height: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap's maps (height, width) float32 that resample an image of the source camera
    into the target camera of size (width, height): each target pixel's ray, projected into
    the source. Rays the source cannot image map to -1 (outside: blank)."""
    map_x = np.empty((height, width), np.float32)
    map_y = np.empty((height, width), np.float32)
    rows_per_block = max(1, _MAP_CHUNK_PIXELS // max(width, 1))
    xs = np.arange(width, dtype=np.float64) + 0.5
    for start in range(0, height, rows_per_block):
        ys = np.arange(start, min(height, start + rows_per_block), dtype=np.float64) + 0.5
        grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            uv = pixel_to_normalized(target_model, target_params, grid)
            src = normalized_to_pixel(source_model, source_params, uv) - 0.5
        src[~np.isfinite(src).all(axis=1)] = -1.0
        block = slice(start, start + len(ys))
        map_x[block] = src[:, 0].reshape(len(ys), width)
        map_y[block] = src[:, 1].reshape(len(ys), width)
    return map_x, map_y
