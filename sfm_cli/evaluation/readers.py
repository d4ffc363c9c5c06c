"""Ground-truth cameras: Strecha, Middlebury, COLMAP, Bundler and KITTI readers, and format
detection.

    gt = read_gt(Path("../shared/datasets/strecha-fountain-P11/gt"))   # {name: (K, R, t)}
    fmt = detect_gt_format(Path("sample_data/gt"))                      # "colmap"

Poses are world-to-camera (``x_cam = R @ X + t``), as everywhere in the package. Formats:
``colmap`` (model folder), ``strecha`` (``gt/*.camera``), ``middlebury`` (``*_par.txt``),
``bundler`` (``bundle.out``), ``kitti`` (odometry ``poses.txt`` with ``calib.txt``), ``tum``
(``timestamp tx ty tz qx qy qz qw`` lines, associated with the images by their times). Pure
numpy (pillow only to read the image sizes a Bundler file does not hold).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SfmError
from ..geometry.camera_models import to_K
from ..io.colmap_model import read_model

GtPose = tuple[np.ndarray, np.ndarray, np.ndarray]  # (K 3x3, R, t)

GT_FORMATS = ("colmap", "strecha", "middlebury", "bundler", "kitti", "tum")
TUM_MAX_TIME_DIFFERENCE = 0.02  # s: TUM's associate.py default


def read_gt(path: Path | str, fmt: str = "auto", image_times: dict[str, float] | None = None,
            frame_names: list[str] | None = None) -> dict[str, GtPose]:
    """Read ground-truth cameras as ``{image name: (K, R, t)}`` (world-to-camera poses).
    The workspace's images: ``image_times`` (seconds per name) are what a ``tum`` file is
    associated with; ``frame_names`` name the lines of a ``kitti`` file with no images
    beside it."""
    path = Path(path)
    if fmt == "auto":
        fmt = detect_gt_format(path)
    if fmt not in GT_FORMATS:
        raise SfmError(f"unknown ground-truth format {fmt!r}: use one of {', '.join(GT_FORMATS)}"
                       " or auto")
    if not path.exists():
        raise SfmError(f"ground truth {path} does not exist")
    if fmt == "tum":
        if image_times is None:
            raise SfmError(f"ground truth {path}: a TUM trajectory needs the images' times")
        return read_tum_gt(path, image_times)
    if fmt == "kitti":
        return read_kitti_gt(path, frame_names)
    readers = {"colmap": read_colmap_gt, "strecha": read_strecha_gt,
               "middlebury": read_middlebury_gt, "bundler": read_bundler_gt}
    return readers[fmt](path)


def detect_gt_format(path: Path) -> str:
    """Guess the ground-truth format of a file or folder from the file names in it."""
    path = Path(path)
    if path.is_file():
        if path.name.endswith("_par.txt"):
            return "middlebury"
        if path.suffix == ".out":
            return "bundler"
        if path.name == "poses.txt" and (path.parent / "calib.txt").is_file():
            return "kitti"
        if path.name == "groundtruth.txt" or path.suffix == ".tum":  # TUM RGB-D's name
            return "tum"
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
        if {"poses.txt", "calib.txt"} <= names:
            return "kitti"
    raise SfmError(f"cannot tell the ground-truth format of {path}: pass one of "
                   f"{', '.join(GT_FORMATS)}")


def _rows(text: str) -> list[list[float]]:
    return [[float(v) for v in line.replace(";", " ").split()]
            for line in text.splitlines() if line.strip()]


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


def _sorted_images(folder: Path) -> list[Path]:
    """The image files of a folder (not its sub-folders), sorted: the order in which Bundler
    and KITTI number their cameras."""
    from ..io.images import IMAGE_EXTENSIONS  # loads OpenCV: only for these readers

    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)


def read_bundler_gt(path: Path) -> dict[str, GtPose]:
    """Bundler v0.3 ``bundle.out``, cameras in the order of ``list.txt`` (if present, next to
    it) or of the sorted images (in ``images/`` next to it, or the folder itself), with the
    extensions that ``sfm detect`` lists.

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
        files = _sorted_images(folder / "images" if (folder / "images").is_dir() else folder)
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


def read_kitti_gt(path: Path, frame_names: list[str] | None = None) -> dict[str, GtPose]:
    """KITTI odometry poses (per frame the row-major 3x4 camera-to-world ``[R_wc | C]``): the
    ``poses.txt`` of a folder with ``images/`` (or ``image_0/``) and ``calib.txt``, the frames
    named by its sorted images and K from ``calib.txt``'s first (``P0``) line, with or without
    its ``P0:`` label; or, with no images beside it, any such file (KITTI's own
    ``poses/00.txt``) with the names of ``frame_names`` (the workspace's images, see
    ``kitti_lines``), K from a ``calib.txt`` beside it or else NaN."""
    poses = path / "poses.txt" if path.is_dir() else path
    folder = poses.parent
    rows = _rows(poses.read_text())
    bad = next((k for k, r in enumerate(rows) if len(r) != 12), None)
    if bad is not None:
        raise SfmError(f"{poses}: pose {bad + 1} has {len(rows[bad])} numbers, not 12")
    img_dir = next((folder / d for d in ("images", "image_0") if (folder / d).is_dir()), None)
    calib = folder / "calib.txt"
    if img_dir is not None:
        names = [f.name for f in _sorted_images(img_dir)]
        if len(rows) != len(names):
            raise SfmError(f"{poses} has {len(rows)} poses for the {len(names)} images of "
                           f"{img_dir}")
        line_of = {name: k for k, name in enumerate(names)}
    elif frame_names is not None:
        line_of = kitti_lines(frame_names, len(rows), poses)
    else:
        raise SfmError(f"no images/ or image_0/ beside {poses}: frames cannot be named")
    # the dataset's layout holds its calibration; a poses file alone may have none
    K = _kitti_K(calib) if calib.is_file() or img_dir is not None else np.full((3, 3), np.nan)
    out = {}
    for name, line in line_of.items():
        pose = np.array(rows[line]).reshape(3, 4)
        R = pose[:, :3].T
        out[name] = (K.copy(), R, -R @ pose[:, 3])
    return out


def _kitti_K(calib: Path) -> np.ndarray:
    """K of the first (``P0``) line of a KITTI ``calib.txt``, with or without its label."""
    lines = [ln.split(":")[-1].split() for ln in calib.read_text().splitlines()
             if ln.strip()] if calib.is_file() else []
    if not lines or len(lines[0]) != 12:
        raise SfmError(f"{calib} has no P0 line of 12 numbers: the camera's K is unknown")
    return np.array(lines[0], dtype=np.float64).reshape(3, 4)[:, :3]


def kitti_lines(names: list[str], num_lines: int, poses: Path) -> dict[str, int]:
    """The line of a KITTI poses file that each image name takes: the frame number it holds
    (KITTI's ``000042.png`` is line 42) where every name is one within the file, else its
    rank in name order when there are as many names as lines."""
    stems = [Path(n).stem for n in names]
    if names and all(s.isdigit() and int(s) < num_lines for s in stems):
        return {n: int(s) for n, s in zip(names, stems)}
    if len(names) != num_lines:
        raise SfmError(f"{poses} has {num_lines} poses for the {len(names)} images of "
                       "the workspace, whose names are not its frame numbers")
    return {n: k for k, n in enumerate(sorted(names))}


def read_tum_gt(path: Path, image_times: dict[str, float],
                max_difference: float = TUM_MAX_TIME_DIFFERENCE) -> dict[str, GtPose]:
    """A TUM trajectory: each image takes the pose nearest its time within
    ``max_difference`` s (one pose per image); images without one are not in the ground
    truth. K is unknown (NaN). An error when no image finds a pose."""
    from ..io.trajectory import associate, read_tum

    times, R, t = read_tum(path)
    names = list(image_times)
    image_t = np.array([image_times[n] for n in names], np.float64)
    match = associate(image_t, times, max_difference)
    if not (match >= 0).any():
        span = (f"{image_t.min():.3f}-{image_t.max():.3f} s" if len(image_t)
                else "no images")
        raise SfmError(f"{path}: no pose within {max_difference} s of an image's time (the "
                       f"poses' {times.min():.3f}-{times.max():.3f} s, the images' {span}): "
                       "the images' times come from their names or `--fps`")
    K = np.full((3, 3), np.nan)
    return {n: (K, R[m], t[m]) for n, m in zip(names, match) if m >= 0}


def read_colmap_gt(path: Path) -> dict[str, GtPose]:
    """A COLMAP model folder, binary or text (a complete model: cameras, images, points3D)."""
    rec = read_model(path)
    try:
        K = {cam.camera_id: to_K(cam.model, cam.params) for cam in rec.cameras.values()}
    except ValueError as err:
        raise SfmError(f"ground truth {path}: {err}") from err
    return {img.name: (K[img.camera_id], img.R, img.t) for img in rec.images.values()}
