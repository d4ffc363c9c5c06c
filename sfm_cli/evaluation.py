"""Accuracy of camera poses against ground truth: readers, similarity alignment, metrics.

    gt = read_gt(Path("../shared/datasets/strecha-fountain-P11/gt"))   # {name: (K, R, t)}
    est = {img.name: (img.R, img.t) for img in rec.images.values()}
    res = evaluate_poses(est, gt)
    res["num_registered"], res["rotation_error_deg"]["median"], res["auc"][3]

Poses are world-to-camera (``x_cam = R @ X + t``), as everywhere in the package. Ground-truth
formats: ``colmap`` (model folder), ``strecha`` (``gt/*.camera``), ``middlebury``
(``*_par.txt``), ``bundler`` (``bundle.out``). Pure numpy (pillow only to read the image sizes
a Bundler file does not hold).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .errors import SfmError
from .geometry.similarity import align_similarity, robust_align

__all__ = ["align_similarity", "evaluate_poses", "read_gt", "robust_align"]

Pose = tuple[np.ndarray, np.ndarray]  # (R 3x3 world-to-camera, t 3)
GtPose = tuple[np.ndarray, np.ndarray, np.ndarray]  # (K 3x3, R, t)

GT_FORMATS = ("colmap", "strecha", "middlebury", "bundler")
AUC_THRESHOLDS = (1, 3, 5, 10)
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".ppm", ".pgm")

# COLMAP models whose first parameters are (f, cx, cy); all others start (fx, fy, cx, cy).
_SINGLE_FOCAL = {"SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE",
                 "RADIAL_FISHEYE", "FOV"}


# --- ground-truth readers -----------------------------------------------------------------
def read_gt(path: Path | str, fmt: str = "auto") -> dict[str, GtPose]:
    """Read ground-truth cameras as ``{image name: (K, R, t)}`` (world-to-camera poses)."""
    path = Path(path)
    if fmt == "auto":
        fmt = detect_gt_format(path)
    readers = {"colmap": read_colmap_gt, "strecha": read_strecha_gt,
               "middlebury": read_middlebury_gt, "bundler": read_bundler_gt}
    if fmt not in readers:
        raise SfmError(f"unknown ground-truth format {fmt!r}: use one of {', '.join(GT_FORMATS)}"
                       " or auto")
    if not path.exists():
        raise SfmError(f"ground truth {path} does not exist")
    return readers[fmt](path)


def detect_gt_format(path: Path) -> str:
    """Guess the ground-truth format of a file or folder from the file names in it."""
    path = Path(path)
    if path.is_file():
        if path.name.endswith("_par.txt"):
            return "middlebury"
        if path.suffix == ".out":
            return "bundler"
    elif path.is_dir():
        names = {p.name for p in path.iterdir()}
        if {"images.txt", "cameras.txt"} <= names or {"images.bin", "cameras.bin"} <= names:
            return "colmap"
        if any(n.endswith(".camera") for n in names) or (path / "gt").is_dir():
            return "strecha"
        if any(n.endswith("_par.txt") for n in names):
            return "middlebury"
        if "bundle.out" in names:
            return "bundler"
    raise SfmError(f"cannot tell the ground-truth format of {path}: pass one of "
                   f"{', '.join(GT_FORMATS)}")


def _rows(text: str) -> list[list[float]]:
    return [[float(v) for v in line.replace(";", " ").split()]
            for line in text.splitlines() if line.strip()]


def read_k(path: Path | str) -> np.ndarray:
    """A ``K.txt``: the 3x3 calibration matrix, one row per line (spaces or ``;``)."""
    k = np.array(_rows(Path(path).read_text()), dtype=np.float64)
    if k.shape != (3, 3):
        raise SfmError(f"{path}: expected 3 rows of 3 numbers, got shape {k.shape}")
    return k


def read_strecha_gt(path: Path) -> dict[str, GtPose]:
    """Strecha's ``<image>.camera`` files: K, distortion, R camera-to-world (rows), C, size."""
    if not any(path.glob("*.camera")) and (path / "gt").is_dir():
        path = path / "gt"
    out = {}
    for f in sorted(path.glob("*.camera")):
        v = np.array([x for row in _rows(f.read_text()) for x in row], dtype=np.float64)
        K, R_wc, C = v[:9].reshape(3, 3), v[12:21].reshape(3, 3), v[21:24]
        R = R_wc.T
        out[f.name[: -len(".camera")]] = (K, R, -R @ C)
    if not out:
        raise SfmError(f"no *.camera files in {path}")
    return out


def read_middlebury_gt(path: Path) -> dict[str, GtPose]:
    """Middlebury's ``*_par.txt``: a count, then ``name k11..k33 r11..r33 t1 t2 t3`` lines."""
    if path.is_dir():
        found = sorted(path.glob("*_par.txt"))
        if not found:
            raise SfmError(f"no *_par.txt in {path}")
        path = found[0]
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    out = {}
    for tok in lines[1:]:
        v = np.array(tok[1:22], dtype=np.float64)
        out[tok[0]] = (v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:21])
    return out


def _image_size(path: Path) -> tuple[int, int] | None:
    if not path.is_file():
        return None
    from PIL import Image

    with Image.open(path) as im:
        return im.size


def read_bundler_gt(path: Path) -> dict[str, GtPose]:
    """Bundler v0.3 ``bundle.out``, cameras in the order of ``list.txt`` (if present, next to
    it) or of the sorted images (in ``images/`` next to it, or the folder itself).

    Bundler's camera looks down -z with y up: ours is ``diag(1,-1,-1)`` times its R and t.
    K has the principal point at the image centre (NaN where the image is not found) and
    ignores Bundler's radial distortion. Cameras with f = 0 were not reconstructed: skipped.
    """
    bundle = path / "bundle.out" if path.is_dir() else path
    folder = bundle.parent
    list_txt = folder / "list.txt"
    if list_txt.is_file():
        files = [folder / ln.split()[0] for ln in list_txt.read_text().splitlines() if ln.strip()]
    else:
        img_dir = folder / "images" if (folder / "images").is_dir() else folder
        files = sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
    lines = [ln for ln in bundle.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    num_cameras = int(lines[0].split()[0])
    if len(files) < num_cameras:
        raise SfmError(f"{bundle} has {num_cameras} cameras but only {len(files)} images listed")
    flip = np.diag([1.0, -1.0, -1.0])
    out = {}
    for i in range(num_cameras):
        v = np.array(_rows("\n".join(lines[1 + 5 * i: 6 + 5 * i])), dtype=np.float64)
        f, R_b, t_b = v[0, 0], v[1:4], v[4]
        if f == 0:
            continue
        size = _image_size(files[i])
        cx, cy = (size[0] / 2, size[1] / 2) if size else (np.nan, np.nan)
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
        out[files[i].name] = (K, flip @ R_b, flip @ t_b)
    return out


def quat_to_rotmat(q: Sequence[float]) -> np.ndarray:
    """COLMAP's quaternion (w, x, y, z) to a rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def camera_matrix(model: str, params: Sequence[float]) -> np.ndarray:
    """K of a COLMAP camera (its distortion parameters are dropped)."""
    p = [float(v) for v in params]
    fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if model in _SINGLE_FOCAL else p[:4]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)


def read_colmap_gt(path: Path) -> dict[str, GtPose]:
    """A COLMAP model folder: text (read here) or binary (via ``sfm_cli.io.colmap_model``)."""
    if not (path / "images.txt").is_file():
        try:
            from .io.colmap_model import read_model
        except ImportError as exc:
            raise SfmError(f"{path}: no images.txt, and no reader for binary models") from exc
        rec = read_model(path)
        return {img.name: (camera_matrix(rec.cameras[img.camera_id].model,
                                         rec.cameras[img.camera_id].params), img.R, img.t)
                for img in rec.images.values()}
    cams = {}
    for ln in (path / "cameras.txt").read_text().splitlines():
        tok = ln.split()
        if tok and not tok[0].startswith("#"):
            cams[int(tok[0])] = camera_matrix(tok[1], tok[4:])
    out = {}
    lines = [ln for ln in (path / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    i = 0
    while i < len(lines):
        tok = lines[i].split()
        i += 1
        if not tok:  # blank lines between entries; each pose line's next line is its points
            continue
        i += 1
        out[tok[9]] = (cams[int(tok[8])], quat_to_rotmat(tok[1:5]), np.array(tok[5:8], float))
    return out


# --- alignment ------------------------------------------------------------------------------
# --- metrics --------------------------------------------------------------------------------
def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle of a rotation matrix, in degrees (atan2 form: accurate near 0 even for a
    slightly non-orthonormal matrix, e.g. one printed with 6 digits)."""
    sin = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return float(np.degrees(np.arctan2(sin, (np.trace(R) - 1) / 2)))


def vector_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle between two vectors, in degrees (0 if either is zero)."""
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return 0.0
    return float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))))


def pose_auc(errors: Sequence[float], thresholds: Sequence[float] = AUC_THRESHOLDS
             ) -> dict[float, float]:
    """Area under the recall-vs-error curve up to each threshold, in percent (0..100).

    The curve is the piecewise-linear one of SuperGlue / the Image Matching Challenge
    (recall i/n at the i-th smallest error); infinite errors are failures.
    """
    e = np.sort(np.asarray(errors, np.float64))
    if len(e) == 0:
        return {t: 0.0 for t in thresholds}
    recall = np.arange(1, len(e) + 1) / len(e)
    e, recall = np.r_[0.0, e], np.r_[0.0, recall]
    out = {}
    for t in thresholds:
        k = int(np.searchsorted(e, t))
        x, y = np.r_[e[:k], t], np.r_[recall[:k], recall[k - 1]]
        out[t] = float(100 * np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2) / t)
    return out


def _stats(v: np.ndarray) -> dict[str, float]:
    if len(v) == 0:
        return {"median": float("inf"), "mean": float("inf"), "max": float("inf")}
    return {"median": float(np.median(v)), "mean": float(np.mean(v)), "max": float(np.max(v))}


def _pose(v: Sequence[np.ndarray]) -> Pose:
    """(R, t) of an ``(R, t)`` or a ``(K, R, t)`` tuple."""
    return np.asarray(v[-2], np.float64), np.asarray(v[-1], np.float64)


def relative_pose_errors(est: Mapping[str, Pose], gt: Mapping[str, Pose]) -> list[float]:
    """Per pair of gt images: max(relative rotation error, relative translation angle), in
    degrees; inf where an image of the pair is not in ``est``."""
    names = sorted(gt)
    errors = []
    for a, b in itertools.combinations(names, 2):
        if a not in est or b not in est:
            errors.append(float("inf"))
            continue
        (Ra, ta), (Rb, tb) = _pose(est[a]), _pose(est[b])
        (Ga, ga), (Gb, gb) = _pose(gt[a]), _pose(gt[b])
        R_rel, G_rel = Rb @ Ra.T, Gb @ Ga.T
        t_rel, g_rel = tb - R_rel @ ta, gb - G_rel @ ga
        errors.append(max(rotation_angle_deg(R_rel.T @ G_rel), vector_angle_deg(t_rel, g_rel)))
    return errors


def evaluate_poses(
    est: Mapping[str, Sequence[np.ndarray]],
    gt: Mapping[str, Sequence[np.ndarray]],
    threshold: float | None = None,
) -> dict[str, Any]:
    """Compare estimated poses with ground truth (values ``(R, t)`` or ``(K, R, t)``).

    Estimated camera centres are aligned to the gt centres by ``robust_align`` (gauge:
    similarity); rotation errors are of ``R_est @ R_align.T`` vs ``R_gt``, centre errors are in
    gt units. Returns num_gt, num_registered, num_inliers, scale, per_image
    ``{name: {"rotation_error_deg", "center_error"}}``, rotation_error_deg and center_error
    (median/mean/max; inf if fewer than 3 images are registered) and auc ``{1,3,5,10: %}``.
    """
    common = sorted(set(est) & set(gt))
    res: dict[str, Any] = {"num_gt": len(gt), "num_registered": len(common), "num_inliers": 0,
                           "scale": float("nan"), "per_image": {}}
    rot_err, ctr_err = np.zeros(0), np.zeros(0)
    if len(common) >= 3:
        E = [_pose(est[n]) for n in common]
        G = [_pose(gt[n]) for n in common]
        c_est = np.array([-R.T @ t for R, t in E])
        c_gt = np.array([-R.T @ t for R, t in G])
        s, Ra, ta, inl = robust_align(c_est, c_gt, threshold)
        ctr_err = np.linalg.norm(s * c_est @ Ra.T + ta - c_gt, axis=1)
        rot_err = np.array([rotation_angle_deg(Re @ Ra.T @ Rg.T)
                            for (Re, _), (Rg, _) in zip(E, G, strict=True)])
        res.update(num_inliers=int(inl.sum()), scale=s)
        res["per_image"] = {n: {"rotation_error_deg": float(r), "center_error": float(c)}
                            for n, r, c in zip(common, rot_err, ctr_err, strict=True)}
    res["rotation_error_deg"] = _stats(rot_err)
    res["center_error"] = _stats(ctr_err)
    res["auc"] = pose_auc(relative_pose_errors(est, gt))
    return res
