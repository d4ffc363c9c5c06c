"""Stage `detect`: SIFT keypoints and RootSIFT descriptors of every image -> features.h5.

    report = run(ws, Path("images"), opts)      # opts: {"camera": CameraOptions, "detect": ...}

- Images whose content hash is unchanged since the last run (with the same detection options)
  are re-used from the existing features.h5; the others are detected, in parallel over images
  (``detect.jobs`` processes), results in input order so that a run is deterministic.
- Every image detected is also saved in ``ws.detect_checkpoint_dir`` (one .npz per image, see
  :func:`sfm_cli.io.features.write_checkpoint`, named by image name, content hash and detection
  options), so that a run interrupted by Ctrl-C or a kill resumes: the next run takes those
  images from the checkpoint (``counts.resumed``) exactly as it re-uses unchanged ones from
  features.h5, and features.h5 has the same content as that of an uninterrupted run. A
  checkpoint file that does not verify is ignored (the image is detected again); the folder
  is removed once features.h5 is in place.
- Unreadable files (not an image, truncated, empty) are skipped with a warning and listed in
  the report's ``skipped_files``; fewer than two usable images is an error.
- Pixels are used as stored (COLMAP's convention): images whose EXIF orientation is not 1 are
  listed in the report's ``exif_orientation`` and named in one warning, not rotated.
- A JPEG at least twice ``max_image_size`` is decoded reduced by 2, 4 or 8 (libjpeg's DCT
  scaling, :func:`sfm_cli.io.images.decode_for_detection`; the report's ``reduced_decoding``),
  so a 12000 x 9000 photo never exists at full resolution in memory; keypoints, width and
  height are still those of the full-resolution file, colours come from the reduced image.
- Cameras are assigned to images after detection (see :func:`sfm_cli.io.features.assign_cameras`);
  they are recomputed on every run since they depend on the camera options only.

SIFT is OpenCV's (``cv2.SIFT_create``), on the gray image resized with INTER_AREA so that its
larger side is at most ``max_image_size`` (OpenCV doubles it internally for the first octave,
as COLMAP does; ``enable_precise_upscale`` is on, otherwise OpenCV's doubling shifts every
keypoint of that octave by a quarter pixel). Thresholds, mapped from COLMAP's (VLFeat's)
definitions:

- COLMAP's ``peak_threshold`` is the minimum |DoG| of an extremum of an image in [0, 1].
  OpenCV rejects an extremum when ``|DoG| * nOctaveLayers < contrastThreshold`` (also in [0, 1]
  units), so ``contrastThreshold = peak_threshold * nOctaveLayers`` (3 layers, as COLMAP's
  octave_resolution): COLMAP's default 0.0066 gives 0.0198 (OpenCV's own default 0.04 finds
  about a quarter as many keypoints: 4339 vs 16247 on a fountain-P11 image at 1536 x 1024).
- ``edge_threshold`` is the same ratio r of principal curvatures in both (default 10).

``max_num_features`` keeps the keypoints of the strongest response (OpenCV's ``nfeatures``, so
descriptors are computed for those only); COLMAP keeps the largest scales instead.

Images are detected in parallel (:func:`worker_pool`): by threads when every image is small
(SIFT releases the GIL, and a process would cost more to start than the image to detect), else
by worker processes started with the "spawn" method (no fork of a process that may hold
OpenCV/BLAS threads): a script that calls ``run`` with jobs > 1 needs the usual
``if __name__ == "__main__":`` guard. Each worker process keeps its freed memory mapped (see
:func:`keep_heap`), which makes the second and later images of a worker ~2x faster.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import os
import shutil
import time
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import SfmError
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
    decode_for_detection,
    file_hash,
    image_header,
    list_images,
    read_exif,
)
from ..options import DetectOptions, Options
from ..workspace import Workspace
from .common import DEFAULT_CONTEXT, StageContext, Timer

log = logging.getLogger("sfm_cli")

STAGE = "detect"
N_OCTAVE_LAYERS = 3
DETECTOR = f"opencv-sift {cv2.__version__} precise-upscale"


# --- progress -----------------------------------------------------------------------------
class _NoProgress:
    def advance(self, n: int = 1) -> None:
        pass


class _RichTask:
    def __init__(self, progress: Any, task: Any):
        self.progress, self.task = progress, task

    def advance(self, n: int = 1) -> None:
        self.progress.advance(self.task, n)


def progress_task(progress: Any, description: str, total: int) -> Any:
    """An object with ``.advance(n=1)``.

    ``progress`` is None, a ``rich.progress.Progress`` (a task is added to it), or a callable
    ``progress(description, total)`` returning such an object.
    """
    if progress is None:
        return _NoProgress()
    if hasattr(progress, "add_task"):
        return _RichTask(progress, progress.add_task(description, total=total))
    handle = progress(description, total)
    return handle if handle is not None else _NoProgress()


def resolve_jobs(jobs: int, tasks: int) -> int:
    jobs = jobs if jobs > 0 else (os.cpu_count() or 1)
    return max(1, min(jobs, tasks))


# Up to this many pixels per image (after the max_image_size limit) detection runs in threads:
# a worker process costs ~0.3 s to spawn and import, more than 16 images of 640 x 480 take
# (templeSparseRing, 2 cores: `sfm detect` 1.54-1.78 s in processes, 1.37-1.46 s in threads).
# Above, processes: SIFT's pyramid of a large image is allocated and freed per image, which
# threads of one process cannot keep mapped (fountain-P11, 3072 x 2048: 9.3 s and 1.5 GB per
# process against 12.9 s and 3.2 GB in threads).
THREADS_MAX_PIXELS = 1_000_000


def worker_pool(jobs: int, threads: bool) -> Executor:
    """``jobs`` worker threads, or ``jobs`` spawned worker processes."""
    if threads:
        return ThreadPoolExecutor(max_workers=jobs)
    return ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))


@contextlib.contextmanager
def opencv_threads(count: int):
    """OpenCV's own thread count set to ``count`` for the block, then restored. SIFT splits
    its pyramid over OpenCV's threads; with one image per worker thread already, that only
    oversubscribes the cores (templeSparseRing, 2 cores: `sfm detect` 5.6 CPU-s with 1,
    6.0 with OpenCV's default of 2)."""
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


# --- detection of one image (in a worker thread or process) ----------------------------
def detection_options(opts: DetectOptions) -> dict[str, Any]:
    """The options the keypoints depend on (stored in features.h5; ``jobs`` is not one)."""
    return {"max_image_size": int(opts.max_image_size),
            "max_num_features": int(opts.max_num_features),
            "peak_threshold": float(opts.peak_threshold),
            "edge_threshold": float(opts.edge_threshold),
            "detector": DETECTOR}


def root_sift(desc: np.ndarray) -> np.ndarray:
    """SIFT (N, 128) float -> RootSIFT uint8 as COLMAP stores it (L1, sqrt, *512, clip 255)."""
    d = np.asarray(desc, dtype=np.float32).reshape(-1, 128)
    d = np.maximum(d, 0)
    d = d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    return np.clip(np.rint(np.sqrt(d) * 512.0), 0, 255).astype(np.uint8)


def detect_array(img: np.ndarray, params: dict[str, Any],
                 full_size: tuple[int, int] | None = None, reduction: int = 1
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SIFT of a decoded image: keypoints (N,4) float32, descriptors (N,128) uint8, colors.

    ``img`` may be the file decoded at 1/``reduction`` of its ``full_size`` (w, h) (see
    :class:`sfm_cli.io.images.DecodedImage`); keypoints are in full-resolution pixels anyway
    and colors are sampled from ``img``.
    """
    h_img, w_img = img.shape[:2]
    w, h = full_size if full_size is not None else (w_img, h_img)
    gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    max_size = int(params["max_image_size"])
    if max(w, h) > max_size:
        # the detection size depends on the full size only, so a reduced decode detects on
        # an image of the same size as a full decode would
        scale = max_size / max(w, h)
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        if size != (w_img, h_img):
            gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    # COLMAP coordinates scale exactly by src/dst for cv2.resize and by r for libjpeg's
    # reduction (ceil(w / r) pixels: w / w_img would be off when r does not divide w)
    sx = reduction * w_img / gray.shape[1]
    sy = reduction * h_img / gray.shape[0]
    n_max = int(params["max_num_features"])
    sift = cv2.SIFT_create(nfeatures=n_max, nOctaveLayers=N_OCTAVE_LAYERS,
                           contrastThreshold=float(params["peak_threshold"]) * N_OCTAVE_LAYERS,
                           edgeThreshold=float(params["edge_threshold"]), sigma=1.6,
                           enable_precise_upscale=True)
    kps, desc = sift.detectAndCompute(gray, None)
    if not kps or desc is None:
        return (np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8),
                np.zeros((0, 3), np.uint8))
    raw = np.array([(k.pt[0], k.pt[1], k.size, k.angle, k.response) for k in kps],
                   dtype=np.float64)
    # strongest first, ties broken by position so that the order never depends on threads
    order = np.lexsort((raw[:, 3], raw[:, 2], raw[:, 1], raw[:, 0], -raw[:, 4]))[:n_max]
    raw, desc = raw[order], desc[order]
    kp = np.empty((len(raw), 4), np.float32)
    kp[:, 0] = (raw[:, 0] + 0.5) * sx  # COLMAP convention, full resolution
    kp[:, 1] = (raw[:, 1] + 0.5) * sy
    kp[:, 2] = raw[:, 2] / 2.0 * (sx + sy) / 2.0  # OpenCV's size is the diameter 2 sigma
    kp[:, 3] = np.deg2rad(raw[:, 3])
    # the pixel of img under the keypoint: x_full / r in img's COLMAP coordinates
    ix = np.clip(np.floor(kp[:, 0] / reduction).astype(np.int64), 0, w_img - 1)
    iy = np.clip(np.floor(kp[:, 1] / reduction).astype(np.int64), 0, h_img - 1)
    colors = img[iy, ix]
    if colors.ndim == 1:
        colors = np.repeat(colors[:, None], 3, axis=1)
    return kp, root_sift(desc), np.ascontiguousarray(colors, dtype=np.uint8)


def keep_heap() -> None:
    """In a worker process: keep freed memory in the heap instead of returning it to the OS.

    SIFT of a 3072x2048 image allocates ~1.5 GB of pyramid buffers; glibc maps and unmaps such
    blocks on every image, and faulting the fresh pages in again costs as much system time as
    the detection itself. With mmap disabled and no trimming the pages stay mapped between
    images (the worker's memory stays at its peak until it exits). No-op outside glibc.
    """
    global _HEAP_KEPT
    if _HEAP_KEPT:
        return
    _HEAP_KEPT = True
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-4, 0)  # M_MMAP_MAX: serve large blocks from the heap
        libc.mallopt(-1, 2**31 - 1)  # M_TRIM_THRESHOLD: never give the heap back
    except (OSError, AttributeError):
        pass


_HEAP_KEPT = False


def _detect_task(task: tuple[str, str, dict[str, Any], int, Header | None]) -> dict[str, Any]:
    path, name, params, threads, header = task
    if threads > 0:  # a worker process
        cv2.setNumThreads(threads)
        keep_heap()
    t0 = time.perf_counter()
    try:
        data = np.fromfile(path, dtype=np.uint8)
        # the header read from the file, not from data: no copy of a large file's bytes
        dec = decode_for_detection(data, path, int(params["max_image_size"]), header)
    except (SfmError, OSError) as err:
        return {"name": name, "error": str(err)}
    del data  # the compressed bytes are not needed during SIFT
    w, h = dec.width, dec.height
    exif = read_exif(Path(path), w, h)
    t1 = time.perf_counter()
    try:
        kp, desc, colors = detect_array(dec.pixels, params, (w, h), dec.reduction)
    except cv2.error as err:
        return {"name": name, "error": f"{path}: SIFT failed: {err}"}
    return {"name": name, "width": w, "height": h, "keypoints": kp, "descriptors": desc,
            "colors": colors, "exif_focal": exif.focal_px, "exif_make_model": exif.make_model,
            "exif_orientation": exif.orientation, "decode_reduction": dec.reduction,
            "decode_seconds": t1 - t0, "sift_seconds": time.perf_counter() - t1}


# --- the stage ----------------------------------------------------------------------------
def _previous_images_dir(ws: Workspace) -> Path | None:
    try:
        report = ws.read_report(STAGE)
    except (OSError, ValueError):
        return None
    if report and report.get("images_dir"):
        return Path(report["images_dir"])
    return None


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


def run(ws: Workspace, opts: Options, ctx: StageContext = DEFAULT_CONTEXT) -> dict[str, Any]:
    """Detect features of the images in ``ctx.images`` (default: the folder of the previous
    run) into ``ws.features_path``."""
    timer = Timer()
    t_start = time.perf_counter()
    det, cam_opts = opts.detect, opts.camera
    det.check()
    cam_opts.check()
    images_dir, progress = ctx.images, ctx.progress
    if images_dir is None:
        images_dir = _previous_images_dir(ws)
        if images_dir is None:
            raise SfmError("no image folder given (and no previous `sfm detect` run to take "
                           "it from)")
    images_dir = Path(images_dir)
    params = detection_options(det)

    with timer("list"):
        names = list_images(images_dir)
    with timer("hash"):
        hashes: dict[str, str] = {}
        skipped: list[dict[str, str]] = []
        for name in names:
            try:
                hashes[name] = file_hash(images_dir / name)
            except SfmError as err:
                skipped.append({"file": name, "reason": str(err)})
                log.warning("skipping %s", err)

    old, why_not = _reusable(ws, params)
    reuse: dict[str, ImageFeatures] = {}
    sizes: dict[str, ImageSize] = {}
    num_kp: dict[str, int] = {}
    worker = {"decode": 0.0, "sift": 0.0}
    t_write = 0.0
    try:
        if old is not None:
            for name, digest in hashes.items():
                if name in old:
                    try:
                        im = old.image(name, descriptors=False)
                    except SfmError as err:  # a damaged image of the old file: detect it
                        log.warning("re-detecting %s: %s", name, err)
                        continue
                    if im.content_hash == digest:
                        reuse[name] = im
        elif ws.features_path.exists():
            log.info("re-detecting all images: %s", why_not)
        # Images detected by an interrupted run, if their checkpoint is intact (read below).
        checkpoints = ws.detect_checkpoint_dir
        keys = {n: checkpoint_key(n, hashes[n], params) for n in hashes if n not in reuse}
        resumed: list[str] = []
        orientation: dict[str, int] = {}
        reductions: dict[str, int] = {}

        # Results are written as they come (bounded memory); camera ids are set at the end.
        with atomic_path(ws.features_path) as tmp, FeatureWriter(tmp, params) as writer:

            def add(im: ImageFeatures) -> None:
                nonlocal t_write
                t0 = time.perf_counter()
                writer.add(im)
                t_write += time.perf_counter() - t0
                num_kp[im.name] = im.num_keypoints
                focal = None if math.isnan(im.exif_focal) else im.exif_focal
                sizes[im.name] = ImageSize(im.name, im.width, im.height, focal,
                                           im.exif_make_model)
                if im.exif_orientation != 1:
                    orientation[im.name] = im.exif_orientation

            t0 = time.perf_counter()
            for name in list(reuse):
                try:
                    im = old.image(name, descriptors=True)
                except SfmError as err:  # damaged descriptors: detect the image again
                    log.warning("re-detecting %s: %s", name, err)
                    del reuse[name]
                    keys[name] = checkpoint_key(name, hashes[name], params)
                    continue
                add(im)
            timer.seconds["reuse"] = time.perf_counter() - t0 - t_write  # reading the old file
            if old is not None:
                old.close()
                old = None

            # Resume exactly as the re-use above, one image at a time: the same arrays go into
            # features.h5 as if they had just been detected.
            t0, written_before = time.perf_counter(), t_write
            for name, key in keys.items():
                path = checkpoints / f"{key}.npz"
                if not path.is_file():
                    continue
                im = read_checkpoint(path, key)
                if im is None or im.name != name or im.content_hash != hashes[name]:
                    log.warning("ignoring the damaged checkpoint %s of %s: detecting it again",
                                path, name)
                    continue
                add(im)
                resumed.append(name)
            timer.seconds["resume"] = time.perf_counter() - t0 - (t_write - written_before)
            if resumed:
                log.info("resuming an interrupted detect: %d image(s) from %s", len(resumed),
                         checkpoints)
            to_detect = [n for n in keys if n not in sizes]
            jobs = resolve_jobs(det.jobs, len(to_detect))
            bar = progress_task(progress, "detect", len(to_detect))
            t_checkpoint = 0.0

            def take(name: str, r: dict[str, Any]) -> None:
                nonlocal t_checkpoint
                bar.advance()
                worker["decode"] += r.get("decode_seconds", 0.0)
                worker["sift"] += r.get("sift_seconds", 0.0)
                if "error" in r:
                    skipped.append({"file": name, "reason": r["error"]})
                    log.warning("skipping %s", r["error"])
                    return
                im = ImageFeatures(
                    name=name, width=r["width"], height=r["height"], content_hash=hashes[name],
                    camera_id=0, keypoints=r["keypoints"], descriptors=r["descriptors"],
                    colors=r["colors"], exif_make_model=r["exif_make_model"],
                    exif_focal=math.nan if r["exif_focal"] is None else r["exif_focal"],
                    exif_orientation=r["exif_orientation"])
                if r["decode_reduction"] > 1:
                    reductions[name] = r["decode_reduction"]
                add(im)
                # The checkpoint last: once it exists, features.h5's temporary file has the
                # image too, and a kill from here on loses nothing of it.
                t1 = time.perf_counter()
                checkpoints.mkdir(parents=True, exist_ok=True)
                with atomic_path(checkpoints / f"{keys[name]}.npz") as part, \
                        open(part, "wb") as f:
                    write_checkpoint(f, im, keys[name])
                t_checkpoint += time.perf_counter() - t1

            t0, written_before = time.perf_counter(), t_write
            headers = {n: image_header(images_dir / n) for n in to_detect}
            in_threads = jobs > 1 and max(detected_pixels(h, det.max_image_size)
                                          for h in headers.values()) <= THREADS_MAX_PIXELS
            if jobs == 1:
                for name in to_detect:
                    take(name, _detect_task((str(images_dir / name), name, params, 0,
                                             headers[name])))
            else:
                # 0: a thread of this process (OpenCV single-threaded meanwhile)
                threads = 0 if in_threads else max(1, (os.cpu_count() or 1) // jobs)
                tasks = [(str(images_dir / n), n, params, threads, headers[n]) for n in to_detect]
                # (OpenCV's thread count is restored after the pool has joined its threads)
                with opencv_threads(1) if in_threads else contextlib.nullcontext(), \
                        worker_pool(jobs, in_threads) as pool:
                    futures = {pool.submit(_detect_task, t): t[1] for t in tasks}
                    try:
                        for fut in as_completed(futures):
                            # pop: a finished future holds its result (all the descriptors)
                            # for as long as it is referenced
                            take(futures.pop(fut), fut.result())
                    except BaseException:
                        # Ctrl-C or an error: do not wait for the queued images, only for
                        # the running ones (the pool's exit joins the workers)
                        for fut in futures:
                            fut.cancel()
                        raise
            # the writes of the results are counted in "write" and "checkpoint", not here
            timer.seconds["detect"] = (time.perf_counter() - t0 - (t_write - written_before)
                                       - t_checkpoint)
            timer.seconds["checkpoint"] = t_checkpoint

            usable = [n for n in hashes if n in sizes]  # in name order
            skipped.sort(key=lambda s: s["file"])
            if len(usable) < 2:
                raise SfmError(
                    f"{images_dir}: only {len(usable)} usable image(s) of {len(names)} files; "
                    f"at least two are needed"
                    + (f" (skipped: {', '.join(s['file'] for s in skipped)})" if skipped
                       else ""))
            with timer("cameras"):
                camera_of, cameras = assign_cameras([sizes[n] for n in usable], cam_opts)
            t0 = time.perf_counter()
            features_hash = writer.finish(cameras, camera_of)
            t_write += time.perf_counter() - t0
        # features.h5 is in place: the checkpoints are not needed any more
        t0 = time.perf_counter()
        _remove_checkpoints(ws)
        t_write += time.perf_counter() - t0
    finally:
        if old is not None:
            old.close()
    timer.seconds["write"] = t_write
    if orientation:
        log.warning("%d image(s) have an EXIF orientation other than 1 (%s): their pixels are "
                    "used as stored, not rotated (as COLMAP does)", len(orientation),
                    ", ".join(f"{n}: {v}" for n, v in sorted(orientation.items())))

    counts_kp = np.array(list(num_kp.values()), dtype=np.int64)
    timings = dict(timer.seconds)  # disjoint parts: they add up to the stage's time
    report = {
        "images_dir": str(images_dir.resolve()),
        "features_path": str(ws.features_path),
        "features_hash": features_hash,
        "jobs": jobs,
        "workers": "threads" if in_threads else "processes" if jobs > 1 else "in-process",
        "options": opts.as_dict(("camera", "detect")),
        "detector": {"name": DETECTOR, "n_octave_layers": N_OCTAVE_LAYERS,
                     "contrast_threshold": params["peak_threshold"] * N_OCTAVE_LAYERS,
                     "edge_threshold": params["edge_threshold"]},
        "counts": {
            "files": len(names),
            "images": len(usable),
            "new": len(usable) - len(reuse) - len(resumed),
            "reused": len(reuse),
            "resumed": len(resumed),
            "skipped": len(skipped),
            "keypoints_total": int(counts_kp.sum()),
            "keypoints_mean": float(counts_kp.mean()) if len(counts_kp) else 0.0,
            "keypoints_min": int(counts_kp.min()) if len(counts_kp) else 0,
            "keypoints_max": int(counts_kp.max()) if len(counts_kp) else 0,
            "images_without_keypoints": int((counts_kp == 0).sum()),
            "cameras": len(cameras),
        },
        "cameras": [_camera_summary(cam, camera_of) for cam in cameras.values()],
        "keypoints_per_image": num_kp,
        "exif_orientation": dict(sorted(orientation.items())),
        "reduced_decoding": dict(sorted(reductions.items())),
        "skipped_files": skipped,
        "timings": timings,
        "seconds_total": time.perf_counter() - t_start,
        "worker_seconds": worker,
    }
    ws.write_report(STAGE, report)
    return report


def _remove_checkpoints(ws: Workspace) -> None:
    """Remove the checkpoint folder, and its parent when nothing else is in it."""
    folder = ws.detect_checkpoint_dir
    shutil.rmtree(folder, ignore_errors=True)
    with contextlib.suppress(OSError):  # not empty (another stage's) or already gone
        folder.parent.rmdir()


def _camera_summary(cam: CameraPrior, camera_of: dict[str, int]) -> dict[str, Any]:
    return {"camera_id": cam.camera_id, "model": cam.model, "width": cam.width,
            "height": cam.height, "params": [float(p) for p in cam.params],
            "prior_source": cam.prior_source, "known": cam.known,
            "num_images": sum(1 for c in camera_of.values() if c == cam.camera_id)}
