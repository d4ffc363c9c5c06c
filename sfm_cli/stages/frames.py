"""`sfm frames VIDEO -o DIR`: the frames of a video as numbered images, blurred ones dropped;
and the same into ``WS/frames/`` for `sfm run VIDEO` and `sfm track VIDEO`.

    report = run(Path("walk.mp4"), Path("frames"), opts.frames)
    images = images_folder(ws, Path("walk.mp4"), opts)   # ws.frames_dir, made when needed

A frame is written as ``<index>.png`` (its index in the stream, six digits: ``000042.png``),
losslessly, so names sort in time order and say which frame each is; ``frames.json`` beside
them holds each one's presentation time in the video (``TIMES_FILE``: what `sfm export
--format tum` writes as its time). Which frames: see
:mod:`sfm_cli.features.frames` (by index, every frame, ``--num-frames`` or ``--fps``; the
blurred ones dropped by ``--max-blur``). The folder is written under a temporary name and
renamed when complete. In a workspace the frames are made again only when the video (its
path, size and modification time) or the frames options changed (``reports/frames.json``).
"""

from __future__ import annotations

import logging
import re
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import SfmError
from ..features.frames import BLUR_NEIGHBOURS, blur_scores, frame_indices, sharpness
from ..io.files import atomic_path, write_json
from ..io.trajectory import TIMES_FILE
from ..io.video import decode_frames, video_info
from ..options import FramesOptions, Options
from ..workspace import Workspace
from .common import Timer

log = logging.getLogger("sfm_cli")

STAGE = "frames"
FRAME_NAME = re.compile(r"^\d{6,}\.png$")
PNG_COMPRESSION = 1  # zlib level: the fastest; frames are written once and read a few times


def frame_name(index: int) -> str:
    return f"{index:06d}.png"


def _check_output(output: Path) -> None:
    """Refuse to replace a folder that holds anything but frames of an earlier run."""
    if output.exists() and not output.is_dir():
        raise SfmError(f"{output} exists and is not a folder")
    if output.is_dir():
        other = [p.name for p in output.iterdir()
                 if not FRAME_NAME.match(p.name) and p.name != TIMES_FILE]
        if other:
            raise SfmError(f"{output} holds other files than frames ({', '.join(other[:3])}): "
                           f"give an empty or new folder")


def run(video: Path, output: Path, opts: FramesOptions) -> dict[str, Any]:
    """Write the chosen, sharp frames of ``video`` to ``output`` (and their times,
    ``TIMES_FILE``); the report (counts, the frames kept and those dropped with their blur,
    timings)."""
    timer, video, output = Timer(), Path(video), Path(output)
    opts.check()
    _check_output(output)
    with timer("open"):
        info = video_info(video)
    indices = frame_indices(info.frames, info.fps, opts.fps, opts.num_frames)
    if info.frames == 0:  # the container does not tell: every frame, as many as decode
        indices = []
    written: list[int] = []
    values: list[float] = []
    times: dict[int, float] = {}
    with atomic_path(output) as tmp:
        tmp.mkdir()
        with timer("decode"):
            for index, seconds, bgr in decode_frames(video, set(indices) if indices else None):
                times[index] = seconds
                with timer("sharpness"):
                    values.append(sharpness(bgr))
                with timer("write"):
                    if not cv2.imwrite(str(tmp / frame_name(index)), bgr,
                                       [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]):
                        raise SfmError(f"{output}: cannot write {frame_name(index)}")
                written.append(index)
        if len(written) < 2:
            raise SfmError(f"{video}: only {len(written)} frame(s) decode; at least two are "
                           f"needed")
        blur = blur_scores(np.array(values))
        dropped = [i for i, b in zip(written, blur) if b > opts.max_blur]
        for index in dropped:
            (tmp / frame_name(index)).unlink()
        kept = [i for i in written if i not in set(dropped)]
        write_json(tmp / TIMES_FILE, {"video": str(video.resolve()), "fps": info.fps,
                                      "times": {frame_name(i): round(times[i], 6)
                                                for i in kept}})
    if dropped:
        log.info("dropped %d blurred frame(s) of %d (max_blur %.2f)", len(dropped),
                 len(written), opts.max_blur)
    return {
        "video": str(video.resolve()), "output": str(output),
        "video_info": {"frames": info.frames, "fps": info.fps, "width": info.width,
                       "height": info.height},
        "counts": {"frames_in_video": info.frames, "decoded": len(written),
                   "written": len(kept), "blurred_dropped": len(dropped)},
        "frames": [frame_name(i) for i in kept],
        "dropped": {frame_name(i): round(float(b), 4) for i, b in zip(written, blur)
                    if i in set(dropped)},
        "blur_neighbours": BLUR_NEIGHBOURS,
        "timings": timer.seconds,
    }


def _video_identity(video: Path) -> dict[str, Any]:
    st = video.stat()
    return {"video": str(video.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def images_folder(ws: Workspace, images: Path, opts: Options) -> Path:
    """The image folder a stage reads for the ``IMAGES`` argument: the folder itself, or for
    a file (a video) ``ws.frames_dir``, made from it unless it is up to date."""
    images = Path(images)
    if images.is_dir():
        return images
    if not images.exists():
        raise SfmError(f"image folder or video {images} does not exist")
    identity = _video_identity(images)
    try:
        old = ws.read_report(STAGE) or {}
    except SfmError:
        old = {}
    if ws.frames_dir.is_dir() and old.get("identity") == identity \
            and old.get("options") == opts.as_dict(("frames",)):
        log.info("the frames of %s are up to date: %s", images, ws.frames_dir)
        return ws.frames_dir
    start = time.perf_counter()
    log.info("writing the frames of %s to %s", images, ws.frames_dir)
    report = run(images, ws.frames_dir, opts.frames)
    report.update(identity=identity, options=opts.as_dict(("frames",)),
                  seconds_total=time.perf_counter() - start)
    ws.write_report(STAGE, report)
    return ws.frames_dir
