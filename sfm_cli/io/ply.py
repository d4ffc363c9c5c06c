"""Coloured point clouds as binary little-endian PLY, the layout COLMAP's ``export_PLY`` writes:

    ply
    format binary_little_endian 1.0
    element vertex N
    property float x / y / z          (float32)
    property uchar red / green / blue
    end_header

followed by N packed 15-byte records.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SfmError
from .files import atomic_path

_VERTEX = np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3)])
_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4",
              "uint": "<u4", "float": "<f4", "double": "<f8", "int8": "i1", "uint8": "u1",
              "int16": "<i2", "uint16": "<u2", "int32": "<i4", "uint32": "<u4",
              "float32": "<f4", "float64": "<f8"}


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Write points (N, 3) with colours (N, 3) uint8 as a binary PLY, atomically."""
    xyz = np.asarray(xyz).reshape(-1, 3)
    vertices = np.empty(len(xyz), _VERTEX)
    vertices["xyz"] = xyz
    vertices["rgb"] = np.asarray(rgb).reshape(-1, 3)
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(vertices)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              "end_header\n")
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(header.encode("ascii") + vertices.tobytes())


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read (xyz float64 (N, 3), rgb uint8 (N, 3)) from a binary little-endian vertex PLY."""
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise SfmError(f"{path}: not a PLY file (no 'ply' ... 'end_header' header)")
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise SfmError(f"{path}: only binary little-endian PLY is supported")
    count, fields = None, []
    for line in lines:
        words = line.split()
        if words[:2] == ["element", "vertex"]:
            count = int(words[2])
        elif words[:1] == ["element"]:
            raise SfmError(f"{path}: only a single 'vertex' element is supported")
        elif words[:1] == ["property"] and len(words) == 3 and words[1] in _PLY_TYPES:
            fields.append((words[2], _PLY_TYPES[words[1]]))
        elif words[:1] == ["property"]:
            raise SfmError(f"{path}: unsupported property {line!r}")
    names = {name for name, _ in fields}
    if count is None or not names >= {"x", "y", "z", "red", "green", "blue"}:
        raise SfmError(f"{path}: needs a vertex element with x, y, z, red, green, blue")
    dtype = np.dtype(fields)
    body = data[end + len(b"end_header\n"):]
    if len(body) != count * dtype.itemsize:
        raise SfmError(f"{path}: {len(body)} bytes of vertices, expected {count} x "
                       f"{dtype.itemsize} (truncated or corrupted)")
    vertices = np.frombuffer(body, dtype, count)
    xyz = np.stack([vertices[c] for c in ("x", "y", "z")], axis=1).astype(np.float64)
    rgb = np.stack([vertices[c] for c in ("red", "green", "blue")], axis=1).astype(np.uint8)
    return xyz, rgb
