"""Video files: what a container says of itself, and its frames decoded in order.

    info = video_info(Path("walk.mp4"))          # VideoInfo(frames=300, fps=30.0, 1920, 1080)
    for index, seconds, bgr in decode_frames(path, {0, 15, 30}):
        ...

Decoding is OpenCV's FFmpeg backend (``cv2.VideoCapture(path, cv2.CAP_FFMPEG)``, part of the
opencv-python wheels), so no further dependency is needed. Frames are read one after the other
from the start (``grab`` skips a frame without converting it): a seek would land on the
keyframe before the asked frame in some containers, so frame ``i`` is always the ``i``-th frame
the decoder delivers, the same on every run. Its time is the decoder's presentation time
(``CAP_PROP_POS_MSEC``), which a variable frame rate (phones record so) keeps where the
index over the nominal rate would not.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import SfmError

VIDEO_EXTENSIONS = frozenset({".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm", ".mpg",
                              ".mpeg", ".wmv", ".flv", ".3gp", ".mts", ".m2ts", ".ts"})


@dataclass(frozen=True)
class VideoInfo:
    """What the container says: its frame count (0 when it does not tell), frame rate (0 when
    it does not tell) and frame size."""

    frames: int
    fps: float
    width: int
    height: int


def has_video_extension(path: Path) -> bool:
    return Path(path).suffix.lower() in VIDEO_EXTENSIONS


def _open(path: Path) -> cv2.VideoCapture:
    """The capture of ``path``, or an SfmError naming the file when FFmpeg cannot decode it."""
    path = Path(path)
    if not path.is_file():
        raise SfmError(f"video {path} does not exist (or is not a file)")
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        cap.release()
        raise SfmError(f"{path}: not a video OpenCV's FFmpeg backend can decode (truncated, or "
                       f"another kind of file)")
    return cap


def video_info(path: Path) -> VideoInfo:
    """The container's frame count, frame rate and size; SfmError if no frame decodes."""
    cap = _open(path)
    try:
        ok, frame = cap.read()
        if not ok or frame is None:
            raise SfmError(f"{path}: not a video, or no frame of it decodes")
        frames = int(max(0, round(cap.get(cv2.CAP_PROP_FRAME_COUNT))))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        return VideoInfo(frames, fps if np.isfinite(fps) and fps > 0 else 0.0,
                         int(frame.shape[1]), int(frame.shape[0]))
    finally:
        cap.release()


def decode_frames(path: Path, wanted: set[int] | None = None
                  ) -> Iterator[tuple[int, float, np.ndarray]]:
    """(index, presentation time in seconds, BGR uint8 frame) of the frames whose index is in
    ``wanted`` (all if None), in order; stops at the end of the stream (which may come
    before the container's count)."""
    cap = _open(path)
    try:
        last = max(wanted) if wanted else None
        index = 0
        while last is None or index <= last:
            if wanted is None or index in wanted:
                ok, frame = cap.read()
                if not ok or frame is None:
                    return
                yield index, cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0, frame
            elif not cap.grab():
                return
            index += 1
    finally:
        cap.release()
