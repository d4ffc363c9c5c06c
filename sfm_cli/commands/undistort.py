"""`sfm undistort`: COLMAP's dense workspace, the images undistorted to PINHOLE cameras.

    report = run(ws, Path("dense"), opts=UndistortOptions(max_image_size=2000))

writes, as COLMAP's ``image_undistorter`` does,

    dense/images/<name>          the undistorted images (OpenCV's remap, bilinear)
    dense/sparse/                cameras.bin (PINHOLE), images.bin (undistorted keypoints),
                                 points3D.bin: what COLMAP's patch_match_stereo and OpenMVS's
                                 InterfaceCOLMAP read
    dense/sparse/0/              the same model again, where the Gaussian-splatting trainer
                                 (and nerfstudio's colmap dataparser) look for it
    dense/stereo/patch-match.cfg, fusion.cfg, depth_maps/, normal_maps/, consistency_graphs/

A camera without distortion and no size limit keeps its image files as they are (copied).
"""

from __future__ import annotations

import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import SfmError
from ..geometry.camera_models import PROJECTED_MODELS
from ..geometry.undistortion import (
    UndistortOptions,
    is_undistorted,
    rescale_pinhole,
    undistort_points,
    undistorted_camera,
    warp_maps,
)
from ..io.colmap_model import read_model, write_model
from ..io.files import atomic_path
from ..io.images import read_image
from ..scene.reconstruction import Camera, Reconstruction
from ..workspace import Workspace

# patch-match.cfg's source images per image: COLMAP's default (``__auto__, 20``).
PATCH_MATCH_SOURCE_IMAGES = 20
JPEG_QUALITY = 95  # the undistorted JPEGs: a second compression, kept light
STEREO_FOLDERS = ("depth_maps", "normal_maps", "consistency_graphs")


def undistort_model(rec: Reconstruction, opts: UndistortOptions
                    ) -> tuple[Reconstruction, dict[int, Camera]]:
    """The model with PINHOLE cameras and undistorted keypoints (NaN where the distortion
    cannot be inverted), and the undistorted camera of each camera id."""
    cameras: dict[int, Camera] = {}
    for cid, cam in rec.cameras.items():
        if cam.model not in PROJECTED_MODELS:
            raise SfmError(f"camera {cid}: model {cam.model} cannot be undistorted; supported: "
                           f"{', '.join(PROJECTED_MODELS)}")
        try:
            w, h, pinhole = undistorted_camera(cam.model, cam.params, cam.width, cam.height,
                                               opts)
        except ValueError as err:
            raise SfmError(f"camera {cid} ({cam.model}): {err}") from err
        cameras[cid] = Camera(cid, "PINHOLE", w, h, pinhole)
    images = {}
    for iid, im in rec.images.items():
        cam = rec.cameras[im.camera_id]
        keypoints = undistort_points(cam.model, cam.params, cameras[im.camera_id].params,
                                     im.keypoints)
        images[iid] = replace(im, keypoints=keypoints)
    return replace(rec, cameras=cameras, images=images), cameras


def undistort_image(image: np.ndarray, cam: Camera, undistorted: Camera) -> np.ndarray:
    """The image of ``cam`` resampled into the PINHOLE camera ``undistorted``. The warp runs at
    the source resolution and the result is then resized, as COLMAP does against aliasing."""
    h, w = image.shape[:2]
    if (w, h) != (cam.width, cam.height):
        raise ValueError(f"the image is {w}x{h}, its camera {cam.width}x{cam.height}")
    at_source = rescale_pinhole(undistorted.params, undistorted.width, undistorted.height, w, h)
    map_x, map_y = warp_maps(cam.model, cam.params, "PINHOLE", at_source, w, h)
    warped = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                       borderValue=0)
    size = (undistorted.width, undistorted.height)
    if size == (w, h):
        return warped
    shrink = undistorted.width < w
    return cv2.resize(warped, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def _write_image(path: Path, image: np.ndarray) -> None:
    ext = path.suffix.lower()
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if ext in (".jpg", ".jpeg") else []
    ok, data = cv2.imencode(ext, bgr, params)
    if not ok:
        raise SfmError(f"{path}: OpenCV cannot write {ext} images")
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.tobytes())


def _undistort_one(source: Path, target: Path, cam: Camera, undistorted: Camera,
                   copy: bool) -> None:
    if not source.is_file():
        raise SfmError(f"{source}: image of the model not found (moved or deleted?)")
    if copy:
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(target) as tmp:
            shutil.copyfile(source, tmp)
        return
    try:
        image = undistort_image(read_image(source), cam, undistorted)
    except ValueError as err:
        raise SfmError(f"{source}: {err}: not the image the model was made from") from err
    _write_image(target, image)


def _write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _write_stereo(output: Path, names: list[str]) -> None:
    stereo = output / "stereo"
    for folder in STEREO_FOLDERS:
        # COLMAP makes the sub-folders of image names too (a/b.jpg -> depth_maps/a/).
        for parent in {Path(n).parent for n in names} | {Path(".")}:
            (stereo / folder / parent).mkdir(parents=True, exist_ok=True)
    _write_text(stereo / "patch-match.cfg",
                "".join(f"{n}\n__auto__, {PATCH_MATCH_SOURCE_IMAGES}\n" for n in names))
    _write_text(stereo / "fusion.cfg", "".join(f"{n}\n" for n in names))


def run(ws: Workspace, output: Path, model: Path | None = None,
        opts: UndistortOptions | None = None, images: Path | None = None,
        jobs: int = 0) -> dict[str, Any]:
    """Undistort the final model (or ``model``) and its images into ``output``."""
    opts = opts or UndistortOptions()
    try:
        opts.check()
    except ValueError as err:
        raise SfmError(f"sfm undistort: {err}") from err
    output = Path(output)
    rec = read_model(ws.final_model(model))
    folder = ws.image_folder(images)
    undistorted, cameras = undistort_model(rec, opts)

    ordered = [rec.images[i] for i in sorted(rec.images)]
    copies = {cid for cid, cam in rec.cameras.items()
              if is_undistorted(cam.model, cam.params) and opts.max_image_size <= 0
              and not opts.roi_enabled}
    tasks = [(folder / im.name, output / "images" / im.name, rec.cameras[im.camera_id],
              cameras[im.camera_id], im.camera_id in copies) for im in ordered]
    workers = jobs if jobs > 0 else min(len(tasks), os.cpu_count() or 1) or 1
    with ThreadPoolExecutor(max_workers=workers) as pool:  # cv2 releases the GIL
        for future in [pool.submit(_undistort_one, *task) for task in tasks]:
            future.result()

    write_model(undistorted, output / "sparse")
    write_model(undistorted, output / "sparse" / "0")
    names = [im.name for im in ordered]
    _write_stereo(output, names)
    return {"counts": {"images": len(names), "copied": sum(t[-1] for t in tasks),
                       "cameras": len(cameras)},
            "cameras": {cid: {"model": rec.cameras[cid].model,
                              "size": [rec.cameras[cid].width, rec.cameras[cid].height],
                              "undistorted_size": [cam.width, cam.height],
                              "params": cam.params.tolist()} for cid, cam in cameras.items()}}
