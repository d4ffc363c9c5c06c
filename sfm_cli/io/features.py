"""``features.h5``: keypoints, descriptors and camera priors of every image (stage `detect`).

Layout (HDF5)::

    /                        attrs: format_version (sfm_cli.WORKSPACE_FORMAT_VERSION),
                                    kind = "features", sfm_cli_version,
                                    detect_options (JSON of the options the keypoints depend on),
                                    features_hash (see features_fingerprint)
    /images/<quote(name)>    one group per image; the name is urllib.parse.quote(name, safe="")
                             so that "a/b c.jpg" is the single group "a%2Fb%20c.jpg"
        keypoints   (N, 4) float32  x, y, scale, orientation
        descriptors (N, 128) uint8  RootSIFT
        colors      (N, 3) uint8    RGB of the pixel under the keypoint
        attrs: name (the image path relative to the image folder, posix), width, height,
               content_hash (sha256 of the file), camera_id, exif_focal (pixels, NaN if none),
               exif_make_model ("" if none), exif_orientation (the EXIF Orientation tag,
               1..8; 1 when absent; recorded only: the pixels are used as stored),
               mask_hash (sha256 of the image's mask file, "" without one),
               masked_keypoints (how many keypoints the mask removed), and gps (EXIF GPS:
               latitude, longitude in degrees, altitude in metres, NaN if the file has
               none; only on images with a GPS position)
    /cameras/<camera_id>     one group per camera (ids 1, 2, ...)
        attrs: model (COLMAP name), width, height, params (float64, COLMAP's order),
               prior_source ("camera_params" | "intrinsics_file" | "exif" | "default"),
               known (True when the intrinsics were given: camera_params or an intrinsics
               file; matching then estimates E, and bundle adjustment keeps them fixed)

Keypoints are in full-resolution pixels in COLMAP's convention (centre of the top-left pixel at
(0.5, 0.5)): ``x = (x_opencv + 0.5) * sx`` where ``sx = width / resized_width``. ``scale`` is
the SIFT sigma in full-resolution pixels (OpenCV's ``size / 2``, times the resize factor) and
``orientation`` is OpenCV's angle in radians, measured in image coordinates (x right, y down).
The rows are sorted by decreasing SIFT response.

Descriptors are RootSIFT stored as COLMAP stores them: L1-normalise the SIFT vector, take the
square root (the result has unit L2 norm), multiply by 512, round and clip to 255.

    fs = read_features(ws.features_path)              # FeatureSet
    fs.images["0001.jpg"].keypoints[:, :2]             # (N, 2)
    fs.cameras[fs.images["0001.jpg"].camera_id].params
    with FeatureFile(ws.features_path) as ff:          # lazy, one image at a time
        kp = ff.image("0001.jpg").keypoints
"""

from __future__ import annotations

import hashlib
import json
import math
import posixpath
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO
from urllib.parse import quote

import h5py
import numpy as np

from .. import WORKSPACE_FORMAT_VERSION, __version__
from ..errors import MissingInputError, SfmError
from ..geometry import camera_models
from ..options import CameraOptions, parse_camera_params
from ..scene.camera_prior import CameraPrior

KIND = "features"


def group_name(name: str) -> str:
    """The HDF5 group name of an image name (one path component, no '/')."""
    return quote(name, safe="")


@dataclass
class ImageFeatures:
    name: str
    width: int
    height: int
    content_hash: str
    camera_id: int
    exif_focal: float  # pixels, NaN if the file has none
    keypoints: np.ndarray  # (N, 4) float32: x, y, scale, orientation (rad)
    descriptors: np.ndarray | None  # (N, 128) uint8 RootSIFT; None when not loaded
    colors: np.ndarray  # (N, 3) uint8 RGB
    exif_make_model: str = ""
    exif_orientation: int = 1  # EXIF Orientation tag, recorded only (pixels used as stored)
    mask_hash: str = ""  # sha256 of the mask file the keypoints were filtered by, "" if none
    masked_keypoints: int = 0  # keypoints the mask removed
    gps: tuple[float, float, float] | None = None  # EXIF latitude, longitude (deg), altitude
    # `sfm track` only: the track of each keypoint, and whether the frame is a keyframe
    # (the frames between keyframes have no pairs; bundle-adjust localizes them by tracks)
    track_ids: np.ndarray | None = None  # (N,) int64
    keyframe: bool = True

    @property
    def num_keypoints(self) -> int:
        return len(self.keypoints)

    @property
    def source_hash(self) -> str:
        """What the keypoints were detected from: the file's content hash, and its mask's when
        it has one (what matches and features_hash depend on)."""
        return f"{self.content_hash}+mask:{self.mask_hash}" if self.mask_hash else \
            self.content_hash


@dataclass
class FeatureSet:
    images: dict[str, ImageFeatures]
    cameras: dict[int, CameraPrior]
    detect_options: dict[str, Any] = field(default_factory=dict)
    features_hash: str = ""

    def camera_of(self, name: str) -> CameraPrior:
        return self.cameras[self.images[name].camera_id]


def features_fingerprint(images: Iterable[tuple[str, str]], detect_options: dict[str, Any]) -> str:
    """sha256 of the (name, content_hash) pairs and the detection options.

    Two features files with the same fingerprint hold the same keypoints; matches.h5 records
    the fingerprint of the features it was computed from.
    """
    data = {"detect_options": detect_options, "images": sorted([n, h] for n, h in images)}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


# --- writing ------------------------------------------------------------------------------
class _H5Handle:
    """An open h5py file in ``self._f``, closed once by ``close()`` or a ``with`` block."""

    _f: h5py.File | None = None

    def __enter__(self):  # returns the subclass instance
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


class FeatureWriter(_H5Handle):
    """Write features.h5 one image at a time (bounded memory), the cameras at the end.

        with FeatureWriter(tmp, detect_options) as w:
            w.add(image_features)                 # camera_id may be set later, in finish()
            fingerprint = w.finish(cameras, camera_of)
    """

    def __init__(self, path: Path, detect_options: dict[str, Any]):
        self.path = Path(path)
        self.detect_options = detect_options
        self._hashes: dict[str, str] = {}
        self._f = h5py.File(self.path, "w")
        self._f.attrs["format_version"] = WORKSPACE_FORMAT_VERSION
        self._f.attrs["kind"] = KIND
        self._f.attrs["sfm_cli_version"] = __version__
        self._f.attrs["detect_options"] = json.dumps(detect_options, sort_keys=True)
        self._images = self._f.create_group("images")

    def add(self, im: ImageFeatures) -> None:
        if im.descriptors is None:
            raise ValueError(f"{im.name}: descriptors are required to write features")
        if im.name in self._hashes:
            raise ValueError(f"{im.name}: written twice")
        g = self._images.create_group(group_name(im.name))
        g.create_dataset("keypoints", data=np.asarray(im.keypoints, np.float32).reshape(-1, 4))
        g.create_dataset("descriptors", data=np.asarray(im.descriptors, np.uint8).reshape(-1, 128))
        g.create_dataset("colors", data=np.asarray(im.colors, np.uint8).reshape(-1, 3))
        if im.track_ids is not None:
            g.create_dataset("track_ids", data=np.asarray(im.track_ids, np.int64).reshape(-1))
            g.attrs["keyframe"] = bool(im.keyframe)
        g.attrs["name"] = im.name
        g.attrs["width"] = int(im.width)
        g.attrs["height"] = int(im.height)
        g.attrs["content_hash"] = im.content_hash
        g.attrs["camera_id"] = int(im.camera_id)
        g.attrs["exif_focal"] = float(im.exif_focal)
        g.attrs["exif_make_model"] = im.exif_make_model
        g.attrs["exif_orientation"] = int(im.exif_orientation)
        g.attrs["mask_hash"] = im.mask_hash
        g.attrs["masked_keypoints"] = int(im.masked_keypoints)
        if im.gps is not None:
            g.attrs["gps"] = np.asarray(im.gps, np.float64)
        self._hashes[im.name] = im.source_hash

    def finish(self, cameras: dict[int, CameraPrior],
               camera_of: dict[str, int] | None = None) -> str:
        """Write the cameras (and each image's camera_id from ``camera_of``); close the file."""
        if camera_of is not None:
            for name in self._hashes:
                self._images[group_name(name)].attrs["camera_id"] = int(camera_of[name])
        g_cams = self._f.create_group("cameras")
        for cam_id in sorted(cameras):
            cam = cameras[cam_id]
            g = g_cams.create_group(str(cam_id))
            g.attrs["model"] = cam.model
            g.attrs["width"] = int(cam.width)
            g.attrs["height"] = int(cam.height)
            g.attrs["params"] = np.asarray(cam.params, np.float64)
            g.attrs["prior_source"] = cam.prior_source
            g.attrs["known"] = bool(cam.known)
        fingerprint = features_fingerprint(self._hashes.items(), self.detect_options)
        self._f.attrs["features_hash"] = fingerprint
        self.close()
        return fingerprint


def write_features(path: Path, images: Iterable[ImageFeatures], cameras: dict[int, CameraPrior],
                   detect_options: dict[str, Any]) -> str:
    """Write features.h5 at ``path`` (use ``ws.atomic_path``); returns its features_hash."""
    with FeatureWriter(path, detect_options) as w:
        for im in images:
            w.add(im)
        return w.finish(cameras)


# --- detection checkpoints ----------------------------------------------------------------
# One small .npz per finished image, so that an interrupted `sfm detect` resumes (see
# sfm_cli.stages.detect). Each is written under a temporary name and renamed, is named by
# checkpoint_key and holds that key and a sha256 of its arrays: a file that is truncated,
# corrupted, of another image version or of other options is never trusted.
CHECKPOINT_VERSION = 1


def checkpoint_key(name: str, content_hash: str, detect_options: dict[str, Any],
                   mask_hash: str = "") -> str:
    """The file stem of an image's checkpoint: sha256 of the image name, its content hash,
    its mask's, the detection options and the layout versions."""
    data = {"name": name, "content_hash": content_hash, "detect_options": detect_options,
            "format_version": WORKSPACE_FORMAT_VERSION, "checkpoint_version": CHECKPOINT_VERSION,
            "mask_hash": mask_hash}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def _arrays_digest(*arrays: np.ndarray) -> str:
    digest = hashlib.sha256()
    for a in arrays:
        digest.update(f"{a.dtype.str}{a.shape}".encode())
        digest.update(np.ascontiguousarray(a).data)
    return digest.hexdigest()


def write_checkpoint(file: BinaryIO, im: ImageFeatures, key: str) -> None:
    """Write one image's features (all but the camera id) as .npz to the open ``file``.

    The caller writes to a temporary name and renames (``ws.atomic_path``), so a checkpoint
    under its final name is complete unless the disk lost it; :func:`read_checkpoint` checks.
    """
    if im.descriptors is None:
        raise ValueError(f"{im.name}: descriptors are required to write a checkpoint")
    kp = np.ascontiguousarray(im.keypoints, np.float32).reshape(-1, 4)
    desc = np.ascontiguousarray(im.descriptors, np.uint8).reshape(-1, 128)
    colors = np.ascontiguousarray(im.colors, np.uint8).reshape(-1, 3)
    meta = {"key": key, "name": im.name, "width": int(im.width), "height": int(im.height),
            "content_hash": im.content_hash,
            "exif_focal": None if math.isnan(im.exif_focal) else float(im.exif_focal),
            "exif_make_model": im.exif_make_model, "exif_orientation": int(im.exif_orientation),
            "mask_hash": im.mask_hash, "masked_keypoints": int(im.masked_keypoints),
            # NaN is no JSON: an unknown altitude is written as None
            "gps": None if im.gps is None else [None if math.isnan(v) else v for v in im.gps],
            "digest": _arrays_digest(kp, desc, colors)}
    np.savez(file, keypoints=kp, descriptors=desc, colors=colors, meta=np.array(json.dumps(meta)))


def read_checkpoint(path: Path, key: str) -> ImageFeatures | None:
    """The features in checkpoint ``path`` if it is complete and the one of ``key``, else None.

    None for a missing, truncated or corrupted file (zip CRCs and the arrays' sha256), or one
    of another image, image version or detection options (``key``): the image is detected.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"][()]))
            kp, desc, colors = z["keypoints"], z["descriptors"], z["colors"]
        if not isinstance(meta, dict) or meta.get("key") != key:
            return None
        if (kp.dtype != np.float32 or desc.dtype != np.uint8 or colors.dtype != np.uint8
                or kp.ndim != 2 or kp.shape[1] != 4 or desc.shape != (len(kp), 128)
                or colors.shape != (len(kp), 3)
                or meta.get("digest") != _arrays_digest(kp, desc, colors)):
            return None
        focal = meta["exif_focal"]
        return ImageFeatures(
            name=str(meta["name"]), width=int(meta["width"]), height=int(meta["height"]),
            content_hash=str(meta["content_hash"]), camera_id=0,
            exif_focal=math.nan if focal is None else float(focal),
            keypoints=kp, descriptors=desc, colors=colors,
            exif_make_model=str(meta["exif_make_model"]),
            exif_orientation=int(meta["exif_orientation"]),
            mask_hash=str(meta["mask_hash"]), masked_keypoints=int(meta["masked_keypoints"]),
            gps=None if meta["gps"] is None else tuple(
                math.nan if v is None else float(v) for v in meta["gps"]))
    except Exception:  # any unreadable file (zip, JSON, missing key, ...) is not a checkpoint
        return None


# --- reading ------------------------------------------------------------------------------
def check_layout(f: h5py.File, path: Path, kind: str, producer: str) -> None:
    """Raise SfmError unless the open file is a ``kind`` file of this layout version."""
    attrs = f.attrs
    if "format_version" not in attrs or "kind" not in attrs:
        raise SfmError(f"{path} is corrupted or not an sfm-cli {kind} file "
                       f"(no format_version): run `sfm {producer}`")
    file_kind = _text(attrs["kind"])
    if file_kind != kind:
        raise SfmError(f"{path} is a {file_kind!r} file, not a {kind} file: run `sfm {producer}`")
    version = int(attrs["format_version"])
    if version != WORKSPACE_FORMAT_VERSION:
        raise SfmError(f"{path} was written by layout version {version}, this sfm-cli reads "
                       f"version {WORKSPACE_FORMAT_VERSION}: re-run `sfm {producer}`")


def open_h5(path: Path, kind: str, producer: str) -> h5py.File:
    """Open an sfm-cli HDF5 file for reading, with an actionable error when it is not one."""
    path = Path(path)
    if not path.exists():
        raise MissingInputError(path, producer)
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        if err.errno is not None:  # permission, open files, I/O: the machine's, not the file's
            raise
        raise SfmError(f"{path} is corrupted or not an HDF5 file ({err}): "
                       f"run `sfm {producer}`") from err
    try:
        check_layout(f, path, kind, producer)
    except BaseException:
        f.close()
        raise
    return f


def check_features_file(path: Path) -> None:
    """Raise SfmError (naming the file and `sfm detect`) unless ``path`` is a valid features.h5."""
    with FeatureFile(path) as ff:
        ff.cameras()
        for name in ff.names():
            ff.image(name, descriptors=False)


class StageFile(_H5Handle):
    """An open HDF5 file of one stage; every error names the file and the stage making it."""

    kind = ""
    producer = ""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._f: h5py.File | None = open_h5(self.path, self.kind, self.producer)

    def _group(self, name: str) -> h5py.Group:
        g = self._f.get(name)
        if not isinstance(g, h5py.Group):
            raise SfmError(f"{self.path} is corrupted (no {name}/ group): "
                           f"run `sfm {self.producer}`")
        return g

    def _corrupted(self, err: BaseException) -> SfmError:
        return SfmError(f"{self.path} is corrupted ({type(err).__name__}: {err}): "
                        f"run `sfm {self.producer}`")


class FeatureFile(StageFile):
    """Lazy read access to features.h5: ``with FeatureFile(p) as ff: ff.image(name)``."""

    kind = KIND
    producer = "detect"

    def __init__(self, path: Path):
        super().__init__(path)
        try:
            self._images = self._group("images")
            self._cameras = self._group("cameras")
            self.detect_options = json.loads(_text(self._f.attrs.get("detect_options", "{}")))
            self.features_hash = _text(self._f.attrs.get("features_hash", ""))
            self._index = {_text(g.attrs["name"]): key for key, g in self._images.items()}
        except (KeyError, ValueError, OSError, TypeError) as err:
            self.close()
            raise self._corrupted(err) from err
        except BaseException:
            self.close()
            raise

    def names(self) -> list[str]:
        return sorted(self._index)

    def __contains__(self, name: str) -> bool:
        return name in self._index

    def image(self, name: str, descriptors: bool = True) -> ImageFeatures:
        if name not in self._index:
            raise SfmError(f"{self.path} has no image {name!r}: run `sfm detect`")
        try:
            g = self._images[self._index[name]]
            a = g.attrs
            kp = np.asarray(g["keypoints"][()], np.float32).reshape(-1, 4)
            desc = np.asarray(g["descriptors"][()], np.uint8) if descriptors else None
            colors = np.asarray(g["colors"][()], np.uint8).reshape(-1, 3)
            if desc is not None and desc.shape != (len(kp), 128):
                raise ValueError(f"descriptors of {name} have shape {desc.shape}")
            if len(colors) != len(kp):
                raise ValueError(f"colors of {name} have {len(colors)} rows")
            track_ids = np.asarray(g["track_ids"][()], np.int64) if "track_ids" in g else None
            if track_ids is not None and track_ids.shape != (len(kp),):
                raise ValueError(f"track_ids of {name} have shape {track_ids.shape}")
            return ImageFeatures(
                name=name, width=int(a["width"]), height=int(a["height"]),
                content_hash=_text(a["content_hash"]), camera_id=int(a["camera_id"]),
                exif_focal=float(a.get("exif_focal", math.nan)),
                keypoints=kp, descriptors=desc, colors=colors,
                exif_make_model=_text(a.get("exif_make_model", "")),
                exif_orientation=int(a.get("exif_orientation", 1)),
                mask_hash=_text(a.get("mask_hash", "")),
                masked_keypoints=int(a.get("masked_keypoints", 0)),
                gps=_gps(a.get("gps")), track_ids=track_ids,
                keyframe=bool(a.get("keyframe", True)))
        except (KeyError, ValueError, OSError, TypeError) as err:
            raise self._corrupted(err) from err

    def between_keyframes(self) -> list[str]:
        """The tracked frames that are not keyframes (only their attributes are read)."""
        try:
            return sorted(n for n, key in self._index.items()
                          if not bool(self._images[key].attrs.get("keyframe", True)))
        except (KeyError, ValueError, OSError, TypeError) as err:
            raise self._corrupted(err) from err

    def cameras(self) -> dict[int, CameraPrior]:
        cams = {}
        try:
            for key, g in self._cameras.items():
                a = g.attrs
                cams[int(key)] = CameraPrior(
                    camera_id=int(key), model=_text(a["model"]), width=int(a["width"]),
                    height=int(a["height"]), params=np.asarray(a["params"], np.float64),
                    prior_source=_text(a["prior_source"]), known=bool(a["known"]))
        except (KeyError, ValueError, OSError, TypeError) as err:
            raise self._corrupted(err) from err
        return dict(sorted(cams.items()))


def read_image_names(path: Path) -> list[str]:
    """The sorted image names of features.h5 (nothing else is read)."""
    with FeatureFile(path) as ff:
        return ff.names()


def read_features(path: Path, descriptors: bool = True) -> FeatureSet:
    """Read all of features.h5 (descriptors are left out, as None, with descriptors=False)."""
    with FeatureFile(path) as ff:
        images = {name: ff.image(name, descriptors) for name in ff.names()}
        cameras = ff.cameras()
        for im in images.values():
            if im.camera_id not in cameras:
                raise SfmError(f"{ff.path} is corrupted (image {im.name} has camera "
                               f"{im.camera_id}, which is not in cameras/): run `sfm detect`")
        return FeatureSet(images, cameras, ff.detect_options, ff.features_hash)


def _gps(value: Any) -> tuple[float, float, float] | None:
    if value is None:
        return None
    lat, lon, alt = (float(v) for v in np.asarray(value, np.float64).reshape(3))
    return lat, lon, alt


def _text(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


# --- camera priors ------------------------------------------------------------------------
@dataclass
class ImageSize:
    """What camera assignment needs to know about one image."""

    name: str
    width: int
    height: int
    exif_focal: float | None = None
    exif_make_model: str = ""


@dataclass
class Intrinsics:
    """Known intrinsics from camera_params or a file: a COLMAP model and its params."""

    model: str
    params: np.ndarray
    source: str  # "camera_params" | "intrinsics_file"


def read_intrinsics_file(path: Path, camera_model: str = "SIMPLE_RADIAL") -> Intrinsics:
    """A 3x3 K (rows on lines; values separated by spaces, ';' or ',') or a COLMAP cameras.txt.

    cameras.txt: its first camera, with its model and params. K: params for ``camera_model``
    (``camera_models.from_K``: fx, fy or f = (fx + fy) / 2, zero distortion; the default
    SIMPLE_RADIAL becomes PINHOLE: a known K leaves no distortion to estimate).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise SfmError(f"intrinsics file {path}: cannot read it: {err.strerror or err}") from err
    rows = [line.split("#", 1)[0].replace(";", " ").replace(",", " ").split()
            for line in text.splitlines()]
    rows = [r for r in rows if r]
    if rows and len(rows[0]) >= 4 and rows[0][1].upper() in camera_models.CAMERA_MODELS:
        return _cameras_txt(path, rows[0])
    try:
        values = [[float(v) for v in r] for r in rows]
    except ValueError as err:
        raise SfmError(f"intrinsics file {path}: neither a 3x3 K nor a COLMAP cameras.txt "
                       f"({err})") from err
    if len(values) == 1 and len(values[0]) == 9:
        values = [values[0][0:3], values[0][3:6], values[0][6:9]]
    if len(values) != 3 or any(len(r) != 3 for r in values):
        raise SfmError(f"intrinsics file {path}: expected a 3x3 K (3 rows of 3 numbers), got "
                       f"{len(values)} rows of {[len(r) for r in values]} numbers")
    K = np.array(values, dtype=np.float64)
    if not np.all(np.isfinite(K)) or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9 or K[2, 2] <= 0:
        raise SfmError(f"intrinsics file {path}: the last row of K must be 0 0 1, got {K[2]}")
    K = K / K[2, 2]
    fx, fy = K[0, 0], K[1, 1]
    if fx <= 0 or fy <= 0:
        raise SfmError(f"intrinsics file {path}: the focal lengths must be positive, "
                       f"got fx={fx:g}, fy={fy:g}")
    model = camera_model
    if model == "SIMPLE_RADIAL":  # the default: a known K means no distortion to estimate
        model = "PINHOLE"
    return Intrinsics(model, camera_models.from_K(model, K), "intrinsics_file")


def _cameras_txt(path: Path, row: list[str]) -> Intrinsics:
    model = row[1].upper()
    if model not in camera_models.PROJECTED_MODELS:
        raise SfmError(f"intrinsics file {path}: camera model {model} is not supported; "
                       f"supported: {', '.join(camera_models.PROJECTED_MODELS)}")
    try:
        params = np.array([float(v) for v in row[4:]], dtype=np.float64)
    except ValueError as err:
        raise SfmError(f"intrinsics file {path}: bad camera line ({err})") from err
    if len(params) != camera_models.num_params(model):
        raise SfmError(f"intrinsics file {path}: {model} takes {camera_models.num_params(model)} "
                       f"params, the first camera has {len(params)}")
    if not np.all(np.isfinite(params)) or camera_models.has_nonpositive_focal(model, params):
        raise SfmError(f"intrinsics file {path}: the focal length must be positive")
    return Intrinsics(model, params, "intrinsics_file")


def known_intrinsics(opts: CameraOptions) -> Intrinsics | None:
    """The intrinsics the user gave (camera_params first, then the intrinsics file), if any."""
    if opts.camera_params:
        params = np.array(parse_camera_params(opts.camera_params), dtype=np.float64)
        expected = camera_models.param_names(opts.camera_model)
        if len(params) != len(expected):
            raise SfmError(f"camera_params has {len(params)} values but {opts.camera_model} "
                           f"takes {len(expected)}: {', '.join(expected)}")
        if camera_models.has_nonpositive_focal(opts.camera_model, params):
            raise SfmError(f"camera_params: the focal length must be positive, "
                           f"got {opts.camera_params}")
        return Intrinsics(opts.camera_model, params, "camera_params")
    if opts.intrinsics:
        return read_intrinsics_file(Path(opts.intrinsics), opts.camera_model)
    return None


def assign_cameras(images: list[ImageSize], opts: CameraOptions
                   ) -> tuple[dict[str, int], dict[int, CameraPrior]]:
    """Camera of each image and the cameras' priors; ids 1, 2, ... in the order of ``images``.

    Intrinsics, in order: camera_params (with camera_model), the intrinsics file, the EXIF
    focal length, ``default_focal_factor * max(w, h)`` (principal point at the image centre,
    distortion zero). single_camera None shares one camera between the images of the same size
    (and, for priors that are not known intrinsics, the same EXIF make/model and focal): one
    camera when all images agree, one per group of alike images otherwise; True forces one
    camera (the first image's size and prior), False gives one per image. camera_per_folder
    gives one camera to the images of each sub-folder (of the same size: SfmError otherwise).
    """
    known = known_intrinsics(opts)

    def key(im: ImageSize) -> tuple:
        if known is not None:
            return (im.width, im.height)
        focal = None if im.exif_focal is None or math.isnan(im.exif_focal) else \
            round(im.exif_focal, 3)
        return (im.width, im.height, im.exif_make_model, focal)

    if opts.camera_per_folder:
        groups = _per_folder(images)
    elif opts.single_camera is True:
        groups = [list(images)]
    elif opts.single_camera is False:
        groups = [[im] for im in images]
    else:  # one camera per distinct (size, EXIF make/model, EXIF focal): all alike -> one
        by_key: dict[tuple, list[ImageSize]] = {}
        for im in images:
            by_key.setdefault(key(im), []).append(im)
        groups = list(by_key.values())
    camera_of: dict[str, int] = {}
    cameras: dict[int, CameraPrior] = {}
    for cam_id, group in enumerate(groups, start=1):
        first = group[0]
        w, h = first.width, first.height
        if known is not None:
            model, params, source = known.model, known.params.copy(), known.source
        else:
            model = opts.camera_model
            exif = first.exif_focal
            if exif is not None and not math.isnan(exif) and exif > 0:
                f, source = float(exif), "exif"
            else:
                f, source = opts.default_focal_factor * max(w, h), "default"
            params = camera_models.default_params(model, f, w, h)
        cameras[cam_id] = CameraPrior(cam_id, model, w, h, params, source, known is not None)
        for im in group:
            camera_of[im.name] = cam_id
    return camera_of, cameras


def _per_folder(images: list[ImageSize]) -> list[list[ImageSize]]:
    """The images grouped by the folder of their name (in the order of first appearance);
    SfmError when one folder holds images of two sizes, which one camera cannot have."""
    by_folder: dict[str, list[ImageSize]] = {}
    for im in images:
        by_folder.setdefault(posixpath.dirname(im.name), []).append(im)
    for folder, group in by_folder.items():
        odd = next((im for im in group if (im.width, im.height) != (group[0].width,
                                                                    group[0].height)), None)
        if odd is not None:
            raise SfmError(f"--camera-per-folder: folder {folder or '.'!r} holds images of two "
                           f"sizes ({group[0].name} is {group[0].width} x {group[0].height}, "
                           f"{odd.name} {odd.width} x {odd.height}); one camera has one size")
    return list(by_folder.values())
