"""Image files: listing, decoding, EXIF focal length priors, content hashes, masks.

    names = list_images(Path("images"))          # ["a/0001.jpg", "b.png", ...], sorted
    rgb = read_image(Path("images") / names[0])  # (H, W, 3) uint8 RGB or (H, W) uint8 gray
    focal = read_exif_focal(path, w, h)          # pixels, or None
    exif = read_exif(path, w, h)                 # ExifInfo(focal_px, make, model, orientation,
                                                 #          gps: (lat, lon, alt) or None)
    digest = file_hash(path)                     # sha256 hex of the file content
    keep = read_mask(mask_file(masks, names[0]), w, h)  # (h, w) bool: False where black
    dec = decode_for_detection(data, path, 3200)  # JPEG: reduced by 2/4/8 when very large

Pixels are returned as stored in the file: the EXIF orientation tag is NOT applied (COLMAP
does not apply it either, so keypoints, cameras and COLMAP's files agree). The tag is read
(``ExifInfo.orientation``) only so that the detect stage can report the images it concerns.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import SfmError, raise_if_resource_error

IMAGE_EXTENSIONS = frozenset({".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp"})

# EXIF tags (numbers from the EXIF 2.3 specification).
_TAG_MAKE = 0x010F
_TAG_MODEL = 0x0110
_TAG_ORIENTATION = 0x0112
_TAG_EXIF_IFD = 0x8769
_TAG_FOCAL_LENGTH = 0x920A
_TAG_FOCAL_35MM = 0xA405
_TAG_FOCAL_PLANE_X_RES = 0xA20E
_TAG_FOCAL_PLANE_UNIT = 0xA210
_TAG_PIXEL_X_DIM = 0xA002
_TAG_PIXEL_Y_DIM = 0xA003
_TAG_GPS_IFD = 0x8825
# In the GPS IFD: (ref, value) of latitude and longitude, altitude's ref (1: below sea level)
_GPS_LATITUDE, _GPS_LONGITUDE, _GPS_ALTITUDE = (1, 2), (3, 4), (5, 6)
# FocalPlaneResolutionUnit -> millimetres per unit (1 "no unit" is read as inch, the default).
_UNIT_MM = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}


def list_images(folder: Path) -> list[str]:
    """Image files under ``folder`` (recursive) as sorted relative posix paths.

    Extensions jpg, jpeg, png, tif, tiff and bmp, in any case. Hidden files and folders
    (a name starting with '.') are left out.
    """
    folder = Path(folder)
    if not folder.exists():
        raise SfmError(f"image folder {folder} does not exist")
    if not folder.is_dir():
        raise SfmError(f"image folder {folder} is not a folder")
    names = []
    for path in folder.rglob("*"):
        rel = path.relative_to(folder)
        if any(part.startswith(".") for part in rel.parts):
            continue
        if path.suffix.lower() in IMAGE_EXTENSIONS and path.is_file():
            names.append(rel.as_posix())
    if not names:
        raise SfmError(f"image folder {folder} has no images "
                       f"({', '.join(sorted(e[1:] for e in IMAGE_EXTENSIONS))})")
    return sorted(names)


def read_image(path: Path) -> np.ndarray:
    """Decode an image: (H, W, 3) uint8 RGB or (H, W) uint8 gray, pixels as stored.

    16-bit images are scaled to 8 bits, float images from [0, 1], alpha is dropped and
    palettes are expanded. Raises SfmError naming the file when it cannot be decoded.
    """
    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as err:
        raise_if_resource_error(err)  # a machine short of files or memory: not this file's fault
        raise SfmError(f"{path}: cannot read the file: {err.strerror or err}") from err
    return decode_image(data, path)


def decode_image(data: np.ndarray | bytes, path: Path | str = "<memory>") -> np.ndarray:
    """Like :func:`read_image` for the bytes of a file already read (``path`` names it)."""
    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, bytes) else data
    if buf.size == 0:
        raise SfmError(f"{path}: the file is empty")
    try:
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    except cv2.error as err:
        raise SfmError(f"{path}: cannot decode the image: {err}") from err
    if img is None or img.size == 0:
        raise SfmError(f"{path}: not an image, truncated or in an unsupported format")
    img = _to_uint8(img, path)
    if img.ndim == 3:
        channels = img.shape[2]
        if channels == 1:
            img = img[:, :, 0]
        elif channels == 2:  # gray + alpha
            img = img[:, :, 0]
        elif channels == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        elif channels == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        else:
            raise SfmError(f"{path}: images with {channels} channels are not supported")
    elif img.ndim != 2:
        raise SfmError(f"{path}: unsupported image layout {img.shape}")
    return np.ascontiguousarray(img)


@dataclass
class DecodedImage:
    """Pixels for detection, possibly decoded at a reduced resolution.

    ``pixels`` is as :func:`decode_image` returns it, of the file reduced by ``reduction``
    (1, 2, 4 or 8) with libjpeg's DCT scaling: its pixel i covers the file's pixels
    [i * r, (i + 1) * r), so COLMAP coordinates map exactly as ``x_full = x_reduced * r``
    (the size is ``ceil(width / r)``, the last pixel covering what is left).
    ``width`` and ``height`` are the file's full size, as stored (not rotated).
    """

    pixels: np.ndarray
    width: int
    height: int
    reduction: int = 1


# OpenCV's reduced JPEG decoding flags, largest reduction first.
_REDUCED = ((8, cv2.IMREAD_REDUCED_COLOR_8, cv2.IMREAD_REDUCED_GRAYSCALE_8),
            (4, cv2.IMREAD_REDUCED_COLOR_4, cv2.IMREAD_REDUCED_GRAYSCALE_4),
            (2, cv2.IMREAD_REDUCED_COLOR_2, cv2.IMREAD_REDUCED_GRAYSCALE_2))


def jpeg_reduction(width: int, height: int, max_size: int) -> int:
    """The largest of 2, 4, 8 that keeps the decoded larger side >= ``max_size``, else 1.

    Only worth it (and only used) when the image is at least twice ``max_size``: detection
    resizes to ``max_size`` anyway, so nothing below that resolution is ever looked at.
    """
    size = max(width, height)
    if size < 2 * max_size:
        return 1
    for r, _, _ in _REDUCED:
        if -(-size // r) >= max_size:  # libjpeg's scaled size is ceil(size / r)
            return r
    return 1


Header = tuple[str, str, int, int]  # Pillow's format, mode, width, height


def image_header(source: Path | str | np.ndarray | bytes) -> Header | None:
    """(format, mode, width, height) from a file's header, pixels not loaded; None if Pillow
    cannot read it (or refuses: more than twice its decompression-bomb limit).

    Given a path, only the header is read from disk; given bytes, they are copied once.
    """
    from PIL import Image

    src = io.BytesIO(bytes(source)) if isinstance(source, (bytes, np.ndarray)) else source
    try:
        with _quiet_bomb_check(), Image.open(src) as im:
            return str(im.format or ""), str(im.mode), int(im.size[0]), int(im.size[1])
    except Exception:  # any unreadable header: the caller decodes normally
        return None


def decode_for_detection(data: np.ndarray | bytes, path: Path | str, max_size: int,
                         header: Header | None = None) -> DecodedImage:
    """Decode for detection at ``max_size``: a JPEG at least twice that large is decoded
    reduced (see :func:`jpeg_reduction`), so a 12000 x 9000 photo never exists at full
    resolution in memory (324 MB as RGB, several copies on the way); others as
    :func:`decode_image`. ``header`` is :func:`image_header` of the file (read from ``data``
    when not given). Raises SfmError naming the file when it cannot be decoded."""
    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, bytes) else data
    if header is None and buf.size:
        header = image_header(buf)
    if header is not None and header[0] == "JPEG":
        _, mode, width, height = header
        r = jpeg_reduction(width, height, max_size)
        if r > 1:
            _, color_flag, gray_flag = next(f for f in _REDUCED if f[0] == r)
            gray = mode == "L"  # a gray file stays (H, W) gray, as decode_image returns it
            flags = (gray_flag if gray else color_flag) | cv2.IMREAD_IGNORE_ORIENTATION
            try:
                img = cv2.imdecode(buf, flags)
            except cv2.error:
                img = None
            expected = (-(-height // r), -(-width // r))
            if img is not None and img.shape[:2] == expected:
                if not gray:
                    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
                return DecodedImage(np.ascontiguousarray(img), width, height, r)
            # a decoder that did not reduce as libjpeg does: the exact mapping is unknown
    img = decode_image(buf, path)
    return DecodedImage(img, int(img.shape[1]), int(img.shape[0]), 1)


@contextlib.contextmanager
def _quiet_bomb_check() -> Iterator[None]:
    """Silence Pillow's decompression-bomb warning: Pillow is only asked for the header
    (size, EXIF); the pixels are decoded by OpenCV, reduced when large."""
    from PIL import Image

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        yield


def _to_uint8(img: np.ndarray, path: Path | str) -> np.ndarray:
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        return ((img.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    if img.dtype == np.int8:
        return (img.astype(np.int16) + 128).astype(np.uint8)
    if img.dtype == np.int16:
        return ((img.astype(np.int32) + 32768) * 255 // 65535).astype(np.uint8)
    if img.dtype in (np.float16, np.float32, np.float64):
        f = np.nan_to_num(img.astype(np.float32))
        if f.size and float(f.max()) > 1.0:  # not a [0, 1] image: stretch its range
            lo, hi = float(f.min()), float(f.max())
            f = (f - lo) / max(hi - lo, 1e-12)
        return np.clip(np.rint(f * 255.0), 0, 255).astype(np.uint8)
    raise SfmError(f"{path}: unsupported pixel type {img.dtype}")


def file_hash(path: Path) -> str:
    """sha256 (hex) of the file content."""
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    except OSError as err:
        raise_if_resource_error(err)  # a machine short of files or memory: not this file's fault
        raise SfmError(f"{path}: cannot read the file: {err.strerror or err}") from err
    return digest.hexdigest()


# --- masks (COLMAP's convention) ------------------------------------------------------------

def mask_file(mask_dir: Path, name: str) -> Path:
    """The mask of image ``name`` (a path relative to the image folder): ``<name>.png`` in
    ``mask_dir``, sub-folders included, as COLMAP's ``ImageReaderOptions.mask_path``."""
    return Path(mask_dir) / f"{name}.png"


def check_mask_size(path: Path, width: int, height: int) -> None:
    """SfmError naming the mask unless it is a readable image of ``width`` x ``height``."""
    from PIL import Image

    try:
        with _quiet_bomb_check(), Image.open(path) as im:
            size = im.size
    except Exception as err:  # not an image Pillow reads
        raise SfmError(f"mask {path}: cannot read it as an image ({err})") from err
    if size != (width, height):
        raise SfmError(f"mask {path} is {size[0]} x {size[1]} pixels, its image "
                       f"{width} x {height}: a mask has the size of its image")


def read_mask(path: Path, width: int, height: int) -> np.ndarray:
    """(height, width) bool, True where keypoints are kept: the mask's gray value is not 0
    (black = ignore, COLMAP's convention). SfmError naming the file when it is unreadable or
    of another size."""
    from PIL import Image

    check_mask_size(path, width, height)
    try:
        with _quiet_bomb_check(), Image.open(path) as im:
            return np.asarray(im.convert("L")) > 0
    except Exception as err:  # a truncated file whose header was readable
        raise SfmError(f"mask {path}: cannot read it as an image ({err})") from err


@dataclass
class ExifInfo:
    focal_px: float | None  # focal length prior in pixels of the image as stored
    make: str
    model: str
    orientation: int = 1  # EXIF Orientation (1..8), 1 when absent or invalid; NOT applied
    # GPS latitude and longitude (degrees, north and east positive) and altitude (metres above
    # sea level; NaN when the file has latitude and longitude only); None without GPS
    gps: tuple[float, float, float] | None = None

    @property
    def make_model(self) -> str:
        return f"{self.make} {self.model}".strip()


def read_exif(source: Path | bytes, width: int, height: int) -> ExifInfo:
    """EXIF make, model and the focal prior in pixels; empty/None where the file has none.

    The focal length comes from, in order: FocalLengthIn35mmFilm (``f35 / 36 * max(w, h)``);
    FocalLength in mm with FocalPlaneXResolution and FocalPlaneResolutionUnit (rescaled when
    PixelXDimension says the image was resized); otherwise None. Values outside
    [0.1, 20] x max(w, h) are ignored as nonsense. ``orientation`` is the Orientation tag
    (0x0112) of IFD0, recorded but never applied to the pixels. ``gps`` comes from the GPS
    IFD (0x8825): GPSLatitude / GPSLongitude (degrees, minutes, seconds) with their N/S and
    E/W refs, GPSAltitude with its ref.
    """
    from PIL import Image

    try:
        src = io.BytesIO(source) if isinstance(source, bytes) else source
        with _quiet_bomb_check(), Image.open(src) as im:
            # A PNG's getexif() decodes all its pixels to look for an eXIf chunk after them
            # (templeSparseRing: 9 ms of each 640 x 480 image). The chunk belongs before the
            # pixels, where opening the file has read it already.
            if im.format == "PNG" and "exif" not in im.info:
                return ExifInfo(None, "", "")
            exif = im.getexif()
    except Exception:  # not readable by Pillow, or a malformed EXIF block: no prior
        return ExifInfo(None, "", "")
    make = _clean_text(exif.get(_TAG_MAKE))
    model = _clean_text(exif.get(_TAG_MODEL))
    try:
        sub = exif.get_ifd(_TAG_EXIF_IFD)
    except Exception:
        sub = {}
    tags = {**dict(exif), **dict(sub)}
    orientation = _number(exif.get(_TAG_ORIENTATION))
    # 1..8 are the only defined values; anything else is a broken tag, read as "as stored"
    orientation = int(orientation) if orientation in range(1, 9) else 1
    try:
        gps = _gps_position(exif.get_ifd(_TAG_GPS_IFD))
    except Exception:  # a malformed GPS block: no position
        gps = None
    return ExifInfo(_focal_from_tags(tags, width, height), make, model, orientation, gps)


def _gps_position(ifd: dict) -> tuple[float, float, float] | None:
    """(latitude, longitude, altitude) of an EXIF GPS IFD, or None without a valid position."""
    def angle(ref_tag: int, value_tag: int, negative: str) -> float | None:
        value = ifd.get(value_tag)
        if not isinstance(value, tuple) or not 1 <= len(value) <= 3:
            return None
        parts = [_number(v) for v in value]
        if any(p is None for p in parts):
            return None
        degrees = sum(p / 60.0**k for k, p in enumerate(parts))
        return -degrees if _clean_text(ifd.get(ref_tag)).upper() == negative else degrees

    lat = angle(*_GPS_LATITUDE, "S")
    lon = angle(*_GPS_LONGITUDE, "W")
    if lat is None or lon is None or abs(lat) > 90 or abs(lon) > 180:
        return None
    alt = _number(ifd.get(_GPS_ALTITUDE[1]))
    below = ifd.get(_GPS_ALTITUDE[0])
    if isinstance(below, bytes):
        below = below[:1] == b"\x01"
    if alt is not None and below:
        alt = -alt
    return float(lat), float(lon), math.nan if alt is None else float(alt)


def read_exif_focal(path: Path, width: int, height: int) -> float | None:
    """Focal length prior in pixels from EXIF, or None (see :func:`read_exif`)."""
    return read_exif(path, width, height).focal_px


def _focal_from_tags(tags: dict, width: int, height: int) -> float | None:
    size = max(width, height)
    if size <= 0:
        return None
    focal = None
    f35 = _number(tags.get(_TAG_FOCAL_35MM))
    if f35 is not None and f35 > 0:
        focal = f35 / 36.0 * size
    else:
        f_mm = _number(tags.get(_TAG_FOCAL_LENGTH))
        res = _number(tags.get(_TAG_FOCAL_PLANE_X_RES))
        unit = _number(tags.get(_TAG_FOCAL_PLANE_UNIT))
        unit_mm = _UNIT_MM.get(int(unit) if unit is not None else 2)
        if f_mm and res and f_mm > 0 and res > 0 and unit_mm:
            focal = f_mm * res / unit_mm  # pixels of the sensor as the camera wrote them
            px = _number(tags.get(_TAG_PIXEL_X_DIM))
            py = _number(tags.get(_TAG_PIXEL_Y_DIM))
            if px and py and px > 0 and py > 0:
                focal *= size / max(px, py)
    if focal is None or not math.isfinite(focal) or not 0.1 * size <= focal <= 20 * size:
        return None
    return float(focal)


def _number(value: object) -> float | None:
    if value is None:
        return None
    try:
        if isinstance(value, tuple) and len(value) == 2:  # (numerator, denominator)
            return float(value[0]) / float(value[1]) if float(value[1]) else None
        f = float(value)  # IFDRational, int, float
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return f if math.isfinite(f) else None


def _clean_text(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    return str(value).replace("\x00", "").strip()
