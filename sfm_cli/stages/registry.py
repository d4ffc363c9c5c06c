"""The stages of the pipeline, in order: the one table that the CLI, `sfm run`, `sfm doctor`,
`sfm info`, `sfm report` and `sfm compare` read.

    for stage in STAGES:
        stage.name              # the command: `sfm bundle-adjust`
        stage.report            # its report: reports/bundle_adjust.json
        stage.output_path(ws)   # what it writes: ws.sparse_root
        report = stage.run(ws, opts, StageContext(text=True))

Adding a stage is one module ``stages/<module>.py`` with ``run(ws, opts, ctx) -> report`` (and,
if it has something to tell the user after a run, ``notice(ws, report) -> str | None``) and one
entry below; the CLI command, its flags, `sfm run`'s order and up-to-date test, and doctor's
checks of what exists follow from the entry.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

from .common import StageContext

if TYPE_CHECKING:
    from ..options import Options
    from ..workspace import Workspace


@dataclass(frozen=True)
class Stage:
    """One stage: its command, its module, its options and what it reads and writes."""

    name: str                    # the command, `sfm <name>`
    module: str                  # sfm_cli.stages.<module>; also the report's name
    phase: str                   # features, matching or mapping: the parts of a pipeline that
                                 # the comparisons with COLMAP time side by side
    help: str                    # the command's help
    sections: tuple[str, ...]    # option sections it reads: its flags; a change redoes it
    output: str                  # the Workspace attribute of what it writes
    inputs: tuple[str, ...]      # Workspace attributes of what it reads; the last is the output
                                 # of the stage before it (what its output must be newer than)
    models: str = ""             # "one": output is a model folder; "numbered": folders 0/, 1/, ...
    extra_outputs: tuple[str, ...] = ()  # Workspace attributes written beside the output
    reads_images: bool = False   # takes the image folder (the IMAGES argument)
    input_flag: str = ""         # the option that reads another model instead of inputs[-1]
    input_help: str = ""
    output_help: str = ""
    shows_progress: bool = False  # the CLI opens a progress display for it
    tracker: str = ""            # "sift" or "klt": `sfm run` runs it only with that
                                 # --tracker (the stages that make features.h5 and matches.h5);
                                 # "": always
    distributed: bool = False    # its images or pairs may run on Dask workers (--executor)

    @property
    def report(self) -> str:
        return self.module

    def output_path(self, ws: Workspace) -> Path:
        return getattr(ws, self.output)

    def input_paths(self, ws: Workspace) -> list[Path]:
        return [getattr(ws, name) for name in self.inputs]

    def outputs(self, ws: Workspace) -> list[Path]:
        """Every path it writes: the output, then the extra outputs."""
        return [self.output_path(ws), *(getattr(ws, name) for name in self.extra_outputs)]

    def _module(self) -> ModuleType:
        # Imported when run, so that `sfm --help` and `sfm doctor` load no stage code.
        return importlib.import_module(f"{__package__}.{self.module}")

    def run(self, ws: Workspace, opts: Options, ctx: StageContext) -> dict[str, Any]:
        return self._module().run(ws, opts, ctx)

    def notice(self, ws: Workspace, report: dict[str, Any]) -> str | None:
        """What to tell the user after the stage ran (or was up to date), if anything."""
        notice = getattr(self._module(), "notice", None)
        return notice(ws, report) if notice is not None else None


_MAPPER = ("mapper", "bundle_adjust")

STAGES: tuple[Stage, ...] = (
    Stage("detect", "detect", "features",
          "Detect SIFT features (RootSIFT) in every image: WS/features.h5.",
          ("camera", "detect"), "features_path", (), reads_images=True, shows_progress=True,
          tracker="sift", distributed=True),
    Stage("match", "match", "matching",
          "Match features between image pairs and verify them geometrically: WS/matches.h5.",
          ("match",), "matches_path", ("features_path",), extra_outputs=("pairs_path",),
          shows_progress=True, tracker="sift", distributed=True),
    Stage("track", "track", "features",
          "Track corners through a sequence (frames in name order, or a video) with "
          "Lucas-Kanade, keep keyframes and verify the keyframe pairs: WS/features.h5 and "
          "WS/matches.h5, in place of detect and match (`sfm run --tracker klt`).",
          ("camera", "track"), "features_path", (), extra_outputs=("matches_path",),
          reads_images=True, shows_progress=True, tracker="klt"),
    Stage("bootstrap", "bootstrap", "mapping",
          "Choose the initial pair and reconstruct it: WS/stages/bootstrap/.",
          _MAPPER, "bootstrap_dir", ("features_path", "matches_path"), models="one",
          output_help="model folder to write (default WS/stages/bootstrap)"),
    Stage("triangulate", "triangulate", "mapping",
          "Triangulate every track seen by two posed images: WS/stages/triangulated/.",
          _MAPPER, "triangulated_dir", ("bootstrap_dir",), models="one",
          input_flag="model",
          input_help="posed model to triangulate (default WS/stages/bootstrap); any COLMAP "
                     "model, e.g. poses from odometry",
          output_help="model folder to write (default WS/stages/triangulated)"),
    Stage("register", "register", "mapping",
          "Register further images incrementally (PnP, triangulation, bundle adjustment): "
          "WS/stages/registered/0/, 1/, ...",
          _MAPPER, "registered_root", ("triangulated_dir",), models="numbered",
          input_flag="input", input_help="model to grow (default WS/stages/triangulated)",
          output_help="folder of models to write (default WS/stages/registered)",
          shows_progress=True),
    Stage("bundle-adjust", "bundle_adjust", "mapping",
          "Final robust bundle adjustment and filtering: WS/sparse/0/, WS/points.ply.",
          _MAPPER, "sparse_root", ("registered_root",), models="numbered",
          extra_outputs=("ply_path",),
          input_flag="input", input_help="folder of models (default WS/stages/registered)",
          output_help="folder of final models (default WS/sparse)"),
)

BY_NAME = {stage.name: stage for stage in STAGES}
# phase -> the reports of its stages, in order
PHASES = {phase: tuple(s.report for s in STAGES if s.phase == phase)
          for phase in ("features", "matching", "mapping")}
BY_REPORT = {stage.report: stage for stage in STAGES}


def pipeline_stages(tracker: str) -> tuple[Stage, ...]:
    """The stages `sfm run` runs with ``--tracker tracker``, in order."""
    return tuple(s for s in STAGES if s.tracker in ("", tracker))


def writes_same(stage: Stage) -> tuple[Stage, ...]:
    """The other stages that write one of ``stage``'s outputs (track and detect both write
    features.h5): whichever ran last made the file."""
    mine = {stage.output, *stage.extra_outputs}
    return tuple(s for s in STAGES if s is not stage and mine & {s.output, *s.extra_outputs})


def stages_after(stage: Stage) -> tuple[Stage, ...]:
    """The stages after ``stage``, in order."""
    return STAGES[STAGES.index(stage) + 1:]


def command_for_report(report: str) -> str:
    """The command that writes ``reports/<report>.json`` (`sfm run` for the run's own)."""
    stage = BY_REPORT.get(report)
    return stage.name if stage is not None else report.replace("_", "-")
