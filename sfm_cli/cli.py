"""The `sfm` command: typer wiring only. Each command parses its flags, calls one function and
prints a summary.

The stage commands and their flags come from the stage table (``stages/registry.py``): every
option of a stage's sections (``options.py``) becomes a flag (``max_image_size`` ->
``--max-image-size``); a field of the same name in two sections of one command (``jobs`` of
detect and match) is one flag that sets both. Flags override ``--config``; the effective
options are saved to ``WS/config.yaml``. The other commands live in ``commands/``.
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.logging import RichHandler
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

# The work is parallel over images and pairs (threads or processes) and the linear algebra is
# small: a multi-threaded BLAS only adds stalls when the cores are busy. Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

from . import __version__  # noqa: E402
from .errors import SfmError  # noqa: E402
from .options import SECTIONS, Options, load_config, save_config  # noqa: E402
from .stages.common import StageContext  # noqa: E402
from .stages.registry import STAGES, Stage  # noqa: E402
from .workspace import Workspace  # noqa: E402

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Structure from motion, one plain command per stage.",
                  context_settings={"help_option_names": ["-h", "--help"]})
console = Console(stderr=True)
log = logging.getLogger("sfm_cli")


# --- parameters -------------------------------------------------------------------------------
def _flag_parameters(sections: Sequence[str]) -> list[inspect.Parameter]:
    """One keyword parameter per option field of the sections (merged by name)."""
    params: dict[str, inspect.Parameter] = {}
    for section in sections:
        for f in dataclasses.fields(SECTIONS[section]):
            if f.name in params:
                continue
            default = f.default
            kind = type(default) if default is not None else bool
            flag = "--" + f.name.replace("_", "-")
            decls = [f"{flag}/--no-{flag[2:]}"] if kind is bool else [flag]
            params[f.name] = inspect.Parameter(
                f.name, inspect.Parameter.KEYWORD_ONLY, annotation=kind | None,
                default=typer.Option(None, *decls, help=f.metadata["help"],
                                     show_default=str(default), rich_help_panel=section))
    return list(params.values())


def _option(name: str, annotation: Any, default: Any, *decls: str, help: str
            ) -> inspect.Parameter:
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=annotation,
                             default=typer.Option(default, *decls, help=help))


def _path_param(name: str, help: str, argument: bool = False, required: bool = False
                ) -> inspect.Parameter:
    if argument:
        default = typer.Argument(..., help=help, show_default=False)
        return inspect.Parameter(name, inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=Path,
                                 default=default)
    return _option(name, Path if required else Path | None, ... if required else None,
                   f"--{name}", help=help)


def _flag(name: str, flag: str, help: str) -> inspect.Parameter:
    return _option(name, bool, False, flag, help=help)


_IMAGES = _path_param("images", "the image folder (searched recursively)", argument=True)
_IMAGES_OR_VIDEO = _path_param("images", "the image folder (searched recursively, the frames of "
                                         "a sequence in name order), or a video file",
                               argument=True)
_TEXT = _flag("text", "--text", "write COLMAP's text format")
_JSON = _flag("as_json", "--json", "print the result as JSON on stdout")
_MODEL = _path_param("model", "model folder (default WS/sparse/0)")
_COMMON = [
    _option("workspace", Path, ..., "-w", "--workspace", help="the workspace folder"),
    _option("config", Path | None, None, "--config",
            help="YAML options (sections as in configs/default.yaml); flags override"),
    _option("quiet", bool, False, "--quiet", "-q", help="only warnings and errors"),
    _option("verbose", bool, False, "--verbose", "-v", help="debug messages"),
]


def _options_from(kwargs: dict[str, Any], sections: Sequence[str], config: Path | None
                  ) -> Options:
    opts = load_config(config)
    for section in sections:
        for f in dataclasses.fields(SECTIONS[section]):
            value = kwargs.get(f.name)
            if value is not None:
                setattr(opts.section(section), f.name, value)
    opts.check()
    return opts


# --- one command ------------------------------------------------------------------------------
def _setup_logging(quiet: bool, verbose: bool) -> None:
    level = logging.WARNING if quiet else logging.DEBUG if verbose else logging.INFO
    log.handlers[:] = [RichHandler(console=console, show_path=False, show_time=False)]
    log.setLevel(level)
    log.propagate = False


def make_progress(quiet: bool) -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), console=console, disable=quiet, transient=True)


def _command(name: str, body: Callable[..., dict[str, Any] | None],
             extra: list[inspect.Parameter], help: str, sections: Sequence[str] = (),
             workspace: bool = True) -> None:
    """Register a command whose signature is ``extra`` + common flags + option flags. ``body``
    gets the workspace (None for a command without ``-w``), the options (None without
    sections) and every parameter by name."""

    def wrapper(**kwargs: Any) -> None:
        _setup_logging(kwargs["quiet"], kwargs["verbose"])
        ws = Workspace(kwargs["workspace"]) if workspace else None
        try:
            opts = _options_from(kwargs, sections, kwargs["config"]) if sections else None
            if opts is not None and ws is not None:
                ws.root.mkdir(parents=True, exist_ok=True)
                save_config(opts, ws.config_path)
            start = time.perf_counter()
            report = body(ws=ws, opts=opts, **kwargs)
            if report is not None and not kwargs["quiet"]:
                _print_summary(name, report, time.perf_counter() - start)
        except SfmError as err:
            console.print(f"[bold red]error:[/] {escape(str(err))}", highlight=False,
                          soft_wrap=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            console.print("[bold red]interrupted[/]: outputs of the unfinished stage were "
                          "not written; run the command again to resume")
            raise typer.Exit(130) from None

    common = _COMMON if workspace else _COMMON[1:]
    params = extra + common + _flag_parameters(sections)
    wrapper.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    wrapper.__doc__ = help
    app.command(name, help=help)(wrapper)


def _print_summary(name: str, report: dict[str, Any], seconds: float) -> None:
    table = Table(title=f"sfm {name}", show_header=False, title_justify="left")
    table.add_column("what", style="cyan")
    table.add_column("value", justify="right")
    for key, value in report.get("counts", {}).items():
        table.add_row(key.replace("_", " "), f"{value:,}" if isinstance(value, int) else
                      str(value))
    for part, secs in report.get("timings", {}).items():
        table.add_row(f"time: {part}", f"{secs:.2f} s")
    table.add_row("wall time", f"{seconds:.2f} s")
    for key in ("unregistered_images", "skipped_files"):
        if report.get(key):
            items = report[key]
            shown = ", ".join(str(i if isinstance(i, str) else i.get("file", i)) for i in
                              items[:6])
            table.add_row(key.replace("_", " "), shown + (" ..." if len(items) > 6 else ""))
    console.print(table)


# --- the stages, from the stage table ---------------------------------------------------------
def _stage_parameters(stage: Stage) -> list[inspect.Parameter]:
    params = [_IMAGES_OR_VIDEO if stage.tracker == "klt" else _IMAGES] if stage.reads_images \
        else []
    if stage.input_flag:
        params.append(_path_param(stage.input_flag, stage.input_help))
    if stage.output_help:
        params.append(_path_param("output", stage.output_help))
    if stage.models:
        params.append(_TEXT)
    return params


def _stage_body(stage: Stage) -> Callable[..., dict[str, Any]]:
    def body(ws: Workspace, opts: Options, quiet: bool, **kwargs: Any) -> dict[str, Any]:
        ctx = StageContext(images=kwargs.get("images"), input=kwargs.get(stage.input_flag),
                           output=kwargs.get("output"), text=kwargs.get("text", False))
        if stage.shows_progress:
            with make_progress(quiet) as progress:
                report = stage.run(ws, opts, dataclasses.replace(ctx, progress=progress))
        else:
            report = stage.run(ws, opts, ctx)
        message = stage.notice(ws, report)
        if message:
            log.warning("%s", message)
        return report

    return body


for _stage in STAGES:
    _command(_stage.name, _stage_body(_stage), _stage_parameters(_stage), _stage.help,
             _stage.sections)


def _run(ws: Workspace, opts: Options, images: Path, force: bool, text: bool, quiet: bool,
         **_: Any) -> dict[str, Any]:
    from .stages import pipeline

    with make_progress(quiet) as progress:
        return pipeline.run(ws, opts, StageContext(images=images, text=text, progress=progress),
                            force=force)


_command("run", _run,
         [_IMAGES_OR_VIDEO, _flag("force", "--force", "redo stages that are up to date"), _TEXT],
         "Run every stage in order, skipping those whose outputs are up to date. A video is "
         "first cut into frames (WS/frames/, as `sfm frames`); --tracker klt tracks them "
         "(`sfm track`) instead of detect and match.",
         list(SECTIONS))


def _frames(opts: Options, video: Path, output: Path, **_: Any) -> dict[str, Any]:
    from .stages import frames

    return frames.run(video, output, opts.frames)


_command("frames", _frames,
         [_path_param("video", "the video file", argument=True),
          _option("output", Path, ..., "-o", "--output", help="folder to write the frames to")],
         "Write the frames of a video as numbered PNG images (<frame index>.png), every frame "
         "or --fps / --num-frames of them chosen by index, blurred ones dropped (--max-blur).",
         ["frames"], workspace=False)


def _factorize(ws: Workspace, opts: Options, frames: str, output: Path, text: bool,
               **_: Any) -> dict[str, Any]:
    from .commands import factorize

    return factorize.run(ws, opts, frames, output, text=text)


_command("factorize", _factorize,
         [_option("frames", str, "", "--frames",
                  help="A:B: the images A..B-1 of features.h5 in name order (default: from the "
                       "first, as many as share enough complete tracks)"),
          _option("output", Path, ..., "-o", "--output", help="model folder to write"), _TEXT],
         "Tomasi-Kanade factorization of the tracks seen in every image of a window, upgraded "
         "to the perspective camera by bundle adjustment: a COLMAP model that `sfm register "
         "--input MODEL` continues from.",
         ["bundle_adjust"])


# --- inspection -------------------------------------------------------------------------------
def _info(ws: Workspace, model: Path | None, **_: Any) -> None:
    from .commands import info

    info.print_table(info.run(ws, model), Console())


def _export(ws: Workspace, model: Path | None, format: str, output: Path, **_: Any) -> None:
    from .commands import export

    export.run(ws, model, format, output)
    console.print(f"wrote {output}")


def _doctor(ws: Workspace, as_json: bool, quiet: bool, **_: Any) -> None:
    import json

    from .commands.doctor import print_report, run

    report = run(ws)
    if as_json:
        print(json.dumps(report, indent=2))
    else:
        print_report(report, Console(highlight=False, soft_wrap=True), quiet=quiet)
    if not report["consistent"]:
        raise typer.Exit(1)


_command("info", _info, [_MODEL], "Summary table of a model and of the stage times.")
_command("doctor", _doctor,
         [_flag("as_json", "--json", "print the findings as JSON on stdout")],
         "Check the workspace's files against each other (versions, corruption, counts, "
         "stale outputs, leftovers) and say which stage to re-run. Writes nothing.")


# --- report and viewer ------------------------------------------------------------------------
def _report(ws: Workspace, model: Path | None, output: Path | None, **_: Any):
    from .commands import report

    return report.run(ws, model=ws.final_model(model), output=output)


def _view(ws: Workspace, model: Path | None, **_: Any) -> None:
    from .commands import viewer

    viewer.run(ws, ws.final_model(model))


_command("report", _report,
         [_MODEL, _option("output", Path | None, None, "-o", "--output",
                          help="HTML file to write (default WS/report.html)")],
         "A self-contained HTML report (figures embedded): cameras and points, error and "
         "track-length histograms, stage times, per-image errors: WS/report.html.")
_command("view", _view, [_MODEL],
         "Open an interactive open3d window with the points and camera frusta (needs a "
         "display and the `viewer` extra).")
_command("export", _export,
         [_MODEL, _option("format", str, ..., "--format", help="colmap-text, colmap-bin or ply"),
          _option("output", Path, ..., "-o", "--output", help="path to write")],
         "Convert the final model: COLMAP text or binary, or PLY points.")


# --- against pycolmap and ground truth --------------------------------------------------------
def _reference(ws: Workspace, opts: Options, images: Path, mapper: str, **_: Any):
    from .commands import reference

    report = reference.run(ws, images, opts, mapper=mapper)
    if report["failed"]:
        raise SfmError(f"the reference failed: {report['message']} "
                       f"(report: {ws.report_path('reference')})")
    if report["cached"]:
        log.info("the reference is up to date (same images and settings): %s",
                 ws.reference_model_dir)
    cached = "yes" if report["cached"] else "no"
    return {**report, "counts": {**report["counts"], "mapper": mapper, "cached": cached}}


def _compare(ws: Workspace, reference: Path | None, quiet: bool, **_: Any) -> None:
    from .commands.compare import print_tables, run

    result = run(ws, reference)
    if not quiet:
        print_tables(result, Console())
        console.print(f"wrote {ws.compare_path}")


def _evaluate(ws: Workspace, gt: Path, gt_format: str, model: Path | None,
              output: Path | None, as_json: bool, quiet: bool, **_: Any) -> None:
    import json

    from .commands.evaluate import print_table, run
    from .io.files import json_safe

    result = run(ws, gt, gt_format, model, output)
    if as_json:
        print(json.dumps(json_safe(result), indent=2))
    elif not quiet:
        print_table(result, Console())
        console.print(f"wrote {result['output']}")


_command("reference", _reference,
         [_IMAGES, _option("mapper", str, "incremental", "--mapper",
                           help="pycolmap's mapper: incremental or global (GLOMAP)")],
         "Run pycolmap's pipeline on the same images with the same camera settings, as the "
         "yardstick: WS/reference/ (cached while images and settings are unchanged).",
         ["camera", "detect"])
_command("compare", _compare,
         [_path_param("reference", "COLMAP model to compare with, text or binary (default "
                                   "WS/reference/sparse/0)")],
         "Our final model side by side with the reference, after a robust similarity "
         "alignment: WS/compare.json.")
_command("evaluate", _evaluate,
         [_path_param("gt", "ground truth: a file or folder", required=True),
          _option("gt_format", str, "auto", "--gt-format",
                  help="auto, colmap, strecha, middlebury, bundler or kitti"),
          _path_param("model", "model folder to evaluate (default WS/sparse/0), e.g. "
                               "WS/reference/sparse/0"),
          _path_param("output", "JSON file to write (default WS/evaluation.json)"), _JSON],
         "Accuracy against ground truth: pose errors after similarity alignment and "
         "relative-pose AUC@1/3/5/10: WS/evaluation.json.")


@app.command("version")
def version() -> None:
    """Print the version."""
    print(__version__)


def main() -> None:  # pragma: no cover - the console script calls app()
    app(prog_name="sfm")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
