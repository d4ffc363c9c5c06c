"""`sfm align`: the model moved, turned and scaled onto known camera positions, as COLMAP's
model_aligner: EXIF GPS (in a local east-north-up frame, metres) or a file of positions.

    sfm align -w WS --gps [-o DIR] [--max-error M]
    sfm align -w WS --ref ref.txt [-o DIR]       # lines "name x y z" (COLMAP's ref_images)

The similarity (scale, rotation, translation) of the registered camera centres to the
positions is robust (:func:`sfm_cli.geometry.similarity.robust_align`: RANSAC over triplets,
then least squares on the inliers within ``max_error``, in the positions' units; by default 5 %
of their spread). The aligned model replaces the final model (and WS/points.ply), or goes to
``-o``; WS/reports/align.json holds the transform, the ENU origin (``--gps``: the mean of the
images' latitude, longitude and altitude; ENU is exact WGS84, see
:mod:`sfm_cli.geometry.geodesy`) and each image's residual.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SfmError
from ..geometry.geodesy import geodetic_to_enu
from ..geometry.similarity import robust_align
from ..io.colmap_model import read_model, write_model
from ..io.features import read_features
from ..io.ply import write_ply
from ..scene.reconstruction import Reconstruction
from ..workspace import Workspace

log = logging.getLogger("sfm_cli")
REPORT = "align"


def read_ref_positions(path: Path) -> dict[str, np.ndarray]:
    """COLMAP's ref_images file: ``name x y z`` per line ('#' comments; the name may hold
    spaces: the last three fields are the position)."""
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise SfmError(f"reference file {path}: cannot read it: {err}") from err
    positions: dict[str, np.ndarray] = {}
    for number, line in enumerate(lines, start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.rsplit(None, 3)
        try:
            xyz = np.array([float(v) for v in fields[1:]], np.float64)
        except ValueError:
            xyz = np.zeros(0)
        if len(fields) != 4 or len(xyz) != 3 or not np.all(np.isfinite(xyz)):
            raise SfmError(f"reference file {path}, line {number}: expected 'name x y z', "
                           f"got {line!r}")
        positions[fields[0]] = xyz
    return positions


def gps_positions(ws: Workspace) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The images' EXIF GPS positions in features.h5 as ENU metres, and the ENU origin (the
    mean latitude, longitude and altitude). An image without altitude gets the others' mean
    (0 when none has one): its horizontal position still counts."""
    features = read_features(ws.features_path, descriptors=False)
    gps = {name: np.array(im.gps) for name, im in features.images.items() if im.gps is not None}
    if not gps:
        raise SfmError(f"{ws.features_path}: no image has an EXIF GPS position (re-run "
                       "`sfm detect` if the images have one since)")
    lla = np.array(list(gps.values()))
    no_alt = np.isnan(lla[:, 2])
    if no_alt.any():
        log.warning("%d image(s) have a GPS position without altitude: taken at the others' "
                    "mean altitude", int(no_alt.sum()))
        lla[no_alt, 2] = np.mean(lla[~no_alt, 2]) if (~no_alt).any() else 0.0
    origin = lla.mean(axis=0)
    enu = geodetic_to_enu(lla, origin)
    return dict(zip(gps, enu)), origin


def transformed(rec: Reconstruction, s: float, R: np.ndarray, t: np.ndarray) -> None:
    """Apply X -> s R X + t to the model in place: points, and poses so that every image
    projects every point as before (R_i' = R_i R^T, t_i' = s t_i - R_i' t)."""
    rec.xyz = s * rec.xyz @ R.T + t
    for im in rec.images.values():
        im.R = im.R @ R.T
        im.t = s * im.t - im.R @ t


def _collinear(points: np.ndarray) -> bool:
    """Whether the points lie (almost) on a line, about which no rotation is determined."""
    sv = np.linalg.svd(points - points.mean(0), compute_uv=False)
    return bool(sv[0] == 0 or sv[1] < 1e-3 * sv[0])


def run(ws: Workspace, *, gps: bool = False, ref: Path | None = None,
        model: Path | None = None, output: Path | None = None, max_error: float = 0.0,
        text: bool = False) -> dict[str, Any]:
    """Align the final model (or ``model``) to the GPS or reference positions; write it (in
    place, or to ``output``) and WS/reports/align.json; returns the report."""
    if gps == (ref is not None):
        raise SfmError("give one of --gps and --ref FILE")
    if max_error < 0 or not math.isfinite(max_error):
        raise SfmError(f"--max-error must be >= 0, got {max_error}")
    source = ws.final_model(model)
    if gps:
        targets, origin = gps_positions(ws)
    else:
        targets, origin = read_ref_positions(ref), None
    rec = read_model(source)
    names = sorted(im.name for im in rec.images.values() if im.name in targets)
    if len(names) < 3:
        raise SfmError(f"only {len(names)} registered image(s) of {source} have a "
                       f"{'GPS' if gps else 'reference'} position: an alignment needs 3")
    by_name = {im.name: im for im in rec.images.values()}
    centres = np.array([by_name[n].center for n in names])
    dst = np.array([targets[n] for n in names])
    if _collinear(dst):
        raise SfmError("the positions of the images lie on a line: the rotation about it is "
                       "undetermined (COLMAP's model_aligner needs them spread out too)")
    threshold = max_error or None
    s, R, t, inliers = robust_align(centres, dst, threshold)
    if threshold is None:
        threshold = 0.05 * float(np.median(np.linalg.norm(dst - dst.mean(0), axis=1)))
    residuals = np.linalg.norm(s * centres @ R.T + t - dst, axis=1)
    transformed(rec, s, R, t)

    in_place = output is None
    out = source if in_place else Path(output)
    is_text = text or (source / "cameras.txt").is_file()
    if in_place and source.parent == ws.sparse_root and source.name == "0":
        write_ply(ws.ply_path, rec.xyz, rec.rgb)  # the final model's points, aligned too
    write_model(rec, out, text=is_text)
    report = _report(source, out, gps, ref, origin, s, R, t, names, dst, residuals, inliers,
                     threshold, len(rec.images))
    ws.write_report(REPORT, report)
    outliers = [n for n, i in zip(names, inliers) if not i]
    if outliers:
        log.warning("%d image(s) are more than %.3g off their position after the alignment, "
                    "left out of it: %s", len(outliers), threshold, ", ".join(outliers[:10])
                    + (" ..." if len(outliers) > 10 else ""))
    return report


def _report(source: Path, out: Path, gps: bool, ref: Path | None, origin: np.ndarray | None,
            s: float, R: np.ndarray, t: np.ndarray, names: list[str], dst: np.ndarray,
            residuals: np.ndarray, inliers: np.ndarray, threshold: float, images: int
            ) -> dict[str, Any]:
    good = residuals[inliers]
    return {
        "source": "gps" if gps else "ref",
        "ref": str(ref) if ref else None,
        "frame": "ENU metres from origin (WGS84)" if gps else "the reference file's",
        "origin": None if origin is None else
        {"latitude": float(origin[0]), "longitude": float(origin[1]),
         "altitude": float(origin[2])},
        "model": str(source), "output": str(out),
        "scale": float(s), "rotation": R.tolist(), "translation": t.tolist(),
        "threshold": threshold,
        "counts": {"images": images, "with_position": len(names),
                   "inliers": int(inliers.sum()), "outliers": int((~inliers).sum())},
        "errors": {"inlier_rmse": float(np.sqrt(np.mean(good**2))),
                   "inlier_median": float(np.median(good)),
                   "max": float(residuals.max())},
        "residuals": {n: {"error": float(e), "inlier": bool(i), "position": p.tolist()}
                      for n, e, i, p in zip(names, residuals, inliers, dst)},
    }
