"""COLMAP's ``database.db`` (SQLite), written and read with Python's sqlite3.

The tables are those of COLMAP's src/colmap/scene/database.cc that every COLMAP since 3.x
reads (newer ones add ``rigs``, ``frames``, ``pose_priors`` and columns when they open the file,
with one rig per camera and one frame per image):

    cameras(camera_id, model, width, height, params BLOB f64, prior_focal_length)
    images(image_id, name, camera_id)                       ids 1..2^31-2
    keypoints(image_id, rows, cols, data BLOB f32)          rows x 6: x y a11 a12 a21 a22
    descriptors(image_id, rows, cols, data BLOB u8)         rows x 128
    matches(pair_id, rows, cols, data BLOB u32)             rows x 2 keypoint indices
    two_view_geometries(pair_id, rows, cols, data, config, F, E, H, qvec, tvec)

``pair_id = 2147483647 * image_id1 + image_id2`` with ``image_id1 < image_id2``; the match
columns are in that order and F, E, H (f64, row-major) map image 1 to image 2
(``x2^T F x1 = 0``); qvec (w, x, y, z) and tvec are cam2_from_cam1. Keypoints are in COLMAP's
pixels (top-left centre at 0.5, 0.5), as ours; the affine shape is COLMAP's
``FeatureKeypoint(x, y, scale, orientation)``.

    write_database(path, cameras, images, pairs)
    db = read_database(path)
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SfmError

MAX_IMAGE_ID = 2147483647  # COLMAP's kMaxNumImages: image ids are below it
# COLMAP's TwoViewGeometry::ConfigurationType values.
CONFIG_IDS = {"undefined": 0, "degenerate": 1, "calibrated": 2, "uncalibrated": 3,
              "planar": 4, "panoramic": 5, "planar_or_panoramic": 6, "watermark": 7,
              "multiple": 8, "calibrated_rig": 9}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS cameras
   (camera_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, model INTEGER NOT NULL,
    width INTEGER NOT NULL, height INTEGER NOT NULL, params BLOB,
    prior_focal_length INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS images
   (image_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, name TEXT NOT NULL UNIQUE,
    camera_id INTEGER NOT NULL,
    CONSTRAINT image_id_check CHECK(image_id >= 0 and image_id < 2147483647),
    FOREIGN KEY(camera_id) REFERENCES cameras(camera_id));
CREATE UNIQUE INDEX IF NOT EXISTS index_name ON images(name);
CREATE TABLE IF NOT EXISTS keypoints
   (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL,
    data BLOB, FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE);
CREATE TABLE IF NOT EXISTS descriptors
   (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL,
    data BLOB, FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE);
CREATE TABLE IF NOT EXISTS matches
   (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL,
    data BLOB);
CREATE TABLE IF NOT EXISTS two_view_geometries
   (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL,
    data BLOB, config INTEGER NOT NULL, F BLOB, E BLOB, H BLOB, qvec BLOB, tvec BLOB);
"""


def pair_id(image_id1: int, image_id2: int) -> int:
    """COLMAP's pair id (the smaller image id first)."""
    a, b = sorted((int(image_id1), int(image_id2)))
    return MAX_IMAGE_ID * a + b


def image_ids_of(pair: int) -> tuple[int, int]:
    return int(pair // MAX_IMAGE_ID), int(pair % MAX_IMAGE_ID)


@dataclass
class DbCamera:
    camera_id: int
    model_id: int
    width: int
    height: int
    params: np.ndarray
    prior_focal_length: bool


@dataclass
class DbImage:
    image_id: int
    name: str
    camera_id: int
    keypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float32))
    # (N, 4): x, y, scale, orientation
    descriptors: np.ndarray | None = None  # (N, 128) uint8


@dataclass
class DbPair:
    """One pair in image-id order: its putative matches and, once verified, its geometry."""

    image_id1: int
    image_id2: int
    matches: np.ndarray  # (K, 2) keypoint indices
    inliers: np.ndarray | None = None  # (L, 2); None: no two_view_geometries row
    config: int = 0
    F: np.ndarray | None = None
    E: np.ndarray | None = None
    H: np.ndarray | None = None
    qvec: np.ndarray | None = None
    tvec: np.ndarray | None = None


@dataclass
class Database:
    cameras: dict[int, DbCamera]
    images: dict[int, DbImage]
    pairs: list[DbPair]


def keypoints_to_affine(keypoints: np.ndarray) -> np.ndarray:
    """(N, 4) x, y, scale, orientation to COLMAP's (N, 6) x, y, a11, a12, a21, a22."""
    kp = np.asarray(keypoints, np.float64).reshape(-1, 4)
    c, s = np.cos(kp[:, 3]), np.sin(kp[:, 3])
    return np.column_stack([kp[:, 0], kp[:, 1], kp[:, 2] * c, -kp[:, 2] * s,
                            kp[:, 2] * s, kp[:, 2] * c]).astype(np.float32)


def keypoints_from_blob(data: np.ndarray) -> np.ndarray:
    """COLMAP's (N, 2), (N, 4) or (N, 6) keypoints to (N, 4) x, y, scale, orientation (COLMAP's
    ComputeScale and ComputeOrientation of the affine shape)."""
    n, cols = data.shape
    out = np.zeros((n, 4), np.float32)
    out[:, :2] = data[:, :2]
    if cols == 2:
        out[:, 2] = 1.0
    elif cols == 4:
        out[:, 2:] = data[:, 2:4]
    elif cols == 6:
        a11, a12, a21, a22 = data[:, 2], data[:, 3], data[:, 4], data[:, 5]
        out[:, 2] = 0.5 * (np.hypot(a11, a21) + np.hypot(a12, a22))
        out[:, 3] = np.arctan2(a21, a11)
    else:
        raise ValueError(f"keypoints with {cols} columns")
    return out


def _blob(array: np.ndarray | None, dtype: str) -> bytes | None:
    if array is None or not np.all(np.isfinite(array)):
        return None
    return np.ascontiguousarray(array, dtype).tobytes()


def write_database(path: Path, cameras: Iterable[DbCamera], images: Iterable[DbImage],
                   pairs: Iterable[DbPair]) -> None:
    """Write a new database at ``path`` (a file that must not exist yet: use atomic_path).
    Pairs and images are consumed one at a time, so memory stays at one image's features."""
    con = sqlite3.connect(path)
    try:
        with con:  # one transaction: committed at the end, rolled back on an error
            _write_tables(con, cameras, images, pairs)
    finally:
        con.close()


def _write_tables(con: sqlite3.Connection, cameras: Iterable[DbCamera],
                  images: Iterable[DbImage], pairs: Iterable[DbPair]) -> None:
    con.executescript(_SCHEMA)
    for cam in cameras:
        con.execute("INSERT INTO cameras VALUES (?, ?, ?, ?, ?, ?)",
                    (cam.camera_id, cam.model_id, cam.width, cam.height,
                     _blob(cam.params, "<f8"), int(cam.prior_focal_length)))
    for im in images:
        if not 0 < im.image_id < MAX_IMAGE_ID:
            raise ValueError(f"image id {im.image_id} outside COLMAP's range")
        con.execute("INSERT INTO images VALUES (?, ?, ?)", (im.image_id, im.name,
                                                            im.camera_id))
        affine = keypoints_to_affine(im.keypoints)
        con.execute("INSERT INTO keypoints VALUES (?, ?, ?, ?)",
                    (im.image_id, len(affine), 6, affine.tobytes()))
        if im.descriptors is not None:
            desc = np.ascontiguousarray(im.descriptors, np.uint8)
            con.execute("INSERT INTO descriptors VALUES (?, ?, ?, ?)",
                        (im.image_id, len(desc), desc.shape[1], desc.tobytes()))
    for p in pairs:
        if not p.image_id1 < p.image_id2:
            raise ValueError(f"pair ({p.image_id1}, {p.image_id2}): ids not in order")
        pid = pair_id(p.image_id1, p.image_id2)
        matches = np.ascontiguousarray(p.matches, np.uint32).reshape(-1, 2)
        con.execute("INSERT INTO matches VALUES (?, ?, ?, ?)",
                    (pid, len(matches), 2, matches.tobytes()))
        if p.inliers is None:
            continue
        inliers = np.ascontiguousarray(p.inliers, np.uint32).reshape(-1, 2)
        con.execute("INSERT INTO two_view_geometries VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (pid, len(inliers), 2, inliers.tobytes(), int(p.config),
                     _blob(p.F, "<f8"), _blob(p.E, "<f8"), _blob(p.H, "<f8"),
                     _blob(p.qvec, "<f8"), _blob(p.tvec, "<f8")))


def _array(data: bytes | None, dtype: str, rows: int, cols: int) -> np.ndarray:
    if not data or rows == 0:
        return np.zeros((rows, cols), dtype)
    array = np.frombuffer(data, dtype)
    if array.size != rows * cols:
        raise ValueError(f"a blob of {array.size} values for {rows} x {cols}")
    return array.reshape(rows, cols)


def _matrix(data: bytes | None, shape: tuple[int, ...]) -> np.ndarray | None:
    if not data:
        return None
    return np.frombuffer(data, "<f8").reshape(shape).copy()


def read_database(path: Path) -> Database:
    """Every camera, image (with keypoints and descriptors) and pair of a COLMAP database; a
    pair's match columns and matrices are turned to the order of its image ids."""
    path = Path(path)
    if not path.is_file():
        raise SfmError(f"{path}: no such database")
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    except sqlite3.Error as err:
        raise SfmError(f"{path}: cannot open it as an SQLite database ({err})") from err
    try:
        cameras = {int(cid): DbCamera(int(cid), int(model), int(w), int(h),
                                      np.frombuffer(params, "<f8").copy(), bool(prior))
                   for cid, model, w, h, params, prior in con.execute(
                       "SELECT camera_id, model, width, height, params, prior_focal_length "
                       "FROM cameras")}
        images = {int(iid): DbImage(int(iid), name, int(cid)) for iid, name, cid in
                  con.execute("SELECT image_id, name, camera_id FROM images")}
        for iid, rows, cols, data in con.execute("SELECT image_id, rows, cols, data "
                                                 "FROM keypoints"):
            if iid in images:
                images[iid].keypoints = keypoints_from_blob(_array(data, "<f4", rows, cols))
        for iid, rows, cols, data in con.execute("SELECT image_id, rows, cols, data "
                                                 "FROM descriptors"):
            if iid in images:
                images[iid].descriptors = _array(data, "u1", rows, cols)
        pairs = {int(pid): DbPair(*image_ids_of(pid), _array(data, "<u4", rows, cols))
                 for pid, rows, cols, data in con.execute("SELECT pair_id, rows, cols, data "
                                                          "FROM matches")}
        for pid, rows, cols, data, config, F, E, H, qvec, tvec in con.execute(
                "SELECT pair_id, rows, cols, data, config, F, E, H, qvec, tvec "
                "FROM two_view_geometries"):
            pair = pairs.setdefault(int(pid), DbPair(*image_ids_of(pid), np.zeros((0, 2))))
            pair.inliers = _array(data, "<u4", rows, cols)
            pair.config = int(config)
            pair.F, pair.E, pair.H = (_matrix(m, (3, 3)) for m in (F, E, H))
            pair.qvec, pair.tvec = _matrix(qvec, (4,)), _matrix(tvec, (3,))
    except (sqlite3.Error, ValueError, TypeError) as err:
        raise SfmError(f"{path}: not a COLMAP database or corrupted ({err})") from err
    finally:
        con.close()
    return Database(cameras, images, [pairs[k] for k in sorted(pairs)])
