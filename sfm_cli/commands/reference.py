"""The reference: pycolmap's own pipeline on the same images, with the same camera settings.

    sfm reference IMAGES -w WS [--mapper incremental|global] [camera and detect flags]

    report = run(ws, Path("images"), opts, mapper="incremental")
    report["failed"], report["cached"], report["counts"]["registered"]

pycolmap is the yardstick, never the engine: in the package only this module calls it
(``scripts/bench.py`` runs it as ``sfm reference``; the tests also use pycolmap directly, as an
independent reader and writer of COLMAP models).
It runs SIFT extraction, exhaustive matching and pycolmap's incremental (or global, GLOMAP)
mapper with our camera options (camera model, known intrinsics from ``camera_params`` or the
``intrinsics`` file, kept fixed in bundle adjustment as in ours; one camera when ours would
share one) and detect options (max image size, max number of features); everything else is
pycolmap's default.

Writes ``WS/reference/database.db``, the models ``WS/reference/sparse/0`` (the largest),
``1``, ... and ``WS/reports/reference.json`` (wall time of extraction, matching and mapping,
counts, the settings and a hash of them and of the image contents). A second run with the
same images and settings does nothing (``"cached": true``). A reference that registers
nothing is a report with ``"failed": true`` and a message, not an exception.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..errors import SfmError
from ..io.features import ImageSize, assign_cameras, known_intrinsics
from ..io.files import atomic_path, write_json
from ..io.images import file_hash, list_images, read_exif
from ..options import CameraOptions, DetectOptions, Options
from ..stages.common import Timer, cpu_seconds
from ..workspace import Workspace

STAGE = "reference"
MAPPERS = ("incremental", "global")
log = logging.getLogger("sfm_cli")


def _camera_mode(images_dir: Path, names: list[str], cam: CameraOptions) -> str:
    """SINGLE where ours shares one camera between all images, PER_FOLDER with
    camera_per_folder, else PER_IMAGE."""
    if cam.camera_per_folder:
        return "PER_FOLDER"
    if cam.single_camera is not None:
        return "SINGLE" if cam.single_camera else "PER_IMAGE"
    from PIL import Image

    sizes = []
    for name in names:
        with Image.open(images_dir / name) as im:
            w, h = im.size
        exif = read_exif(images_dir / name, w, h)
        sizes.append(ImageSize(name, w, h, exif.focal_px, exif.make_model))
    _, cameras = assign_cameras(sizes, cam)
    return "SINGLE" if len(cameras) == 1 else "PER_IMAGE"


def settings_of(images_dir: Path, names: list[str], opts: Options, mapper: str
                ) -> dict[str, Any]:
    """pycolmap's settings derived from our options (what the cache key depends on)."""
    import pycolmap

    cam: CameraOptions = opts.camera
    det: DetectOptions = opts.detect
    known = known_intrinsics(cam)
    return {
        "mapper": mapper,
        "camera_model": known.model if known else cam.camera_model,
        "camera_params": ",".join(repr(float(v)) for v in known.params) if known else "",
        "intrinsics_known": known is not None,
        "camera_mode": _camera_mode(images_dir, names, cam),
        "max_image_size": det.max_image_size,
        "max_num_features": det.max_num_features,
        "pycolmap_version": pycolmap.__version__,
        # only when set, so that the cache of a reference without masks stays valid
        **({"mask_path": str(Path(det.mask_path).resolve())} if det.mask_path else {}),
    }


def inputs_hash(hashes: dict[str, str], settings: dict[str, Any]) -> str:
    blob = json.dumps({"images": sorted(hashes.items()), "settings": settings}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def _cached(ws: Workspace, key: str) -> dict[str, Any] | None:
    old = ws.read_report(STAGE)
    if old is None or old.get("inputs_hash") != key:
        return None
    if not old.get("failed") and not (ws.reference_model_dir / "images.bin").is_file():
        return None
    return old


def _mapping_options(settings: dict[str, Any]) -> Any:
    import pycolmap

    fixed = settings["intrinsics_known"]  # known intrinsics stay fixed, as in ours
    if settings["mapper"] == "global":
        options = pycolmap.GlobalPipelineOptions()
        if fixed:
            ba = options.mapper.bundle_adjustment
            ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
        return options
    options = pycolmap.IncrementalPipelineOptions()
    if fixed:
        options.ba_refine_focal_length = False
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = False
    return options


@contextlib.contextmanager
def _part(timer: Timer, cpu: dict[str, float], name: str) -> Iterator[None]:
    """Time a part: wall by ``timer``, CPU (pycolmap's threads are this process's) in ``cpu``."""
    start = cpu_seconds()
    with timer(name):
        yield
    cpu[name] = cpu_seconds() - start


def _pycolmap_pipeline(folder: Path, images_dir: Path, names: list[str],
                       settings: dict[str, Any], timer: Timer, cpu: dict[str, float]
                       ) -> list[Any]:
    """Extraction, matching and mapping into ``folder``; the models, largest first."""
    import pycolmap

    db = folder / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = settings["camera_model"]
    reader.camera_params = settings["camera_params"]
    reader.mask_path = settings.get("mask_path", "")
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = settings["max_image_size"]
    extraction.sift.max_num_features = settings["max_num_features"]
    with _part(timer, cpu, "extraction"):
        pycolmap.extract_features(db, images_dir, image_names=names,
                                  camera_mode=getattr(pycolmap.CameraMode,
                                                      settings["camera_mode"]),
                                  reader_options=reader, extraction_options=extraction,
                                  device=pycolmap.Device.cpu)
    with _part(timer, cpu, "matching"):
        pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    with _part(timer, cpu, "mapping"):
        scratch = folder / "mapper-output"
        scratch.mkdir()
        mapping = pycolmap.global_mapping if settings["mapper"] == "global" else \
            pycolmap.incremental_mapping
        models = mapping(db, images_dir, scratch, _mapping_options(settings))
        shutil.rmtree(scratch)
        models = sorted(models.values(), key=lambda r: -r.num_reg_images())
        models = [m for m in models if m.num_reg_images() > 0]
        for i, rec in enumerate(models):  # renumbered: sparse/0 is the largest
            out = folder / "sparse" / str(i)
            out.mkdir(parents=True)
            rec.write(out)
    return models


def _effective(cam: CameraOptions, det: DetectOptions) -> tuple:
    known = known_intrinsics(cam)
    return ((known.model, known.params.tolist()) if known else
            (cam.camera_model, cam.default_focal_factor),
            cam.single_camera, cam.camera_per_folder, det.max_image_size,
            det.max_num_features)


def _warn_if_options_differ(ws: Workspace, opts: Options) -> None:
    """The comparison is fair only with our settings: say so when `sfm detect` used others."""
    ours = (ws.read_report("detect") or {}).get("options")
    try:
        if ours and _effective(opts.camera, opts.detect) != _effective(
                CameraOptions(**ours["camera"]), DetectOptions(**ours["detect"])):
            log.warning("the camera or detect settings differ from those of `sfm detect` in "
                        "%s (%s): pass the same flags for a like-for-like reference", ws.root,
                        ours["camera"])
    except (SfmError, TypeError, KeyError):  # an intrinsics file that moved, an old report
        pass


def run(ws: Workspace, images_dir: Path, opts: Options, mapper: str = "incremental"
        ) -> dict[str, Any]:
    """Run (or reuse) the reference reconstruction of ``images_dir``; returns the report."""
    import pycolmap

    if mapper not in MAPPERS:
        raise SfmError(f"unknown mapper {mapper!r}: use one of {', '.join(MAPPERS)}")
    _warn_if_options_differ(ws, opts)
    images_dir = Path(images_dir)
    names = list_images(images_dir)
    hashes = {n: file_hash(images_dir / n) for n in names}
    settings = settings_of(images_dir, names, opts, mapper)
    key = inputs_hash(hashes, settings)
    old = _cached(ws, key)
    if old is not None:
        old["cached"] = True
        write_json(ws.report_path(STAGE), old)
        return old

    timer, cpu = Timer(), {}
    failed, message, models = False, "", []
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if log.isEnabledFor(logging.DEBUG) else 2
    try:
        with atomic_path(ws.reference_dir) as tmp:
            tmp.mkdir()
            try:
                models = _pycolmap_pipeline(tmp, images_dir, names, settings, timer, cpu)
            except Exception as exc:  # pycolmap's checks raise RuntimeError/ValueError
                failed, message = True, f"pycolmap failed: {type(exc).__name__}: {exc}"
    finally:
        pycolmap.logging.minloglevel = level
    if not failed and not models:
        failed, message = True, (f"pycolmap registered no image of {len(names)} in "
                                 f"{images_dir} ({mapper} mapper)")
    counts: dict[str, Any] = {"images": len(names), "registered": 0, "models": len(models)}
    unregistered = names
    if models:
        rec = models[0]
        registered = {im.name for im in rec.images.values() if im.has_pose}
        unregistered = [n for n in names if n not in registered]
        obs = rec.compute_num_observations()
        counts.update(registered=len(registered), points=rec.num_points3D(), observations=obs,
                      mean_track_length=round(obs / max(rec.num_points3D(), 1), 4),
                      mean_reprojection_error=round(rec.compute_mean_reprojection_error(), 4))
    report = {
        "images_dir": str(images_dir.resolve()), "mapper": mapper, "cached": False,
        "failed": failed, "message": message, "inputs_hash": key, "settings": settings,
        "database_path": str(ws.reference_dir / "database.db"),
        "model_path": str(ws.reference_model_dir) if models else None, "counts": counts,
        "unregistered_images": unregistered, "timings": dict(timer.seconds), "cpu_seconds": cpu,
        "seconds_total": sum(timer.seconds.values()),
    }
    ws.write_report(STAGE, report)
    return report
