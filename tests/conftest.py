"""Shared test helpers: import them with ``from conftest import ...`` (pytest puts tests/ on
the path)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sfm_cli.options import Options
from sfm_cli.stages import detect
from sfm_cli.stages.common import StageContext
from sfm_cli.workspace import Workspace


def detect_images(ws: Workspace, images: Path, opts: Options, progress: Any = None
                  ) -> dict[str, Any]:
    """`sfm detect IMAGES` in-process."""
    return detect.run(ws, opts, StageContext(images=images, progress=progress))
