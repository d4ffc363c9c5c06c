"""The workspace folder: every path of the layout, atomic writes and stage reports.

    ws = Workspace(Path("ws"))
    ws.features_path             # ws/features.h5
    with atomic_path(ws.matches_path) as tmp:   # io/files.py
        write_matches(tmp, ...)  # renamed onto ws/matches.h5 only when the block succeeds
    ws.write_report("match", {"timings": {...}, "counts": {...}, "options": {...}})

Stages never build paths themselves; they ask the workspace, so the layout is documented in
one place (and in the README's table of files).
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import Any

from . import WORKSPACE_FORMAT_VERSION, __version__
from .errors import MissingInputError, SfmError
from .io.files import write_json
from .lock import LOCK_NAME, workspace_lock
from .stages.registry import STAGES, command_for_report


class Workspace:
    def __init__(self, root: Path):
        self.root = Path(root)

    # --- the layout ---------------------------------------------------------------------
    @property
    def frames_dir(self) -> Path:
        """The frames of a video given as the images (`sfm run VIDEO`, `sfm track VIDEO`)."""
        return self.root / "frames"

    @property
    def features_path(self) -> Path:
        return self.root / "features.h5"

    @property
    def detect_checkpoint_dir(self) -> Path:
        """One file per image detected by an unfinished `sfm detect` (removed once
        features.h5 is complete), so that an interrupted run resumes."""
        return self.checkpoints_root / "detect"

    @property
    def matches_path(self) -> Path:
        return self.root / "matches.h5"

    @property
    def pairs_path(self) -> Path:
        """The pairs `sfm match` chose, one ``name0 name1`` per line (hloc's format)."""
        return self.root / "pairs.txt"

    @property
    def retrieval_path(self) -> Path:
        """The visual vocabulary and global descriptors of retrieval pairs (a cache)."""
        return self.root / "retrieval.h5"

    @property
    def bootstrap_dir(self) -> Path:
        return self.root / "stages" / "bootstrap"

    @property
    def triangulated_dir(self) -> Path:
        return self.root / "stages" / "triangulated"

    @property
    def registered_root(self) -> Path:
        return self.root / "stages" / "registered"

    def registered_dir(self, index: int) -> Path:
        return self.registered_root / str(index)

    @property
    def sparse_root(self) -> Path:
        return self.root / "sparse"

    def sparse_dir(self, index: int) -> Path:
        return self.sparse_root / str(index)

    @property
    def ply_path(self) -> Path:
        return self.root / "points.ply"

    @property
    def reports_dir(self) -> Path:
        return self.root / "reports"

    def report_path(self, stage: str) -> Path:
        return self.reports_dir / f"{stage}.json"

    @property
    def config_path(self) -> Path:
        return self.root / "config.yaml"

    @property
    def checkpoints_root(self) -> Path:
        """Where unfinished stages keep what they finished (``checkpoints/<stage>/``)."""
        return self.root / "checkpoints"

    @property
    def match_checkpoint_dir(self) -> Path:
        """Batches of pairs matched by an unfinished `sfm match` (removed once matches.h5 is
        complete), so that an interrupted run resumes."""
        return self.checkpoints_root / "match"

    @property
    def lock_path(self) -> Path:
        """The lock held by a command that writes the workspace (see ``lock.py``)."""
        return self.root / LOCK_NAME

    def lock(self, wait: bool = False, timeout: float | None = None,
             command: str | None = None, create: bool = True
             ) -> contextlib.AbstractContextManager:
        """``with ws.lock():`` the workspace to this process while it writes (lock.py's
        ``workspace_lock``): WorkspaceBusy names the holder, ``wait`` waits for it."""
        return workspace_lock(self.root, wait=wait, timeout=timeout, command=command,
                              create=create)

    # --- beside the pipeline: the yardstick, comparisons, evaluation, the report -------------
    @property
    def reference_dir(self) -> Path:
        """`sfm reference`: pycolmap's database and models (sparse/0, ...) of the same images."""
        return self.root / "reference"

    @property
    def reference_model_dir(self) -> Path:
        return self.reference_dir / "sparse" / "0"

    @property
    def compare_path(self) -> Path:
        return self.root / "compare.json"

    @property
    def evaluation_path(self) -> Path:
        return self.root / "evaluation.json"

    @property
    def report_html_path(self) -> Path:
        return self.root / "report.html"

    @staticmethod
    def numbered_models(root: Path) -> list[Path]:
        """The model folders 0/, 1/, ... under ``root``, in order."""
        if not root.is_dir():
            return []
        dirs = [p for p in root.iterdir() if p.is_dir() and p.name.isdigit()]
        return sorted(dirs, key=lambda p: int(p.name))

    def final_model(self, model: Path | None = None) -> Path:
        """``model`` if given, else the first final model, else the first registered one."""
        if model is not None:
            return self.require(Path(model), "run")
        for root in (self.sparse_root, self.registered_root):
            models = self.numbered_models(root)
            if models:
                self.check_version(models[0])
                return models[0]
        raise SfmError(f"{self.sparse_dir(0)} does not exist: run `sfm run` or "
                       "`sfm bundle-adjust`")

    def image_folder(self, override: Path | None = None) -> Path:
        """The image folder of the run (``override`` if given, else the one `sfm detect` or
        `sfm import` recorded in its report), which must still exist: the commands that write images
        (`sfm undistort`, `sfm export --format nerfstudio`) read the originals."""
        if override is not None:
            folder, origin = Path(override), "given with --images"
        else:
            # `sfm detect` records the folder, `sfm import --images` too.
            stage = next((s for s in ("detect", "import")
                          if (self.read_report(s) or {}).get("images_dir")), None)
            if stage is None:
                raise SfmError(f"{self.report_path('detect')} records no image folder: pass "
                               "--images DIR")
            folder = Path(self.read_report(stage)["images_dir"])
            origin = f"recorded in {self.report_path(stage)}"
        if not folder.is_dir():
            raise SfmError(f"{folder}: the image folder ({origin}) does not exist: the images "
                           "were moved or deleted; pass --images DIR")
        return folder

    def require(self, path: Path, producer: str) -> Path:
        """Return ``path`` if it exists, else raise an error naming the stage that makes it.

        A model folder of the layout (``stages/...``, ``sparse/``) must also have been
        written by this layout version, as its stage report records (see check_version)."""
        if not path.exists():
            raise MissingInputError(path, producer)
        self.check_version(path)
        return path

    def check_version(self, path: Path) -> None:
        """Raise SfmError if ``path`` is (inside) a model folder of this workspace whose stage
        report was written by another layout version, or is unreadable. The model's point
        tracks index keypoints of features.h5, so a model of another layout would be misread.
        A folder without a report (a model from elsewhere) is not checked."""
        try:
            path = Path(path).resolve()
        except OSError:
            return
        for stage in STAGES:
            if not stage.models:
                continue
            folder = stage.output_path(self).resolve()
            if path != folder and folder not in path.parents:
                continue
            command = stage.name
            report_path = self.report_path(stage.report)
            if not report_path.exists():
                return
            try:
                found = json.loads(report_path.read_text()).get("format_version")
            except (OSError, ValueError, AttributeError) as err:
                raise SfmError(f"{report_path} (the report of {folder}) is corrupted "
                               f"({err}): re-run `sfm {command}`") from err
            if found != WORKSPACE_FORMAT_VERSION:
                found_text = ("records no layout version" if found is None else
                              f"records layout version {found}")
                raise SfmError(f"{folder} was written by another version of sfm-cli: "
                               f"{report_path} {found_text}, this sfm-cli reads layout "
                               f"version {WORKSPACE_FORMAT_VERSION}: re-run `sfm {command}` "
                               f"(or `sfm run --force`)")
            return

    # --- writing ------------------------------------------------------------------------
    def write_report(self, stage: str, report: dict[str, Any]) -> Path:
        report = {"stage": stage, "sfm_cli_version": __version__,
                  "format_version": WORKSPACE_FORMAT_VERSION,
                  "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), **report}
        path = self.report_path(stage)
        write_json(path, report)
        return path

    def read_report(self, stage: str) -> dict[str, Any] | None:
        path = self.report_path(stage)
        if not path.exists():
            return None
        try:
            report = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as err:
            raise SfmError(f"{path} is not a readable report ({err}): run `sfm "
                           f"{command_for_report(stage)}` again (or `sfm run`)") from err
        if not isinstance(report, dict):
            raise SfmError(f"{path} is not a report (not a JSON object): run `sfm "
                           f"{command_for_report(stage)}` again (or `sfm run`)")
        return report
