"""The `sfm` command: a thin layer that parses options, calls one stage, prints a summary.

Every option of a stage's dataclass in ``options.py`` becomes a flag (``max_image_size`` ->
``--max-image-size``); a field of the same name in two sections of one command (``jobs`` of
detect and match) is one flag that sets both. Flags override ``--config``; the effective
options are saved to ``WS/config.yaml``.
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import os
import sys
import time
from collections.abc import Callable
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
from .workspace import Workspace  # noqa: E402

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Structure from motion, one plain command per stage.",
                  context_settings={"help_option_names": ["-h", "--help"]})
console = Console(stderr=True)
log = logging.getLogger("sfm_cli")

STAGE_SECTIONS = {
    "detect": ["camera", "detect"],
    "match": ["match"],
    "bootstrap": ["mapper", "bundle_adjust"],
    "triangulate": ["mapper", "bundle_adjust"],
    "register": ["mapper", "bundle_adjust"],
    "bundle-adjust": ["mapper", "bundle_adjust"],
}
STAGE_SECTIONS["run"] = list(SECTIONS)


def _flag_parameters(sections: list[str]) -> list[inspect.Parameter]:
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


def _options_from(kwargs: dict[str, Any], sections: list[str], config: Path | None
                  ) -> Options:
    opts = load_config(config)
    for section in sections:
        for f in dataclasses.fields(SECTIONS[section]):
            value = kwargs.get(f.name)
            if value is not None:
                setattr(opts.section(section), f.name, value)
    opts.check()
    return opts


def _setup_logging(quiet: bool, verbose: bool) -> None:
    level = logging.WARNING if quiet else logging.DEBUG if verbose else logging.INFO
    log.handlers[:] = [RichHandler(console=console, show_path=False, show_time=False)]
    log.setLevel(level)
    log.propagate = False


def make_progress(quiet: bool) -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), console=console, disable=quiet, transient=True)


def _command(name: str, body: Callable[..., dict[str, Any] | None],
             extra: list[inspect.Parameter], help: str) -> None:
    """Register a command whose signature is ``extra`` + common flags + option flags."""
    sections = STAGE_SECTIONS.get(name, [])
    common = [
        inspect.Parameter("workspace", inspect.Parameter.KEYWORD_ONLY, annotation=Path,
                          default=typer.Option(..., "-w", "--workspace",
                                               help="the workspace folder")),
        inspect.Parameter("config", inspect.Parameter.KEYWORD_ONLY,
                          annotation=Path | None,
                          default=typer.Option(None, "--config",
                                               help="YAML options (sections as in "
                                                    "configs/default.yaml); flags override")),
        inspect.Parameter("quiet", inspect.Parameter.KEYWORD_ONLY, annotation=bool,
                          default=typer.Option(False, "--quiet", "-q",
                                               help="only warnings and errors")),
        inspect.Parameter("verbose", inspect.Parameter.KEYWORD_ONLY, annotation=bool,
                          default=typer.Option(False, "--verbose", "-v",
                                               help="debug messages")),
    ]
    flags = _flag_parameters(sections)

    def wrapper(**kwargs: Any) -> None:
        _setup_logging(kwargs["quiet"], kwargs["verbose"])
        ws = Workspace(kwargs["workspace"])
        try:
            opts = _options_from(kwargs, sections, kwargs["config"]) if sections else None
            if opts is not None:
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

    wrapper.__signature__ = inspect.Signature(extra + common + flags)  # type: ignore[attr-defined]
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


def _path_param(name: str, help: str, argument: bool = False, required: bool = False
                ) -> inspect.Parameter:
    if argument:
        default = typer.Argument(..., help=help, show_default=False)
        return inspect.Parameter(name, inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=Path,
                                 default=default)
    default = typer.Option(... if required else None, f"--{name}", help=help)
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY,
                             annotation=Path if required else Path | None,
                             default=default)


def _text_param() -> inspect.Parameter:
    return inspect.Parameter("text", inspect.Parameter.KEYWORD_ONLY, annotation=bool,
                             default=typer.Option(False, "--text",
                                                  help="write COLMAP's text format"))


# --- the stages -----------------------------------------------------------------------
def _detect(ws: Workspace, opts: Options, images: Path, quiet: bool, **_: Any):
    from .stages import detect

    with make_progress(quiet) as progress:
        return detect.run(ws, opts, StageContext(images=images, progress=progress))


def _match(ws: Workspace, opts: Options, quiet: bool, **_: Any):
    from .stages import match

    with make_progress(quiet) as progress:
        return match.run(ws, opts, StageContext(progress=progress))


def _bootstrap(ws: Workspace, opts: Options, output: Path | None, text: bool, **_: Any):
    from .stages import bootstrap

    return bootstrap.run(ws, opts, StageContext(output=output, text=text))


def _triangulate(ws: Workspace, opts: Options, model: Path | None, output: Path | None,
                 text: bool, **_: Any):
    from .stages import triangulate

    return triangulate.run(ws, opts, StageContext(input=model, output=output, text=text))


def _register(ws: Workspace, opts: Options, input: Path | None, output: Path | None,
              text: bool, quiet: bool, **_: Any):
    from .stages import register

    with make_progress(quiet) as progress:
        report = register.run(ws, opts, StageContext(input=input, output=output, text=text,
                                                     progress=progress))
    message = register.unregistered_message(report, ws.report_path("register"))
    if message:
        log.warning("%s", message)
    return report


def _bundle_adjust(ws: Workspace, opts: Options, input: Path | None,
                   output: Path | None, text: bool, **_: Any):
    from .stages import bundle_adjust

    return bundle_adjust.run(ws, opts, StageContext(input=input, output=output, text=text))


def _run(ws: Workspace, opts: Options, images: Path, force: bool, text: bool,
         quiet: bool, **_: Any):
    from .stages import pipeline

    with make_progress(quiet) as progress:
        return pipeline.run(ws, images, opts, force=force, text=text, progress=progress,
                            log=log)


_command("detect", _detect, [_path_param("images", "the image folder (searched recursively)",
                                         argument=True)],
         "Detect SIFT features (RootSIFT) in every image: WS/features.h5.")
_command("match", _match, [],
         "Match features between image pairs and verify them geometrically: WS/matches.h5.")
_command("bootstrap", _bootstrap,
         [_path_param("output", "model folder to write (default WS/stages/bootstrap)"),
          _text_param()],
         "Choose the initial pair and reconstruct it: WS/stages/bootstrap/.")
_command("triangulate", _triangulate,
         [_path_param("model", "posed model to triangulate (default WS/stages/bootstrap); "
                               "any COLMAP model, e.g. poses from odometry"),
          _path_param("output", "model folder to write (default WS/stages/triangulated)"),
          _text_param()],
         "Triangulate every track seen by two posed images: WS/stages/triangulated/.")
_command("register", _register,
         [_path_param("input", "model to grow (default WS/stages/triangulated)"),
          _path_param("output", "folder of models to write (default WS/stages/registered)"),
          _text_param()],
         "Register further images incrementally (PnP, triangulation, bundle adjustment): "
         "WS/stages/registered/0/, 1/, ...")
_command("bundle-adjust", _bundle_adjust,
         [_path_param("input", "folder of models (default WS/stages/registered)"),
          _path_param("output", "folder of final models (default WS/sparse)"),
          _text_param()],
         "Final robust bundle adjustment and filtering: WS/sparse/0/, WS/points.ply.")
_command("run", _run,
         [_path_param("images", "the image folder (searched recursively)", argument=True),
          inspect.Parameter("force", inspect.Parameter.KEYWORD_ONLY, annotation=bool,
                            default=typer.Option(False, "--force",
                                                 help="redo stages that are up to date")),
          _text_param()],
         "Run every stage in order, skipping those whose outputs are up to date.")


# --- inspection -------------------------------------------------------------------------
def _info(ws: Workspace, model: Path | None, **_: Any):
    from .io.colmap_model import read_model
    from .scene.statistics import mean_reprojection_error

    path = ws.final_model(model)
    rec = read_model(path)
    total = None
    if ws.features_path.exists():
        from .io.features import read_image_names

        total = len(read_image_names(ws.features_path))
    table = Table(title=f"model {path}", show_header=False, title_justify="left")
    table.add_column("what", style="cyan")
    table.add_column("value", justify="right")
    table.add_row("images registered", f"{len(rec.images)}" + (f" / {total}" if total else ""))
    for cam in rec.cameras.values():
        table.add_row(f"camera {cam.camera_id}",
                      f"{cam.model} {cam.width}x{cam.height} "
                      + ", ".join(f"{p:.6g}" for p in cam.params))
    table.add_row("points", f"{rec.num_points:,}")
    table.add_row("observations", f"{rec.num_observations:,}")
    table.add_row("mean track length", f"{rec.mean_track_length():.2f}")
    table.add_row("mean reprojection error", f"{mean_reprojection_error(rec):.3f} px")
    for stage in ("detect", "match", "bootstrap", "triangulate", "register", "bundle_adjust"):
        report = ws.read_report(stage)
        if report:
            table.add_row(f"time: {stage}", f"{sum(report.get('timings', {}).values()):.2f} s")
    Console().print(table)


def _export(ws: Workspace, model: Path | None, format: str, output: Path, **_: Any):
    from .io.colmap_model import read_model, write_model
    from .io.ply import write_ply

    rec = read_model(ws.final_model(model))
    if format == "ply":
        write_ply(output, rec.xyz, rec.rgb)
    elif format in ("colmap-text", "colmap-bin"):
        write_model(rec, output, text=format == "colmap-text")
    else:
        raise SfmError(f"unknown format {format!r}: colmap-text, colmap-bin or ply")
    console.print(f"wrote {output}")


_model_param = _path_param("model", "model folder (default WS/sparse/0)")
_command("info", _info, [_model_param], "Summary table of a model and of the stage times.")


def _doctor(ws: Workspace, as_json: bool, quiet: bool, **_: Any):
    import json

    from .commands.doctor import print_report, run

    report = run(ws)
    if as_json:
        print(json.dumps(report, indent=2))
    else:
        print_report(report, Console(highlight=False, soft_wrap=True), quiet=quiet)
    if not report["consistent"]:
        raise typer.Exit(1)


_command("doctor", _doctor,
         [inspect.Parameter("as_json", inspect.Parameter.KEYWORD_ONLY, annotation=bool,
                            default=typer.Option(False, "--json",
                                                 help="print the findings as JSON on stdout"))],
         "Check the workspace's files against each other (versions, corruption, counts, "
         "stale outputs, leftovers) and say which stage to re-run. Writes nothing.")


# --- report and viewer --------------------------------------------------------------------
def _report(ws: Workspace, model: Path | None, output: Path | None, **_: Any):
    from .commands import report

    return report.run(ws, model=ws.final_model(model), output=output)


def _view(ws: Workspace, model: Path | None, **_: Any):
    from .commands import viewer

    viewer.run(ws, ws.final_model(model))


_command("report", _report,
         [_model_param,
          inspect.Parameter("output", inspect.Parameter.KEYWORD_ONLY, annotation=Path | None,
                            default=typer.Option(None, "-o", "--output",
                                                 help="HTML file to write (default "
                                                      "WS/report.html)"))],
         "A self-contained HTML report (figures embedded): cameras and points, error and "
         "track-length histograms, stage times, per-image errors: WS/report.html.")
_command("view", _view, [_model_param],
         "Open an interactive open3d window with the points and camera frusta (needs a "
         "display and the `viewer` extra).")

_command("export", _export,
         [_model_param,
          inspect.Parameter("format", inspect.Parameter.KEYWORD_ONLY, annotation=str,
                            default=typer.Option(..., "--format",
                                                 help="colmap-text, colmap-bin or ply")),
          inspect.Parameter("output", inspect.Parameter.KEYWORD_ONLY, annotation=Path,
                            default=typer.Option(..., "-o", "--output", help="path to write"))],
         "Convert the final model: COLMAP text or binary, or PLY points.")


# --- against pycolmap and ground truth ------------------------------------------------------
STAGE_SECTIONS["reference"] = ["camera", "detect"]


def _reference(ws: Workspace, opts: Options, images: Path, mapper: str, **_: Any):
    from .commands import reference

    report = reference.run(ws, images, opts, mapper=mapper)
    if report["failed"]:
        raise SfmError(f"the reference failed: {report['message']} "
                       f"(report: {ws.report_path('reference')})")
    if report["cached"]:
        log.info("the reference is up to date (same images and settings): %s",
                 reference.model_dir(ws))
    cached = "yes" if report["cached"] else "no"
    return {**report, "counts": {**report["counts"], "mapper": mapper, "cached": cached}}


def _compare(ws: Workspace, reference: Path | None, quiet: bool, **_: Any):
    from .commands.compare import print_tables, run

    result = run(ws, reference)
    if not quiet:
        print_tables(result, Console())
        console.print(f"wrote {ws.root / 'compare.json'}")


def _evaluate(ws: Workspace, gt: Path, gt_format: str, model: Path | None,
              output: Path | None, as_json: bool, quiet: bool, **_: Any):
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
         [_path_param("images", "the image folder (searched recursively)", argument=True),
          inspect.Parameter("mapper", inspect.Parameter.KEYWORD_ONLY, annotation=str,
                            default=typer.Option("incremental", "--mapper",
                                                 help="pycolmap's mapper: incremental or "
                                                      "global (GLOMAP)"))],
         "Run pycolmap's pipeline on the same images with the same camera settings, as the "
         "yardstick: WS/reference/ (cached while images and settings are unchanged).")
_command("compare", _compare,
         [_path_param("reference", "COLMAP model to compare with, text or binary (default "
                                   "WS/reference/sparse/0)")],
         "Our final model side by side with the reference, after a robust similarity "
         "alignment: WS/compare.json.")
_command("evaluate", _evaluate,
         [_path_param("gt", "ground truth: a file or folder", required=True),
          inspect.Parameter("gt_format", inspect.Parameter.KEYWORD_ONLY, annotation=str,
                            default=typer.Option("auto", "--gt-format",
                                                 help="auto, colmap, strecha, middlebury or "
                                                      "bundler")),
          _path_param("model", "model folder to evaluate (default WS/sparse/0), e.g. "
                               "WS/reference/sparse/0"),
          _path_param("output", "JSON file to write (default WS/evaluation.json)"),
          inspect.Parameter("as_json", inspect.Parameter.KEYWORD_ONLY, annotation=bool,
                            default=typer.Option(False, "--json",
                                                 help="print the result as JSON on stdout"))],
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

