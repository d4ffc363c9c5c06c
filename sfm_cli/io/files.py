"""Writing files so that a reader never sees half of one, and strict JSON.

    with atomic_path(Path("ws/matches.h5")) as tmp:
        write_matches(tmp, ...)   # renamed onto ws/matches.h5 only when the block succeeds
    write_json(Path("ws/reports/match.json"), report)

An interrupted write leaves only a ``.tmp-<name>-<pid>`` (or, while a folder is replaced, an
``.old-<name>-<pid>``) behind, which no stage reads and `sfm doctor` lists (LEFTOVER_PREFIXES).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..errors import note_output

LEFTOVER_PREFIXES = (".tmp-", ".old-")  # atomic_path's temporary and moved-aside names


@contextlib.contextmanager
def atomic_path(final: Path) -> Iterator[Path]:
    """Yield a temporary sibling path; rename it onto ``final`` only if the block succeeds.

    Works for files and for folders (a model directory): a reader never sees a half written
    output, and an interrupted stage leaves only a ``.tmp-`` name behind. An OSError (a full
    disk, a read-only file system) leaves ``final`` as it was and records ``final`` on the
    error (``errors.note_output``), so that the message names it rather than the temporary.
    """
    final = Path(final)
    tmp = final.with_name(f"{LEFTOVER_PREFIXES[0]}{final.name}-{os.getpid()}")
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        remove(tmp)
        try:
            yield tmp
            if final.is_dir() and not final.is_symlink():
                _replace_folder(tmp, final)
            else:
                os.replace(tmp, final)
        finally:
            remove(tmp)
    except OSError as err:
        note_output(err, final, tmp)
        raise


def _replace_folder(tmp: Path, final: Path) -> None:
    """Put the folder ``tmp`` in place of the folder ``final``. os.replace cannot replace a
    non-empty folder: the old one is moved aside first, and moved back if the second rename
    fails, so that ``final`` is never missing after an error."""
    old = final.with_name(f"{LEFTOVER_PREFIXES[1]}{final.name}-{os.getpid()}")
    remove(old)
    os.replace(final, old)
    try:
        os.replace(tmp, final)
    except BaseException:
        os.replace(old, final)
        raise
    remove(old)


def remove(path: Path) -> None:
    """Delete a file or a folder tree, if it exists."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def newest_mtime(path: Path) -> float:
    """Newest modification time of a file, or of a folder and everything in it; inf if it does
    not exist (so a missing output is never up to date)."""
    if not path.exists():
        return float("inf")
    if path.is_dir():
        return max([path.stat().st_mtime] + [p.stat().st_mtime for p in path.rglob("*")])
    return path.stat().st_mtime


def json_safe(obj: Any) -> Any:
    """``obj`` with numpy values as Python ones, paths as strings and inf / nan as None:
    strict JSON, which every reader accepts."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    np = sys.modules.get("numpy")  # no numpy value exists unless numpy was imported
    if np is not None and isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if np is not None and isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(path: Path, data: dict[str, Any]) -> None:
    """``data`` as strict, indented JSON at ``path``, written atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(json_safe(data), indent=2, allow_nan=False) + "\n")


def hdf5_files_open_for_writing() -> int:
    """How many HDF5 files this process still has open for writing (0 when h5py was never
    imported).

    After a write of an HDF5 file failed (a full disk), the library keeps the file open, and
    closing it, then or when the interpreter exits, crashes the process (SIGSEGV, HDF5 1.14).
    A command that leaves on an OS error checks this and exits with ``os._exit``, which skips
    the library's own clean-up; nothing is lost, since it wrote only temporary files.
    """
    h5py = sys.modules.get("h5py")
    if h5py is None:
        return 0
    files = h5py.h5f.get_obj_ids(types=h5py.h5f.OBJ_FILE)
    return sum(1 for f in files if f.get_intent() & h5py.h5f.ACC_RDWR)
