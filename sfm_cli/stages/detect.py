"""Stage `detect`: SIFT keypoints and RootSIFT descriptors of every image -> features.h5.

    report = run(ws, opts, StageContext(images=Path("images")))

The phases, in order (each a part of the report's ``timings``):

- reuse: images whose content hash is unchanged since the last run (with the same detection
  options) are taken from the existing features.h5.
- resume: every image detected is also saved in ``ws.detect_checkpoint_dir`` (one .npz per
  image, see :func:`sfm_cli.io.features.write_checkpoint`, named by image name, content hash
  and detection options), so that a run interrupted by Ctrl-C or a kill resumes: the next run
  takes those images from the checkpoint (``counts.resumed``) exactly as it re-uses unchanged
  ones, and features.h5 has the same content as that of an uninterrupted run. A checkpoint
  file that does not verify is ignored (the image is detected again); the folder is removed
  once features.h5 is in place.
- detect: the other images, in parallel over images (``detect.jobs`` workers), each added to
  features.h5 (``write``) and to its checkpoint (``checkpoint``) as it comes.
- cameras, write: cameras are assigned to images after detection (see
  :func:`sfm_cli.io.features.assign_cameras`), on every run since they depend on the camera
  options only; then features.h5 is finished and put in place.

- EXIF GPS (latitude, longitude, altitude) of each image goes to features.h5 (``gps``, for
  `sfm align --gps` and ``--pairs spatial``); the report counts the images with one.
- masks (``detect.mask_path``, COLMAP's convention): the image ``a/b.jpg`` has the mask
  ``MASKS/a/b.jpg.png`` if that file exists (else it is not masked), of the image's size (an
  error naming the file otherwise); keypoints on its black (0) pixels are dropped after
  detection, as COLMAP drops them (``max_num_features`` counts before the mask). The mask's
  content hash is part of what makes an image's features reusable, and of its checkpoint's
  key; the report counts the keypoints each mask removed (``masked_keypoints_per_image``).
- Unreadable files (not an image, truncated, empty) are skipped with a warning and listed in
  the report's ``skipped_files``; fewer than two usable images is an error.
- Pixels are used as stored (COLMAP's convention): images whose EXIF orientation is not 1 are
  listed in the report's ``exif_orientation`` and named in one warning, not rotated.
- A JPEG at least twice ``max_image_size`` is decoded reduced by 2, 4 or 8 (libjpeg's DCT
  scaling, :func:`sfm_cli.io.images.decode_for_detection`; the report's ``reduced_decoding``),
  so a 12000 x 9000 photo never exists at full resolution in memory; keypoints, width and
  height are still those of the full-resolution file, colours come from the reduced image.

The SIFT itself is :func:`sfm_cli.features.sift.extract`. Images are detected in parallel
(:func:`sfm_cli.stages.common.worker_pool`): by threads when every image is small (SIFT
releases the GIL, and a process would cost more to start than the image to detect), else by
spawned worker processes. Each worker process keeps its freed memory mapped (see
:func:`keep_heap`), which makes its second and later images faster. With ``--executor dask``
(``ctx.executor``) the images go to the Dask workers in chunks instead; their results come
back to this process, which writes features.h5 and the checkpoints as above.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from collections.abc import Iterator
from concurrent.futures import as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import SfmError, raise_if_resource_error
from ..features.sift import detection_options, detector_summary, extract, in_mask
from ..io.features import (
    CameraPrior,
    FeatureFile,
    FeatureWriter,
    ImageFeatures,
    ImageSize,
    assign_cameras,
    checkpoint_key,
    read_checkpoint,
    write_checkpoint,
)
from ..io.files import atomic_path
from ..io.images import (
    Header,
    check_mask_size,
    decode_for_detection,
    file_hash,
    image_header,
    list_images,
    mask_file,
    read_exif,
    read_mask,
)
from ..options import DetectOptions, Options
from ..workspace import Workspace
from .common import (
    DEFAULT_CONTEXT,
    StageContext,
    Timer,
    keep_heap,
    progress_task,
    remove_checkpoints,
    resolve_jobs,
    worker_pool,
)

log = logging.getLogger("sfm_cli")

STAGE = "detect"
TIMINGS = ("list", "hash", "reuse", "resume", "detect", "checkpoint", "cameras", "write")

# Up to this many pixels per image (after the max_image_size limit) detection runs in threads:
# a worker process costs more to spawn and import than a few small images take to detect.
# Above, processes: SIFT's pyramid of a large image is allocated and freed per image, which
# threads of one process cannot keep mapped (slower, and twice the memory).
THREADS_MAX_PIXELS = 1_000_000


# --- detection of one image (in a worker thread or process) ----------------------------
@contextlib.contextmanager
def opencv_threads(count: int) -> Iterator[None]:
    """OpenCV's own thread count set to ``count`` for the block, then restored. SIFT splits
    its pyramid over OpenCV's threads; with one image per worker thread already, that only
    oversubscribes the cores."""
    previous = cv2.getNumThreads()
    cv2.setNumThreads(count)
    try:
        yield
    finally:
        cv2.setNumThreads(previous)


def detected_pixels(header: Header | None, max_image_size: int) -> float:
    """Pixels SIFT sees of an image with this header; 0 when Pillow cannot read the header
    (mostly a file that will be skipped as unreadable)."""
    if header is None:
        return 0.0
    width, height = header[2], header[3]
    scale = min(1.0, max_image_size / max(width, height, 1))
    return width * height * scale * scale


_Task = tuple[str, str, dict[str, Any], int, Header | None, str]  # ..., the mask file or ""


def _detect_task(task: _Task) -> dict[str, Any]:
    """Decode one image file and detect it: its features and EXIF as a dict, or its error."""
    path, name, params, threads, header, mask = task
    if threads > 0:  # a worker process
        cv2.setNumThreads(threads)
        keep_heap()
    t0 = time.perf_counter()
    try:
        data = np.fromfile(path, dtype=np.uint8)
        # the header read from the file, not from data: no copy of a large file's bytes
        dec = decode_for_detection(data, path, int(params["max_image_size"]), header)
    except OSError as err:
        raise_if_resource_error(err)  # too many open files is no reason to skip the image
        return {"name": name, "error": f"{path}: cannot read the file: {err.strerror or err}"}
    except SfmError as err:
        return {"name": name, "error": str(err)}
    del data  # the compressed bytes are not needed during SIFT
    w, h = dec.width, dec.height
    exif = read_exif(Path(path), w, h)
    t1 = time.perf_counter()
    try:
        kp, desc, colors = extract(dec.pixels, params, (w, h), dec.reduction)
    except cv2.error as err:
        return {"name": name, "error": f"{path}: SIFT failed: {err}"}
    masked = 0
    if mask:
        try:
            keep = in_mask(kp, read_mask(Path(mask), w, h))
        except SfmError as err:  # the user's mask file is wrong: not a reason to skip the image
            return {"name": name, "mask_error": str(err)}
        masked = int(len(kp) - keep.sum())
        kp, desc, colors = kp[keep], desc[keep], colors[keep]
    return {"name": name, "width": w, "height": h, "keypoints": kp, "descriptors": desc,
            "colors": colors, "masked_keypoints": masked, "gps": exif.gps,
            "exif_focal": exif.focal_px, "exif_make_model": exif.make_model,
            "exif_orientation": exif.orientation, "decode_reduction": dec.reduction,
            "decode_seconds": t1 - t0, "sift_seconds": time.perf_counter() - t1}


# --- what is written ----------------------------------------------------------------------
class _FeatureSink:
    """features.h5 being written (camera ids are set at the end), and what the report says of
    the images added to it. Results are written as they come: memory stays bounded."""

    def __init__(self, writer: FeatureWriter, timer: Timer):
        self.writer, self.timer = writer, timer
        self.sizes: dict[str, ImageSize] = {}
        self.num_keypoints: dict[str, int] = {}
        self.orientation: dict[str, int] = {}
        self.masked: dict[str, int] = {}  # keypoints removed by each image's mask
        self.gps: list[str] = []  # the images with an EXIF GPS position

    def add(self, im: ImageFeatures) -> None:
        with self.timer("write"):
            self.writer.add(im)
        self.num_keypoints[im.name] = im.num_keypoints
        if im.mask_hash:
            self.masked[im.name] = im.masked_keypoints
        if im.gps is not None:
            self.gps.append(im.name)
        focal = None if math.isnan(im.exif_focal) else im.exif_focal
        self.sizes[im.name] = ImageSize(im.name, im.width, im.height, focal, im.exif_make_model)
        if im.exif_orientation != 1:
            self.orientation[im.name] = im.exif_orientation


@dataclass
class _Detection:
    """How the detect phase ran, and what it could not detect."""

    jobs: int
    workers: str  # "in-process", "threads", "processes" or "dask"
    skipped: list[dict[str, str]] = field(default_factory=list)
    reductions: dict[str, int] = field(default_factory=dict)
    worker_seconds: dict[str, float] = field(default_factory=lambda: {"decode": 0.0,
                                                                       "sift": 0.0})


# --- the phases -----------------------------------------------------------------------------
def _images_dir(ws: Workspace, ctx: StageContext) -> Path:
    """The image folder given, or the one of the previous run."""
    if ctx.images is not None:
        return Path(ctx.images)
    with contextlib.suppress(OSError, ValueError):
        report = ws.read_report(STAGE)
        if report and report.get("images_dir"):
            return Path(report["images_dir"])
    raise SfmError("no image folder given (and no previous `sfm detect` run to take it from)")


def _hash_images(images_dir: Path, names: list[str]
                 ) -> tuple[dict[str, str], list[dict[str, str]]]:
    """Content hashes of the readable files, and the files skipped as unreadable."""
    hashes: dict[str, str] = {}
    skipped: list[dict[str, str]] = []
    for name in names:
        try:
            hashes[name] = file_hash(images_dir / name)
        except SfmError as err:
            skipped.append({"file": name, "reason": str(err)})
            log.warning("skipping %s", err)
    return hashes, skipped


def _hash_masks(mask_dir: Path | None, images_dir: Path, hashes: dict[str, str]
                ) -> dict[str, Path]:
    """The mask file of each image that has one, after checking that it has the image's size
    (SfmError naming it otherwise); none without a mask folder."""
    if mask_dir is None:
        return {}
    masks = {}
    for name in hashes:
        path = mask_file(mask_dir, name)
        if not path.is_file():
            continue  # no mask: the whole image is used, as COLMAP does
        header = image_header(images_dir / name)
        if header is not None:  # an unreadable image is skipped at detection anyway
            check_mask_size(path, header[2], header[3])
        masks[name] = path
    return masks


def _reusable(ws: Workspace, params: dict[str, Any]) -> tuple[FeatureFile | None, str]:
    """The existing features.h5 if its keypoints can be re-used, and why not otherwise."""
    path = ws.features_path
    if not path.exists():
        return None, "no features.h5 yet"
    try:
        ff = FeatureFile(path)
    except SfmError as err:
        return None, f"the existing file is not usable ({err})"
    if ff.detect_options != params:
        ff.close()
        return None, "the detection options changed"
    return ff, ""


def _reuse(ws: Workspace, params: dict[str, Any], hashes: dict[str, str],
           mask_hashes: dict[str, str], sink: _FeatureSink, images_dir: Path
           ) -> tuple[list[str], list[str]]:
    """Add the images of the existing features.h5 whose content is unchanged: (the names
    re-used, those whose stored descriptors are damaged, to be detected again)."""
    old, why_not = _reusable(ws, params)
    if old is None:
        if ws.features_path.exists():
            log.info("re-detecting all images: %s", why_not)
        return [], []
    with old:
        unchanged = []
        for name, digest in hashes.items():
            if name in old:
                try:
                    im = old.image(name, descriptors=False)
                except SfmError as err:  # a damaged image of the old file: detect it
                    log.warning("re-detecting %s: %s", name, err)
                    continue
                if im.content_hash == digest and im.mask_hash == mask_hashes.get(name, ""):
                    unchanged.append(name)
        reused, damaged = [], []
        for name in unchanged:
            try:
                im = old.image(name, descriptors=True)
            except SfmError as err:  # damaged descriptors: detect the image again
                log.warning("re-detecting %s: %s", name, err)
                damaged.append(name)
                continue
            if im.gps is None:  # none, or a file of before GPS: the EXIF says (in ms)
                im.gps = read_exif(images_dir / name, im.width, im.height).gps
            sink.add(im)
            reused.append(name)
    return reused, damaged


def _resume(checkpoints: Path, keys: dict[str, str], hashes: dict[str, str],
            mask_hashes: dict[str, str], sink: _FeatureSink) -> list[str]:
    """Add the images an interrupted run detected, if their checkpoint is intact: the same
    arrays go into features.h5 as if they had just been detected."""
    resumed = []
    for name, key in keys.items():
        path = checkpoints / f"{key}.npz"
        if not path.is_file():
            continue
        im = read_checkpoint(path, key)
        if im is None or im.name != name or im.content_hash != hashes[name] \
                or im.mask_hash != mask_hashes.get(name, ""):
            log.warning("ignoring the damaged checkpoint %s of %s: detecting it again", path,
                        name)
            continue
        sink.add(im)
        resumed.append(name)
    if resumed:
        log.info("resuming an interrupted detect: %d image(s) from %s", len(resumed),
                 checkpoints)
    return resumed


def _detected(tasks: list[_Task], jobs: int, in_threads: bool) -> Iterator[dict[str, Any]]:
    """The results of :func:`_detect_task` for ``tasks``: in order in this process with one
    job, else as the workers finish them. Closing the iterator early (Ctrl-C, an error)
    cancels the queued images and waits for the running ones only."""
    if jobs == 1:
        for task in tasks:
            yield _detect_task(task)
        return
    # (OpenCV's thread count is restored after the pool has joined its threads)
    with opencv_threads(1) if in_threads else contextlib.nullcontext(), \
            worker_pool(jobs, in_threads) as pool:
        futures = {pool.submit(_detect_task, t) for t in tasks}
        try:
            for fut in as_completed(futures):
                # discard: a finished future holds its result (all the descriptors) for as
                # long as it is referenced
                futures.discard(fut)
                yield fut.result()
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _checkpoint(checkpoints: Path, im: ImageFeatures, key: str) -> None:
    """Save one detected image in its checkpoint file (atomically)."""
    checkpoints.mkdir(parents=True, exist_ok=True)
    with atomic_path(checkpoints / f"{key}.npz") as part, open(part, "wb") as f:
        write_checkpoint(f, im, key)


def _detect(images_dir: Path, keys: dict[str, str], hashes: dict[str, str],
            masks: dict[str, tuple[Path, str]], params: dict[str, Any], det: DetectOptions,
            ctx: StageContext, sink: _FeatureSink, checkpoints: Path) -> _Detection:
    """Detect the images of ``keys`` (name -> checkpoint key), adding each to features.h5 and
    to its checkpoint as it comes."""
    headers = {n: image_header(images_dir / n) for n in keys}
    if ctx.executor is not None:
        # Dask workers: one thread each, so one OpenCV thread per image; paths absolute, as
        # the workers may run elsewhere on the shared file system
        detection = _Detection(ctx.executor.workers, "dask")
        tasks = [(str((images_dir / n).resolve()), n, params, 1, headers[n],
                  str(masks[n][0].resolve()) if n in masks else "") for n in keys]
        detected = ctx.executor.map(_detect_task, tasks, ordered=False, largest_chunk=8)
    else:
        jobs = resolve_jobs(det.jobs, len(keys))
        in_threads = jobs > 1 and max(detected_pixels(h, det.max_image_size)
                                      for h in headers.values()) <= THREADS_MAX_PIXELS
        detection = _Detection(jobs, "threads" if in_threads else "processes" if jobs > 1
                               else "in-process")
        # OpenCV threads per worker process; 0: a thread of this process (or this process)
        threads = 0 if in_threads or jobs == 1 else max(1, (os.cpu_count() or 1) // jobs)
        tasks = [(str(images_dir / n), n, params, threads, headers[n],
                  str(masks[n][0]) if n in masks else "") for n in keys]
        detected = _detected(tasks, jobs, in_threads)
    bar = progress_task(ctx.progress, "detect", len(keys))
    with contextlib.closing(detected) as results:
        for r in results:
            bar.advance()
            name = r["name"]
            detection.worker_seconds["decode"] += r.get("decode_seconds", 0.0)
            detection.worker_seconds["sift"] += r.get("sift_seconds", 0.0)
            if "mask_error" in r:
                raise SfmError(r["mask_error"])
            if "error" in r:
                detection.skipped.append({"file": name, "reason": r["error"]})
                log.warning("skipping %s", r["error"])
                continue
            im = ImageFeatures(
                name=name, width=r["width"], height=r["height"], content_hash=hashes[name],
                camera_id=0, keypoints=r["keypoints"], descriptors=r["descriptors"],
                colors=r["colors"], exif_make_model=r["exif_make_model"],
                exif_focal=math.nan if r["exif_focal"] is None else r["exif_focal"],
                exif_orientation=r["exif_orientation"],
                mask_hash=masks[name][1] if name in masks else "",
                masked_keypoints=r["masked_keypoints"], gps=r["gps"])
            if r["decode_reduction"] > 1:
                detection.reductions[name] = r["decode_reduction"]
            sink.add(im)
            # The checkpoint last: once it exists, features.h5's temporary file has the image
            # too, and a kill from here on loses nothing of it.
            with sink.timer("checkpoint"):
                _checkpoint(checkpoints, im, keys[name])
    return detection


def _require_two(images_dir: Path, usable: list[str], files: int,
                 skipped: list[dict[str, str]]) -> None:
    if len(usable) < 2:
        raise SfmError(
            f"{images_dir}: only {len(usable)} usable image(s) of {files} files; at least two "
            f"are needed"
            + (f" (skipped: {', '.join(s['file'] for s in skipped)})" if skipped else ""))


# --- the stage ----------------------------------------------------------------------------
def run(ws: Workspace, opts: Options, ctx: StageContext = DEFAULT_CONTEXT) -> dict[str, Any]:
    """Detect features of the images in ``ctx.images`` (default: the folder of the previous
    run) into ``ws.features_path``: reuse, resume, detect, write."""
    timer, t_start = Timer(), time.perf_counter()
    opts.detect.check()
    opts.camera.check()
    images_dir = _images_dir(ws, ctx)
    params = detection_options(opts.detect)
    checkpoints = ws.detect_checkpoint_dir
    with timer("list"):
        names = list_images(images_dir)
    with timer("hash"):
        hashes, skipped = _hash_images(images_dir, names)
        mask_dir = Path(opts.detect.mask_path) if opts.detect.mask_path else None
        masks = {n: (path, file_hash(path))
                 for n, path in _hash_masks(mask_dir, images_dir, hashes).items()}
        mask_hashes = {n: digest for n, (_, digest) in masks.items()}
    with atomic_path(ws.features_path) as tmp, FeatureWriter(tmp, params) as writer:
        sink = _FeatureSink(writer, timer)
        with timer("reuse"):
            reused, damaged = _reuse(ws, params, hashes, mask_hashes, sink, images_dir)
        with timer("resume"):
            # the damaged re-used images last, as they were found after the others
            left = [n for n in hashes if n not in reused and n not in damaged] + damaged
            keys = {n: checkpoint_key(n, hashes[n], params, mask_hashes.get(n, ""))
                    for n in left}
            resumed = _resume(checkpoints, keys, hashes, mask_hashes, sink)
        with timer("detect"):
            detection = _detect(images_dir, {n: k for n, k in keys.items() if n not in resumed},
                                hashes, masks, params, opts.detect, ctx, sink, checkpoints)
        skipped = sorted(skipped + detection.skipped, key=lambda s: s["file"])
        usable = [n for n in hashes if n in sink.sizes]  # in name order
        _require_two(images_dir, usable, len(names), skipped)
        with timer("cameras"):
            camera_of, cameras = assign_cameras([sink.sizes[n] for n in usable], opts.camera)
        with timer("write"):
            features_hash = writer.finish(cameras, camera_of)
    with timer("write"):  # features.h5 is in place: the checkpoints are not needed any more
        remove_checkpoints(ws.detect_checkpoint_dir)
    _warn_orientation(sink.orientation)
    report = _report(ws, opts, params, images_dir, files=len(names), sink=sink,
                     detection=detection, reused=reused, resumed=resumed, skipped=skipped,
                     cameras=cameras, camera_of=camera_of, features_hash=features_hash)
    report["timings"] = {part: timer.seconds.get(part, 0.0) for part in TIMINGS}
    report["timings_nested"] = timer.nested  # where the writes and checkpoints happened
    report["seconds_total"] = time.perf_counter() - t_start
    report["worker_seconds"] = detection.worker_seconds
    ws.write_report(STAGE, report)
    return report


def _warn_orientation(orientation: dict[str, int]) -> None:
    if orientation:
        log.warning("%d image(s) have an EXIF orientation other than 1 (%s): their pixels are "
                    "used as stored, not rotated (as COLMAP does)", len(orientation),
                    ", ".join(f"{n}: {v}" for n, v in sorted(orientation.items())))


def _report(ws: Workspace, opts: Options, params: dict[str, Any], images_dir: Path, *,
            files: int, sink: _FeatureSink, detection: _Detection, reused: list[str],
            resumed: list[str], skipped: list[dict[str, str]], cameras: dict[int, CameraPrior],
            camera_of: dict[str, int], features_hash: str) -> dict[str, Any]:
    """The stage's report but its times."""
    images = len(sink.sizes)
    return {
        "images_dir": str(images_dir.resolve()),
        "features_path": str(ws.features_path),
        "features_hash": features_hash,
        "jobs": detection.jobs,
        "workers": detection.workers,
        "options": opts.as_dict(("camera", "detect")),
        "detector": detector_summary(params),
        "counts": {
            "files": files,
            "images": images,
            "new": images - len(reused) - len(resumed),
            "reused": len(reused),
            "resumed": len(resumed),
            "skipped": len(skipped),
            **_keypoint_counts(np.array(list(sink.num_keypoints.values()), dtype=np.int64)),
            "cameras": len(cameras),
            "masked_images": len(sink.masked),
            "keypoints_masked": sum(sink.masked.values()),
            "gps_images": len(sink.gps),
        },
        "cameras": [_camera_summary(cam, camera_of) for cam in cameras.values()],
        "keypoints_per_image": sink.num_keypoints,
        # keypoints each mask removed (images with a mask only); keypoints_per_image is after
        "masked_keypoints_per_image": dict(sorted(sink.masked.items())),
        "exif_orientation": dict(sorted(sink.orientation.items())),
        "reduced_decoding": dict(sorted(detection.reductions.items())),
        "skipped_files": skipped,
    }


def _keypoint_counts(counts: np.ndarray) -> dict[str, Any]:
    """The report's keypoint statistics over the images."""
    return {"keypoints_total": int(counts.sum()),
            "keypoints_mean": float(counts.mean()) if len(counts) else 0.0,
            "keypoints_min": int(counts.min()) if len(counts) else 0,
            "keypoints_max": int(counts.max()) if len(counts) else 0,
            "images_without_keypoints": int((counts == 0).sum())}


def _camera_summary(cam: CameraPrior, camera_of: dict[str, int]) -> dict[str, Any]:
    return {"camera_id": cam.camera_id, "model": cam.model, "width": cam.width,
            "height": cam.height, "params": [float(p) for p in cam.params],
            "prior_source": cam.prior_source, "known": cam.known,
            "num_images": sum(1 for c in camera_of.values() if c == cam.camera_id)}
