"""COLMAP sparse models (``cameras``, ``images``, ``points3D``), binary or text, without pycolmap.

The binary files are COLMAP's legacy little-endian layout (``WriteCamerasBinary`` etc.):

- ``cameras.bin``: u64 count, then per camera: u32 id, i32 model id, u64 width, u64 height,
  f64 params (count fixed by the model).
- ``images.bin``: u64 count, then per image: u32 id, f64 qw qx qy qz, f64 tx ty tz, u32 camera
  id, the name null-terminated, u64 number of points2D, then per point2D f64 x, f64 y,
  u64 point3D id (2**64 - 1 for none).
- ``points3D.bin``: u64 count, then per point: u64 id, f64 x y z, u8 r g b, f64 error,
  u64 track length, then per element u32 image id, u32 point2D index.

The text files hold the same fields, one line per camera / point and two per image, under
COLMAP's ``#`` header comments. COLMAP 3.12+ / pycolmap 4 also write ``rigs`` and ``frames``;
they are not read (``images`` already holds every image's ``cam_from_world``) and not written
(COLMAP then makes one rig per camera and one frame per image).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ..errors import SfmError
from ..geometry.camera_models import CAMERA_MODELS, CAMERA_MODELS_BY_ID
from ..geometry.rotation import quaternion_to_rotmat, rotmat_to_quaternion
from ..scene.reconstruction import Camera, Image, Reconstruction
from .files import atomic_path

_NAMES = ("cameras", "images", "points3D")

_IMAGE_HEAD = struct.Struct("<I4d3dI")
_POINT2D = np.dtype([("xy", "<f8", 2), ("point3D_id", "<i8")])  # -1 <=> 2**64 - 1 as u64
_POINT_HEAD = np.dtype([("id", "<u8"), ("xyz", "<f8", 3), ("rgb", "u1", 3), ("error", "<f8"),
                        ("track_length", "<u8")])  # packed: 51 bytes, as in the file
_NO_OBSERVATIONS = np.zeros(0, np.int64)  # of an image that observes no point
_TRACK_EL = np.dtype([("image_id", "<u4"), ("point2D_idx", "<u4")])


# --- layout of variable-length records --------------------------------------------------------
def _record_bytes(starts: np.ndarray, lengths: np.ndarray, head: int, item: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Byte indices of records (a ``head``-byte header then ``lengths`` items of ``item`` bytes).

    Returns (num_records, head) indices of the headers and (sum(lengths), item) of the items,
    so whole files are gathered or scattered with one fancy index instead of a loop.
    """
    first_item = np.cumsum(lengths) - lengths
    rank = np.arange(lengths.sum()) - np.repeat(first_item, lengths)
    item_starts = np.repeat(starts + head, lengths) + item * rank
    return starts[:, None] + np.arange(head), item_starts[:, None] + np.arange(item)


# --- writing ----------------------------------------------------------------------------------
def write_model(rec: Reconstruction, folder: Path, text: bool = False) -> None:
    """Write ``rec`` as a COLMAP model folder (binary, or text with ``text=True``), atomically."""
    folder = Path(folder)
    with atomic_path(folder) as tmp:
        tmp.mkdir()
        if text:
            (tmp / "cameras.txt").write_text(_cameras_text(rec))
            (tmp / "images.txt").write_text(_images_text(rec))
            (tmp / "points3D.txt").write_text(_points_text(rec))
        else:
            (tmp / "cameras.bin").write_bytes(_cameras_binary(rec))
            (tmp / "images.bin").write_bytes(_images_binary(rec))
            (tmp / "points3D.bin").write_bytes(_points_binary(rec))


def _model_id(cam: Camera) -> int:
    if cam.model not in CAMERA_MODELS:
        raise SfmError(f"camera {cam.camera_id}: unknown camera model {cam.model!r}")
    model = CAMERA_MODELS[cam.model]
    if len(cam.params) != model.num_params:
        raise SfmError(f"camera {cam.camera_id}: {cam.model} has {model.num_params} params, "
                       f"got {len(cam.params)}")
    return model.model_id


def _cameras_binary(rec: Reconstruction) -> bytes:
    out = [struct.pack("<Q", len(rec.cameras))]
    for cid in sorted(rec.cameras):
        cam = rec.cameras[cid]
        out.append(struct.pack("<IiQQ", cid, _model_id(cam), cam.width, cam.height))
        out.append(cam.params.astype("<f8").tobytes())
    return b"".join(out)


def _images_binary(rec: Reconstruction) -> bytes:
    out = [struct.pack("<Q", len(rec.images))]
    by_image = rec.observations_by_image()
    for iid in sorted(rec.images):
        img = rec.images[iid]
        out.append(_IMAGE_HEAD.pack(iid, *rotmat_to_quaternion(img.R), *img.t, img.camera_id))
        out.append(img.name.encode() + b"\0")
        points2d = np.empty(len(img.keypoints), _POINT2D)
        points2d["xy"] = img.keypoints
        points2d["point3D_id"] = rec.point3d_ids_of(iid, by_image.get(iid, _NO_OBSERVATIONS))
        out.append(struct.pack("<Q", len(points2d)) + points2d.tobytes())
    return b"".join(out)


def _sorted_points(rec: Reconstruction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point rows in id order, their track lengths, and observations sorted to match."""
    order = np.argsort(rec.point_ids, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    obs = np.lexsort((rec.obs_keypoint, rec.obs_image, rank[rec.obs_point]))
    return order, rec.track_lengths()[order], obs


def _points_binary(rec: Reconstruction) -> bytes:
    order, lengths, obs = _sorted_points(rec)
    heads = np.empty(len(order), _POINT_HEAD)
    heads["id"] = rec.point_ids[order]
    heads["xyz"] = rec.xyz[order]
    heads["rgb"] = rec.rgb[order]
    heads["error"] = rec.errors[order]
    heads["track_length"] = lengths
    track = np.empty(len(obs), _TRACK_EL)
    track["image_id"] = rec.obs_image[obs]
    track["point2D_idx"] = rec.obs_keypoint[obs]

    starts = 8 + _POINT_HEAD.itemsize * np.arange(len(order)) + 8 * (np.cumsum(lengths) - lengths)
    head_at, item_at = _record_bytes(starts, lengths, _POINT_HEAD.itemsize, _TRACK_EL.itemsize)
    buf = np.empty(8 + heads.nbytes + track.nbytes, np.uint8)
    buf[:8] = np.array([len(order)], "<u8").view(np.uint8)
    buf[head_at] = heads.view(np.uint8).reshape(len(order), _POINT_HEAD.itemsize)
    buf[item_at] = track.view(np.uint8).reshape(len(obs), _TRACK_EL.itemsize)
    return buf.tobytes()


def _fmt(values: np.ndarray) -> str:
    # repr of a Python float is the shortest string that reads back to the same double.
    return " ".join(map(repr, np.asarray(values, np.float64).ravel().tolist()))


def _cameras_text(rec: Reconstruction) -> str:
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(rec.cameras)}"]
    for cid in sorted(rec.cameras):
        cam = rec.cameras[cid]
        _model_id(cam)
        lines.append(f"{cid} {cam.model} {cam.width} {cam.height} {_fmt(cam.params)}")
    return "\n".join(lines) + "\n"


def _images_text(rec: Reconstruction) -> str:
    mean_obs = rec.num_observations / len(rec.images) if rec.images else 0
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(rec.images)}, mean observations per image: {mean_obs}"]
    by_image = rec.observations_by_image()
    for iid in sorted(rec.images):
        img = rec.images[iid]
        pose = _fmt(np.concatenate([rotmat_to_quaternion(img.R), img.t]))
        lines.append(f"{iid} {pose} {img.camera_id} {img.name}")
        xy = img.keypoints.tolist()
        ids = rec.point3d_ids_of(iid, by_image.get(iid, _NO_OBSERVATIONS)).tolist()
        lines.append(" ".join(f"{x!r} {y!r} {p}" for (x, y), p in zip(xy, ids, strict=True)))
    return "\n".join(lines) + "\n"


def _points_text(rec: Reconstruction) -> str:
    order, lengths, obs = _sorted_points(rec)
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {len(order)}, mean track length: {rec.mean_track_length()}"]
    track = np.stack([rec.obs_image[obs], rec.obs_keypoint[obs]], axis=1).tolist()
    ends = np.cumsum(lengths).tolist()
    for row, end, length in zip(order.tolist(), ends, lengths.tolist(), strict=True):
        rgb = " ".join(map(str, rec.rgb[row].tolist()))
        els = " ".join(f"{i} {k}" for i, k in track[end - length:end])
        lines.append(f"{rec.point_ids[row]} {_fmt(rec.xyz[row])} {rgb} "
                     f"{float(rec.errors[row])!r} {els}".rstrip())
    return "\n".join(lines) + "\n"


# --- reading ----------------------------------------------------------------------------------
def read_model(folder: Path) -> Reconstruction:
    """Read a COLMAP model folder, binary (preferred) or text; errors name the bad file."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SfmError(f"{folder}: model folder does not exist")
    present = {ext: [(folder / f"{n}.{ext}").is_file() for n in _NAMES] for ext in ("bin", "txt")}
    if all(present["bin"]):
        return _read_binary(folder)
    if all(present["txt"]):
        return _read_text(folder)
    ext = "txt" if any(present["txt"]) and not any(present["bin"]) else "bin"
    missing = _NAMES[present[ext].index(False)]
    raise SfmError(f"{folder / f'{missing}.{ext}'}: missing, {folder} is not a complete "
                   "COLMAP model")


class _Bytes:
    """A bounds-checked cursor over a file's bytes: running past the end is a clear SfmError."""

    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        self.pos = 0

    def need(self, n: int) -> int:
        """The current position, after checking that ``n`` more bytes exist."""
        if self.pos + n > len(self.data):
            raise SfmError(f"{self.path}: truncated at byte {len(self.data)}, needed "
                           f"{self.pos + n} (corrupted or half written)")
        return self.pos

    def unpack(self, fmt: struct.Struct | str) -> tuple:
        fmt = struct.Struct(fmt) if isinstance(fmt, str) else fmt
        values = fmt.unpack_from(self.data, self.need(fmt.size))
        self.pos += fmt.size
        return values

    def array(self, dtype: np.dtype, count: int) -> np.ndarray:
        arr = np.frombuffer(self.data, dtype, count, self.need(count * dtype.itemsize))
        self.pos += arr.nbytes
        return arr

    def cstring(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            self.need(len(self.data) - self.pos + 1)  # raises: the name never ends
        name = self.data[self.pos:end].decode(errors="replace")
        self.pos = end + 1
        return name

    def corrupt(self, problem: str) -> SfmError:
        return SfmError(f"{self.path}: {problem} (corrupted)")

    def done(self) -> None:
        self.need(0)
        if self.pos != len(self.data):
            raise self.corrupt(f"{len(self.data) - self.pos} unexpected bytes after byte "
                               f"{self.pos}")


def _read_binary(folder: Path) -> Reconstruction:
    f = _Bytes(folder / "cameras.bin")
    cameras = {}
    for _ in range(f.unpack("<Q")[0]):
        cid, model_id, width, height = f.unpack("<IiQQ")
        if model_id not in CAMERA_MODELS_BY_ID:
            raise f.corrupt(f"camera {cid}: unknown camera model id {model_id}")
        model = CAMERA_MODELS_BY_ID[model_id]
        params = f.array(np.dtype("<f8"), model.num_params).astype(np.float64)
        cameras[cid] = Camera(cid, model.name, width, height, params)
    f.done()

    f = _Bytes(folder / "images.bin")
    images = {}
    for _ in range(f.unpack("<Q")[0]):
        iid, qw, qx, qy, qz, tx, ty, tz, cid = f.unpack(_IMAGE_HEAD)
        name = f.cstring()
        points2d = f.array(_POINT2D, f.unpack("<Q")[0])
        if iid in images or cid not in cameras:
            raise f.corrupt(f"image {iid}: duplicate id or unknown camera {cid}")
        # COLMAP writes only registered images, so every image here has a pose.
        images[iid] = Image(iid, name, cid, quaternion_to_rotmat([qw, qx, qy, qz]), [tx, ty, tz],
                            points2d["xy"].astype(np.float64))
    f.done()

    f = _Bytes(folder / "points3D.bin")
    num_points = f.unpack("<Q")[0]
    # Records are variable length: one cheap scan for their offsets, then one gather.
    head, length_at = _POINT_HEAD.itemsize, _POINT_HEAD.fields["track_length"][1]
    starts = np.empty(num_points, np.int64)
    for i in range(num_points):
        starts[i] = f.need(head)
        length = int.from_bytes(f.data[f.pos + length_at:f.pos + head], "little")
        f.pos += head + _TRACK_EL.itemsize * length
    f.done()
    raw = np.frombuffer(f.data, np.uint8)
    heads = raw[starts[:, None] + np.arange(head)].view(_POINT_HEAD).ravel()
    lengths = heads["track_length"].astype(np.int64)
    _, item_at = _record_bytes(starts, lengths, head, _TRACK_EL.itemsize)
    track = raw[item_at].view(_TRACK_EL).ravel()
    return _assemble(f.path, cameras, images, heads["id"], heads["xyz"], heads["rgb"],
                     heads["error"], lengths, track["image_id"], track["point2D_idx"])


def _assemble(points_path: Path, cameras: dict[int, Camera], images: dict[int, Image],
              ids: np.ndarray, xyz: np.ndarray, rgb: np.ndarray, errors: np.ndarray,
              lengths: np.ndarray, obs_image: np.ndarray, obs_keypoint: np.ndarray
              ) -> Reconstruction:
    """Build the Reconstruction; every track element must be a keypoint of a model image."""
    # A sentinel last id keeps searchsorted in range, also for a model without images.
    image_ids = np.array([*sorted(images), np.iinfo(np.int64).max], np.int64)
    num_keypoints = np.array([len(images[i].keypoints) for i in image_ids[:-1].tolist()] + [0])
    obs_image = obs_image.astype(np.int64)
    obs_keypoint = obs_keypoint.astype(np.int64)
    slot = np.searchsorted(image_ids, obs_image)
    bad = (image_ids[slot] != obs_image) | (obs_keypoint < 0)
    bad |= obs_keypoint >= num_keypoints[slot]
    if bad.any():
        k = int(np.argmax(bad))
        raise SfmError(f"{points_path}: track element (image {obs_image[k]}, point2D "
                       f"{obs_keypoint[k]}) is not a keypoint of the model (corrupted)")
    return Reconstruction(
        cameras=cameras, images=images, point_ids=ids.astype(np.int64),
        xyz=xyz.astype(np.float64).reshape(-1, 3), rgb=rgb.astype(np.uint8).reshape(-1, 3),
        errors=errors.astype(np.float64),
        obs_point=np.repeat(np.arange(len(ids)), lengths), obs_image=obs_image,
        obs_keypoint=obs_keypoint)


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, line) of a text file without its comment lines; empty lines are kept."""
    return [(n, line.strip()) for n, line in enumerate(path.read_text().splitlines(), 1)
            if not line.startswith("#")]


def _parse_error(path: Path, lineno: int, err: Exception) -> SfmError:
    return SfmError(f"{path}:{lineno}: cannot parse ({err}); corrupted or half written")


def _read_text(folder: Path) -> Reconstruction:
    path = folder / "cameras.txt"
    cameras = {}
    for lineno, line in _data_lines(path):
        if not line:
            continue
        try:
            cid, model, width, height, *params = line.split()
            if model not in CAMERA_MODELS or len(params) != CAMERA_MODELS[model].num_params:
                raise ValueError(f"unknown model {model} or wrong number of params")
            cameras[int(cid)] = Camera(int(cid), model, int(width), int(height),
                                       np.array(params, np.float64))
        except ValueError as err:
            raise _parse_error(path, lineno, err) from err

    path = folder / "images.txt"
    images = {}
    lines = iter(_data_lines(path))
    for lineno, line in lines:
        if not line:
            continue
        try:
            # The name is the rest of the line (COLMAP itself stops at the first space).
            iid, *pose, cid, name = line.split(maxsplit=9)
            _, points_line = next(lines, (None, None))
            if points_line is None:
                raise ValueError("no POINTS2D line follows: truncated")
            kps = np.array(points_line.split()).reshape(-1, 3)[:, :2].astype(np.float64)
            pose = np.array(pose, np.float64)
            if int(cid) not in cameras:
                raise ValueError(f"unknown camera {cid}")
        except ValueError as err:
            raise _parse_error(path, lineno, err) from err
        images[int(iid)] = Image(int(iid), name, int(cid), quaternion_to_rotmat(pose[:4]), pose[4:],
                                 kps)

    path = folder / "points3D.txt"
    ids, values, tracks = [], [], []
    for lineno, line in _data_lines(path):
        if not line:
            continue
        try:
            fields = line.split()
            ids.append(int(fields[0]))
            values.append(np.array(fields[1:8], np.float64).reshape(7))
            tracks.append(np.array(fields[8:], np.int64).reshape(-1, 2))
        except (ValueError, IndexError) as err:
            raise _parse_error(path, lineno, err) from err
    values = np.array(values).reshape(-1, 7)
    track = np.concatenate([np.zeros((0, 2), np.int64), *tracks])
    return _assemble(path, cameras, images, np.array(ids, np.int64), values[:, :3],
                     values[:, 3:6], values[:, 6], np.array([len(t) for t in tracks], np.int64),
                     track[:, 0], track[:, 1])
