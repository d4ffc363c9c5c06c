"""`sfm import --colmap-db`: a COLMAP database's features and verified matches as the
workspace's features.h5 and matches.h5, so that `sfm bootstrap` and the stages after it map
them.

    report = run(ws, Path("database.db"), images=Path("photos"))

Every image with keypoints comes over, with its camera (a prior: refined by bundle
adjustment; EXIF-like when the database has a prior focal length). A pair's putative matches
are its ``matches`` row, its inliers the ``two_view_geometries`` row's, its model the one that
row's configuration names (E calibrated, F uncalibrated, H planar or panoramic, none
otherwise). COLMAP stores no triangulation angle and often no relative pose: they are left
unknown (NaN), which the mapper accepts. With ``images``, the content hashes and keypoint
colours come from the files; without, the hashes are empty and the colours grey.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SfmError
from ..geometry.camera_models import CAMERA_MODELS_BY_ID, PROJECTED_MODELS
from ..geometry.rotation import quaternion_to_rotmat
from ..io.colmap_database import CONFIG_IDS, DbPair, read_database
from ..io.features import ImageFeatures, write_features
from ..io.files import atomic_path
from ..io.images import file_hash, read_image
from ..io.matches import PairMatches, write_matches
from ..scene.camera_prior import CameraPrior
from ..workspace import Workspace

STAGE = "import"
_MODEL_OF_CONFIG = {CONFIG_IDS["calibrated"]: ("E", "calibrated"),
                    CONFIG_IDS["uncalibrated"]: ("F", "uncalibrated"),
                    CONFIG_IDS["planar"]: ("H", "planar_or_panoramic"),
                    CONFIG_IDS["panoramic"]: ("H", "planar_or_panoramic"),
                    CONFIG_IDS["planar_or_panoramic"]: ("H", "planar_or_panoramic")}
GREY = 128  # the keypoint colour without the images


def _pair_matches(pair: DbPair, name0: str, name1: str) -> PairMatches:
    model, config = _MODEL_OF_CONFIG.get(pair.config, ("none", "degenerate"))
    inliers = pair.inliers if pair.inliers is not None and model != "none" else None
    nan33 = np.full((3, 3), np.nan)
    matrices = {"E": pair.E, "F": pair.F, "H": pair.H}
    matrices = {k: nan33 if v is None else v for k, v in matrices.items()}
    R, t = nan33, np.full(3, np.nan)
    if model == "E" and pair.qvec is not None and pair.tvec is not None \
            and np.linalg.norm(pair.qvec) > 0:
        R, t = quaternion_to_rotmat(pair.qvec), pair.tvec / (np.linalg.norm(pair.tvec) or 1.0)
    count = 0 if inliers is None else len(inliers)
    return PairMatches(
        name0, name1, putative=pair.matches.astype(np.int32),
        inliers=np.zeros((0, 2), np.int32) if inliers is None else inliers.astype(np.int32),
        model=model, matrix=matrices.get(model, nan33), config=config,
        num_h_inliers=count if model == "H" else 0, num_e_inliers=count if model == "E" else 0,
        num_f_inliers=count if model == "F" else 0, R=R, t=t, E=matrices["E"],
        F=matrices["F"], H=matrices["H"], key=f"colmap-db:{pair.image_id1}-{pair.image_id2}")


def run(ws: Workspace, database: Path, images: Path | None = None) -> dict[str, Any]:
    """Write ws/features.h5 and ws/matches.h5 from ``database``; returns the report."""
    database = Path(database)
    db = read_database(database)
    if images is not None and not Path(images).is_dir():
        raise SfmError(f"{images}: the image folder does not exist")
    cameras = {}
    for cid, cam in db.cameras.items():
        layout = CAMERA_MODELS_BY_ID.get(cam.model_id)
        if layout is None or layout.name not in PROJECTED_MODELS:
            name = layout.name if layout else f"id {cam.model_id}"
            raise SfmError(f"{database}: camera {cid} has model {name}, which the mapper "
                           f"cannot project; supported: {', '.join(PROJECTED_MODELS)}")
        cameras[cid] = CameraPrior(cid, layout.name, cam.width, cam.height, cam.params,
                                   "exif" if cam.prior_focal_length else "default", False)
    used = {iid: im for iid, im in db.images.items() if len(im.keypoints)}
    if len(used) < 2:
        raise SfmError(f"{database}: {len(used)} image(s) with keypoints; at least two are "
                       "needed (run COLMAP's feature extraction first)")
    missing = [im.name for im in used.values() if im.descriptors is None]

    def features() -> Iterator[ImageFeatures]:
        for im in sorted(used.values(), key=lambda im: im.name):
            cam = cameras[im.camera_id]
            colors = np.full((len(im.keypoints), 3), GREY, np.uint8)
            content_hash = ""
            if images is not None:
                path = Path(images) / im.name
                content_hash = file_hash(path)
                pixels = read_image(path)
                ix = np.clip(np.floor(im.keypoints[:, 0]).astype(int), 0, pixels.shape[1] - 1)
                iy = np.clip(np.floor(im.keypoints[:, 1]).astype(int), 0, pixels.shape[0] - 1)
                colors = pixels[iy, ix]
                colors = np.repeat(colors[:, None], 3, 1) if colors.ndim == 1 else colors
            descriptors = im.descriptors
            if descriptors is None or descriptors.shape[1] != 128:
                # Only `sfm match` reads descriptors; the imported matches stand in for it.
                descriptors = np.zeros((len(im.keypoints), 128), np.uint8)
            yield ImageFeatures(im.name, cam.width, cam.height, content_hash, im.camera_id,
                                math.nan, im.keypoints, descriptors, colors)

    options = {"imported_from": "colmap-db", "database": str(database.resolve())}
    with atomic_path(ws.features_path) as tmp:
        features_hash = write_features(tmp, features(), cameras, options)

    def pairs() -> Iterator[PairMatches]:
        for pair in db.pairs:
            a, b = used.get(pair.image_id1), used.get(pair.image_id2)
            if a is None or b is None or len(pair.matches) == 0:
                continue
            if a.name < b.name:
                yield _pair_matches(pair, a.name, b.name)
            else:  # our pairs are in name order: swap the columns and the maps
                swapped = DbPair(pair.image_id2, pair.image_id1, pair.matches[:, ::-1],
                                 None if pair.inliers is None else pair.inliers[:, ::-1],
                                 pair.config, *(None if m is None else m.T for m in
                                                (pair.F, pair.E)),
                                 None if pair.H is None else np.linalg.inv(pair.H))
                yield _pair_matches(swapped, b.name, a.name)

    with atomic_path(ws.matches_path) as tmp:
        num_pairs = write_matches(tmp, sorted(pairs(), key=lambda p: (p.name0, p.name1)),
                                  options, features_hash)
    verified = sum(1 for p in db.pairs if p.config in _MODEL_OF_CONFIG)
    report = {"database": str(database.resolve()),
              "images_dir": str(Path(images).resolve()) if images is not None else "",
              "features_hash": features_hash,
              "counts": {"images": len(used), "cameras": len(cameras), "pairs": num_pairs,
                         "verified_pairs": verified,
                         "keypoints": int(sum(len(im.keypoints) for im in used.values())),
                         "without_descriptors": len(missing)}}
    ws.write_report(STAGE, report)
    return report
