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

LEFTOVER_PREFIXES = (".tmp-", ".old-")  # atomic_path's temporary and moved-aside names


@contextlib.contextmanager
def atomic_path(final: Path) -> Iterator[Path]:
    """Yield a temporary sibling path; rename it onto ``final`` only if the block succeeds.

    Works for files and for folders (a model directory): a reader never sees a half written
    output, and an interrupted stage leaves only a ``.tmp-`` name behind.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f"{LEFTOVER_PREFIXES[0]}{final.name}-{os.getpid()}")
    remove(tmp)
    try:
        yield tmp
        if final.is_dir() and not final.is_symlink():
            # os.replace cannot replace a non-empty folder: move the old one aside first.
            old = final.with_name(f"{LEFTOVER_PREFIXES[1]}{final.name}-{os.getpid()}")
            remove(old)
            os.replace(final, old)
            os.replace(tmp, final)
            remove(old)
        else:
            os.replace(tmp, final)
    finally:
        remove(tmp)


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
