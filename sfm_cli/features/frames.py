"""Which frames of a video to keep: evenly spaced by index, and not blurred.

    indices = frame_indices(info.frames, info.fps, fps=2.0, num_frames=0)
    keep = sharp_frames(sharpness_values, max_blur=0.5)

Frames are chosen by their index in the stream (from the container's frame count and frame
rate), never by decoding time, so the same video gives the same frames on every run.

Blur: the sharpness of a frame is the variance of its Laplacian (of the gray image), which
motion blur and defocus lower. Sharpness also depends on the scene, so a frame is compared
with its neighbours among the chosen frames (``BLUR_NEIGHBOURS`` on each side), not with a
fixed threshold: its blur is ``1 - sharpness / median(neighbours' sharpness)``, and a frame
whose blur exceeds ``max_blur`` is dropped (0.5: half as sharp as the frames around it).
"""

from __future__ import annotations

import cv2
import numpy as np

BLUR_NEIGHBOURS = 2  # frames on each side whose median sharpness a frame is compared with


def frame_indices(count: int, video_fps: float, fps: float = 0.0, num_frames: int = 0
                  ) -> list[int]:
    """The indices of the frames to take of ``count``: every frame, ``num_frames`` evenly
    spaced (first and last included), or ``fps`` per second of a ``video_fps`` video."""
    if count <= 0:
        return []
    if num_frames > 0:
        if num_frames >= count:
            return list(range(count))
        return sorted({int(round(x)) for x in np.linspace(0, count - 1, num_frames)})
    if fps > 0 and video_fps > 0 and fps < video_fps:
        step = video_fps / fps
        return sorted({int(round(k * step)) for k in range(int(np.floor((count - 1) / step))
                                                           + 1)})
    return list(range(count))


def sharpness(bgr: np.ndarray) -> float:
    """The variance of the Laplacian of the gray image (higher: sharper)."""
    gray = bgr if bgr.ndim == 2 else cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def blur_scores(values: np.ndarray, neighbours: int = BLUR_NEIGHBOURS) -> np.ndarray:
    """Per frame, ``1 - sharpness / median of its neighbours'`` (0 or less: as sharp as them)."""
    v = np.asarray(values, np.float64)
    out = np.zeros(len(v))
    for i in range(len(v)):
        around = np.r_[v[max(0, i - neighbours):i], v[i + 1:i + 1 + neighbours]]
        if len(around):
            ref = float(np.median(around))
            out[i] = 1.0 - v[i] / ref if ref > 0 else 0.0
    return out


def sharp_frames(values: np.ndarray, max_blur: float) -> np.ndarray:
    """Whether to keep each frame: its blur (see :func:`blur_scores`) is at most ``max_blur``."""
    return blur_scores(values) <= max_blur
