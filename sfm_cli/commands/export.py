"""`sfm export`: the final model, or the workspace's features and matches, in another format.

    run(ws, None, "colmap-text", Path("ws/text"))    # a COLMAP model folder (or colmap-bin)
    run(ws, None, "ply", Path("points.ply"))
    run(ws, None, "nerfstudio", Path("ns"))          # ns/transforms.json, sparse_pc.ply, images/
    run(ws, None, "bundler", Path("bundle"))         # bundle/bundle.out, bundle/list.txt
    run(ws, None, "nvm", Path("model.nvm"))
    run(ws, None, "colmap-db", Path("database.db"))  # features.h5 + matches.h5 for COLMAP
    run(ws, None, "tum", Path("traj.txt"))          # camera poses, for evo and the TUM tools
    run(ws, None, "kitti", Path("poses.txt"))        # KITTI odometry poses

The trajectories (``tum``, ``kitti``, :mod:`sfm_cli.io.trajectory`) hold the registered images
in name order, which for frames is time order; KITTI's lines have no time, so a frame that is
not in the model is left out with a warning.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import SfmError
from ..geometry.camera_models import CAMERA_MODELS
from ..geometry.rotation import rotmat_to_quaternion
from ..io.bundler import write_bundler, write_nvm
from ..io.colmap_database import CONFIG_IDS, DbCamera, DbImage, DbPair, write_database
from ..io.colmap_model import read_model, write_model
from ..io.features import FeatureFile
from ..io.files import atomic_path, write_json
from ..io.matches import MatchFile
from ..io.nerfstudio import IMAGES_FOLDER, PLY_NAME, points_in_nerfstudio_world, transforms
from ..io.ply import write_ply
from ..io.trajectory import write_kitti, write_tum
from ..scene.reconstruction import Reconstruction
from ..workspace import Workspace
from . import EXPORT_FORMATS
from .evaluate import image_times, workspace_images

log = logging.getLogger(__name__)


def run(ws: Workspace, model: Path | None, format: str, output: Path,
        images: Path | None = None, fps: float | None = None) -> None:
    """Write the model (the final one unless ``model``) at ``output`` in ``format``; ``fps``:
    the frame rate that the ``tum`` times are computed with (see ``image_times``)."""
    output = Path(output)
    if format not in EXPORT_FORMATS:
        raise SfmError(f"unknown format {format!r}: {', '.join(EXPORT_FORMATS)}")
    if format == "colmap-db":
        export_database(ws, output)
        return
    rec = read_model(ws.final_model(model))
    if format == "ply":
        write_ply(output, rec.xyz, rec.rgb)
    elif format in ("colmap-text", "colmap-bin"):
        write_model(rec, output, text=format == "colmap-text")
    elif format == "nerfstudio":
        data = transforms(rec)  # first: refuses a camera nerfstudio cannot hold
        folder = ws.image_folder(images)
        for im in rec.images.values():
            source, target = folder / im.name, output / IMAGES_FOLDER / im.name
            if not source.is_file():
                raise SfmError(f"{source}: image of the model not found (moved or deleted?)")
            target.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(target) as tmp:
                shutil.copyfile(source, tmp)
        write_ply(output / PLY_NAME, points_in_nerfstudio_world(rec.xyz), rec.rgb)
        write_json(output / "transforms.json", data)
    elif format == "bundler":
        write_bundler(rec, output / "bundle.out", output / "list.txt")
    elif format == "nvm":
        write_nvm(rec, output)
    else:
        export_trajectory(ws, rec, format, output, fps)


def export_trajectory(ws: Workspace, rec: Reconstruction, format: str, output: Path,
                      fps: float | None = None) -> None:
    """The registered images' poses as a ``tum`` or ``kitti`` trajectory, in name order."""
    posed = sorted(rec.images.values(), key=lambda im: im.name)
    if not posed:
        raise SfmError(f"{output}: the model has no registered image to write")
    names = [im.name for im in posed]
    R, t = np.array([im.R for im in posed]), np.array([im.t for im in posed])
    known = workspace_images(ws, names)
    if format == "tum":
        times, rule = image_times(ws, known, fps)
        unknown = [n for n in names if n not in times]
        if unknown:
            raise SfmError(f"{output}: the model's images {', '.join(unknown[:5])} are not "
                           f"images of the workspace {ws.root}: their times are unknown")
        stamps = np.array([times[n] for n in names])
        write_tum(output, stamps, R, t)
        if rule == "name" and np.all(stamps == np.round(stamps)):
            log.warning("%s: the times are the numbers of the names (%s, ...), as seconds: "
                        "if they are frame numbers, pass --fps", output, names[0])
        else:
            log.info("%s: times from %s", output, rule)
        return
    missing = sorted(set(known) - set(names))
    if missing:
        log.warning("%s: %d image(s) are not in the model and have no line (KITTI's lines "
                    "have no name): %s%s", output, len(missing), ", ".join(missing[:5]),
                    " ..." if len(missing) > 5 else "")
    write_kitti(output, R, t)


# --- colmap-db ---------------------------------------------------------------------------------
def export_database(ws: Workspace, output: Path) -> None:
    """A COLMAP database.db of features.h5 and matches.h5: image ids 1, 2, ... in name order,
    so that every pair of matches.h5 (name0 < name1) is already in COLMAP's id order."""
    with FeatureFile(ws.features_path) as ff, MatchFile(ws.matches_path) as mf:
        if mf.features_hash != ff.features_hash:
            raise SfmError(f"{ws.matches_path} was computed from other features than "
                           f"{ws.features_path}: run `sfm match`")
        names = ff.names()
        image_id = {name: k for k, name in enumerate(names, start=1)}
        cameras = [DbCamera(cid, CAMERA_MODELS[cam.model].model_id, cam.width, cam.height,
                            np.asarray(cam.params, np.float64),
                            cam.known or cam.prior_source == "exif")
                   for cid, cam in ff.cameras().items()]

        def db_images() -> Iterator[DbImage]:
            for name in names:
                im = ff.image(name)
                yield DbImage(image_id[name], name, im.camera_id, im.keypoints, im.descriptors)

        def db_pairs() -> Iterator[DbPair]:
            for name0, name1 in mf.keys():
                pm = mf.pair(name0, name1)
                pose = pm.has_pose
                yield DbPair(image_id[name0], image_id[name1], pm.putative, pm.inliers,
                             CONFIG_IDS[pm.config], F=pm.F, E=pm.E, H=pm.H,
                             qvec=rotmat_to_quaternion(pm.R) if pose else None,
                             tvec=pm.t if pose else None)

        with atomic_path(output) as tmp:
            write_database(tmp, cameras, db_images(), db_pairs())
