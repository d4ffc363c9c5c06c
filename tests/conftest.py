"""Shared test helpers: the `sfm` runner, the sample paths and one session-wide `sfm run` of
sample_data. Import the helpers with ``from conftest import ...`` (pytest puts tests/ on the
path); the fixtures need no import."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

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
