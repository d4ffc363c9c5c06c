"""Shared test helpers: the `sfm` runner, the sample paths and one session-wide `sfm run` of
sample_data. Import the helpers with ``from conftest import ...`` (pytest puts tests/ on the
path); the fixtures need no import."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from sfm_cli.options import Options
from sfm_cli.stages import detect
from sfm_cli.stages.common import StageContext
from sfm_cli.workspace import Workspace

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data"
K_FILE = SAMPLE / "K.txt"
# Shared between the worktrees of the machine, not in the repository: tests skip without them.
DATASETS = ROOT.parent / "shared" / "datasets"
TEMPLE = DATASETS / "middlebury-templeSparseRing"


def sfm_command(*args: object) -> list[str]:
    """The command line of `sfm ARGS`, for tests that start the process themselves."""
    return [sys.executable, "-m", "sfm_cli", *map(str, args)]


def sfm(*args: object, code: int | None = None, env: dict[str, str] | None = None
        ) -> subprocess.CompletedProcess:
    """Run `sfm ARGS` in a fresh interpreter at the repo root; with `code`, assert its exit
    code (the message shows stderr)."""
    proc = subprocess.run(sfm_command(*args), capture_output=True, text=True, cwd=ROOT, env=env)
    if code is not None:
        assert proc.returncode == code, \
            f"sfm {' '.join(map(str, args))} exited {proc.returncode}:\n{proc.stderr}"
    return proc


def load_script(name: str) -> Any:
    """A script of scripts/ imported as a module (registered in sys.modules first: its
    dataclasses look their module up)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def copy_workspace(src: Path, dst: Path) -> Path:
    """A copy of a workspace to change; copytree's copy2 keeps the timestamps, so the copy is
    as up to date as the original."""
    shutil.copytree(src, dst)
    return dst


@pytest.fixture(scope="session")
def sample_ws(tmp_path_factory) -> Path:
    """The workspace of one complete `sfm run` of sample_data with its known K. Read it only;
    a test that changes a workspace takes a `copy_workspace` of it."""
    ws = tmp_path_factory.mktemp("sample") / "ws"
    sfm("run", SAMPLE / "images", "-w", ws, "--intrinsics", K_FILE, "-q", code=0)
    return ws


def detect_images(ws: Workspace, images: Path, opts: Options, progress: Any = None
                  ) -> dict[str, Any]:
    """`sfm detect IMAGES` in-process."""
    return detect.run(ws, opts, StageContext(images=images, progress=progress))


def same_pair(a: Any, b: Any) -> bool:
    """Whether two PairMatches are equal in every field (NaN equal to NaN)."""
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(x, float):
            if not np.array_equal(x, y, equal_nan=True):
                return False
        elif x != y:
            return False
    return True


def h5_contents(path: Path) -> dict[str, Any]:
    """Every attribute and dataset of an HDF5 file, by name, as Python values and arrays."""
    out: dict[str, Any] = {}
    with h5py.File(path, "r") as f:
        out.update({f"@{k}": f.attrs[k] for k in f.attrs})

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                out[name] = obj.asstr()[()] if h5py.check_string_dtype(obj.dtype) else obj[()]
            out.update({f"{name}@{k}": obj.attrs[k] for k in obj.attrs})

        f.visititems(visit)
    return out


def h5_differences(a: Path, b: Path) -> list[str]:
    """The names whose values differ between two HDF5 files (empty: the same content)."""
    ca, cb = h5_contents(a), h5_contents(b)
    differ = sorted(set(ca) ^ set(cb))
    for name in set(ca) & set(cb):
        x, y = np.asarray(ca[name]), np.asarray(cb[name])
        nan = x.dtype.kind == "f" and y.dtype.kind == "f"
        if x.shape != y.shape or not np.array_equal(x, y, equal_nan=nan):
            differ.append(name)
    return differ
