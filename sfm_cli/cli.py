"""The `sfm` command: typer wiring only. Each command parses its flags, calls one function and
prints a summary.

The stage commands and their flags come from the stage table (``stages/registry.py``): every
option of a stage's sections (``options.py``) becomes a flag (``max_image_size`` ->
``--max-image-size``); a field of the same name in two sections of one command (``jobs`` of
detect and match) is one flag that sets both. Flags override ``--config``; the effective
options are saved to ``WS/config.yaml``. The other commands live in ``commands/``.
"""

from __future__ import annotations

import contextlib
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
from .commands import EXPORT_FORMATS  # noqa: E402
from .errors import (  # noqa: E402
    EXIT_ERROR,
    EXIT_INTERRUPTED,
    EXIT_TERMINATED,
    SfmError,
    Terminated,
    sigterm_raises,
    user_message,
)
from .options import SECTIONS, Options, load_config, save_config  # noqa: E402
from .stages.common import StageContext, keep_heap  # noqa: E402
from .stages.registry import STAGES, Stage  # noqa: E402
from .workspace import Workspace  # noqa: E402

keep_heap()  # the mapper's large arrays reuse their pages (see keep_heap)

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Structure from motion, one plain command per stage.",
                  context_settings={"help_option_names": ["-h", "--help"]})
console = Console(stderr=True)
log = logging.getLogger("sfm_cli")


# --- parameters -------------------------------------------------------------------------------
def _flag_parameters(sections: Sequence[str], exclude: Sequence[str] = ()
                     ) -> list[inspect.Parameter]:
    """One keyword parameter per option field of the sections (merged by name), but those
    named in ``exclude``."""
    params: dict[str, inspect.Parameter] = {}
    for section in sections:
        for f in dataclasses.fields(SECTIONS[section]):
            if f.name in params or f.name in exclude:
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
_EXECUTOR = [
    _option("executor", str, "local", "--executor",
            help="where the images and pairs are worked on: local (this machine's threads or "
                 "processes) or dask (the workers of a Dask cluster)"),
    _option("scheduler", str | None, None, "--scheduler",
            help="with --executor dask: the scheduler's address, tcp://HOST:8786 (default: a "
                 "cluster on this machine of --jobs workers)"),
]
_WAIT = _flag("wait", "--wait", "if another process is writing the workspace, wait for it to "
                                "finish instead of exiting")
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
             locks: bool = False, workspace: bool = True, exclude: Sequence[str] = ()) -> None:
    """Register a command whose signature is ``extra`` + common flags + option flags (but
    those named in ``exclude``). ``body``
    gets the workspace (None for a command without ``-w``), the options (None without
    sections) and every parameter by name.
    A command that ``locks`` writes the workspace: it holds the workspace's lock (``--wait``
    waits for another holder) and, with sections, creates the workspace."""

    def wrapper(**kwargs: Any) -> None:
        _setup_logging(kwargs["quiet"], kwargs["verbose"])
        ws = Workspace(kwargs["workspace"]) if workspace else None
        with sigterm_raises():
            try:
                opts = _options_from(kwargs, sections, kwargs["config"]) if sections else None
                # A command that only writes beside existing files needs no lock (and creates
                # no folder) where there is no workspace: it fails on its missing inputs.
                locked = ws is not None and locks and (opts is not None or ws.root.is_dir())
                with ws.lock(wait=kwargs["wait"]) if locked else contextlib.nullcontext():
                    if opts is not None and ws is not None:
                        save_config(opts, ws.config_path)
                    start = time.perf_counter()
                    report = body(ws=ws, opts=opts, **kwargs)
                if report is not None and not kwargs["quiet"]:
                    _print_summary(name, report, time.perf_counter() - start)
            except (SfmError, OSError) as err:
                log.debug("the error's traceback:", exc_info=True)
                console.print(f"[bold red]error:[/] {escape(user_message(err) or str(err))}",
                              highlight=False, soft_wrap=True)
                if isinstance(err, OSError):
                    _exit_if_hdf5_is_stuck(EXIT_ERROR)
                raise typer.Exit(EXIT_ERROR) from None
            except Terminated:
                console.print("[bold red]terminated[/] (SIGTERM): outputs of the unfinished "
                              "stage were not written, what it finished is kept in "
                              "checkpoints; run the command again to resume", soft_wrap=True)
                raise typer.Exit(EXIT_TERMINATED) from None
            except KeyboardInterrupt:
                console.print("[bold red]interrupted[/]: outputs of the unfinished stage were "
                              "not written; run the command again to resume", soft_wrap=True)
                raise typer.Exit(EXIT_INTERRUPTED) from None

    common = _COMMON if workspace else _COMMON[1:]
    params = (extra + common + ([_WAIT] if locks and workspace else [])
              + _flag_parameters(sections, exclude))
    wrapper.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    wrapper.__doc__ = help
    app.command(name, help=help)(wrapper)


def _exit_if_hdf5_is_stuck(code: int) -> None:
    """Leave at once when an HDF5 file is still open for writing after an OS error: the
    library could not close a file whose write failed, and would crash the interpreter's exit
    (see ``io.files.hdf5_files_open_for_writing``). The temporary files and the lock are
    released by now."""
    from .io.files import hdf5_files_open_for_writing

    if hdf5_files_open_for_writing():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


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
    if stage.distributed:
        params += _EXECUTOR
    return params


def _executor(opts: Options, sections: Sequence[str], executor: str = "local",
              scheduler: str | None = None, **_: Any) -> Any:
    """The executor of the flags, a LocalCluster sized by the sections' ``jobs``."""
    from .stages.executor import open_executor

    jobs = [getattr(opts.section(s), "jobs", 0) for s in sections]
    return open_executor(executor, scheduler, max(jobs, default=0))


def _stage_body(stage: Stage) -> Callable[..., dict[str, Any]]:
    def body(ws: Workspace, opts: Options, quiet: bool, **kwargs: Any) -> dict[str, Any]:
        ctx = StageContext(images=kwargs.get("images"), input=kwargs.get(stage.input_flag),
                           output=kwargs.get("output"), text=kwargs.get("text", False))
        with contextlib.ExitStack() as stack:
            if stage.distributed:
                ctx = dataclasses.replace(
                    ctx, executor=stack.enter_context(_executor(opts, stage.sections, **kwargs)))
            if stage.shows_progress:
                progress = stack.enter_context(make_progress(quiet))
                ctx = dataclasses.replace(ctx, progress=progress)
            report = stage.run(ws, opts, ctx)
        message = stage.notice(ws, report)
        if message:
            log.warning("%s", message)
        return report

    return body


for _stage in STAGES:
    _command(_stage.name, _stage_body(_stage), _stage_parameters(_stage), _stage.help,
             _stage.sections, locks=True)


def _run(ws: Workspace, opts: Options, images: Path, force: bool, text: bool, quiet: bool,
         **kwargs: Any) -> dict[str, Any]:
    from .stages import pipeline

    with _executor(opts, SECTIONS, **kwargs) as executor, make_progress(quiet) as progress:
        return pipeline.run(ws, opts, StageContext(images=images, text=text, progress=progress,
                                                   executor=executor), force=force)


_command("run", _run,
         [_IMAGES_OR_VIDEO, _flag("force", "--force", "redo stages that are up to date"), _TEXT,
          *_EXECUTOR],
         "Run every stage in order, skipping those whose outputs are up to date. A video is "
         "first cut into frames (WS/frames/, as `sfm frames`); --tracker klt tracks them "
         "(`sfm track`) instead of detect and match.",
         list(SECTIONS), locks=True)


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
         ["bundle_adjust"], locks=True)


def _batch(opts: Options, folders: list[Path], output: Path, batch_jobs: int,
           retry_failed: bool, force: bool, text: bool, executor: str, scheduler: str | None,
           quiet: bool, **_: Any) -> None:
    from .commands import batch

    settings = batch.BatchSettings(jobs=batch_jobs, retry_failed=retry_failed, force=force,
                                   text=text, executor=executor, scheduler=scheduler)
    with make_progress(quiet) as progress:
        result = batch.run(folders, output, opts, settings, progress)
    if not quiet:
        batch.print_summary(result, Console())
    if result["exit_code"]:
        raise typer.Exit(result["exit_code"])


_command("batch", _batch,
         [inspect.Parameter("folders", inspect.Parameter.POSITIONAL_OR_KEYWORD,
                            annotation=list[Path],
                            default=typer.Argument(..., help="image folders, one job each",
                                                   show_default=False)),
          _option("output", Path, ..., "-o", "--output",
                  help="the batch's folder: a workspace OUT/<folder name>/ per folder, the "
                       "job table OUT/batch.json and OUT/batch.csv"),
          _option("batch_jobs", int, 1, "--jobs",
                  help="jobs at once, each a process (with --executor dask and no "
                       "--scheduler: the workers of the local cluster); each job's stages "
                       "use detect.jobs and match.jobs of --config"),
          _flag("retry_failed", "--retry-failed", "run the jobs that failed before again "
                                                  "(else they are left failed)"),
          _flag("force", "--force", "run every job and every stage again"), _TEXT,
          _option("executor", str, "local", "--executor",
                  help="where the jobs run: local (processes of this machine) or dask (tasks "
                       "of a Dask cluster, each starting the job's process)"),
          _EXECUTOR[1]],
         "Run `sfm run` on each image folder in its own workspace OUT/<folder name>/, with "
         "a job table OUT/batch.json and OUT/batch.csv; complete jobs are skipped on a "
         "rerun. Exit code 0 only when every job succeeded.",
         list(SECTIONS), workspace=False, exclude=("jobs",))


# --- inspection -------------------------------------------------------------------------------
def _info(ws: Workspace, model: Path | None, **_: Any) -> None:
    from .commands import info

    info.print_table(info.run(ws, model), Console())


def _export(ws: Workspace, model: Path | None, format: str, output: Path,
            images: Path | None, fps: float | None, quiet: bool, **_: Any) -> None:
    from .commands import export

    export.run(ws, model, format, output, images, fps)
    if not quiet:
        console.print(f"wrote {output}")


def _doctor(ws: Workspace, as_json: bool, quiet: bool, clean: bool, wait: bool, **_: Any
            ) -> None:
    import json

    from .commands import doctor
    from .commands.doctor import print_report, run

    if clean:  # the one case doctor writes: it holds the lock, so no stage is writing
        with ws.lock(wait=wait, create=False):
            for path in doctor.clean(ws):
                console.print(f"removed {path}", highlight=False, soft_wrap=True)
    report = run(ws)
    if as_json:
        print(json.dumps(report, indent=2))
    else:
        print_report(report, Console(highlight=False, soft_wrap=True), quiet=quiet)
    if not report["consistent"]:
        raise typer.Exit(1)


_command("info", _info, [_MODEL], "Summary table of a model and of the stage times.")
_command("doctor", _doctor,
         [_flag("as_json", "--json", "print the findings as JSON on stdout"),
          _flag("clean", "--clean", "first remove the leftovers of interrupted writes "
                                    "(.tmp-*, .old-*) and stale checkpoints"), _WAIT],
         "Check the workspace's files against each other (versions, corruption, counts, "
         "stale outputs, leftovers) and say which stage to re-run. Writes nothing, unless "
         "--clean.")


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
         "track-length histograms, stage times, per-image errors: WS/report.html.",
         locks=True)
_command("view", _view, [_MODEL],
         "Open an interactive open3d window with the points and camera frusta (needs a "
         "display and the `viewer` extra).")
_command("export", _export,
         [_MODEL, _option("format", str, ..., "--format", help=", ".join(EXPORT_FORMATS)),
          _option("output", Path, ..., "-o", "--output", help="path to write"),
          _path_param("images", "nerfstudio: the image folder to copy from (default: the one "
                                "`sfm detect` recorded)"),
          _option("fps", float | None, None, "--fps",
                  help="tum: the times are the frame numbers of the names over this rate "
                       "(default: the video's presentation times for `sfm run VIDEO`, else "
                       "numeric names, else the rank)")],
         "Convert the final model: COLMAP text or binary, PLY points, nerfstudio's "
         "transforms.json, Bundler, NVM, a COLMAP database.db of the features and matches, "
         "or the camera trajectory (TUM or KITTI poses, for evo).")


# --- into the tools people use next -----------------------------------------------------------
def _undistort(ws: Workspace, model: Path | None, output: Path, images: Path | None,
               max_image_size: int, blank_pixels: float, quiet: bool, **_: Any
               ) -> dict[str, Any]:
    from .commands import undistort
    from .geometry.undistortion import UndistortOptions

    report = undistort.run(ws, output, model, UndistortOptions(
        blank_pixels=blank_pixels, max_image_size=max_image_size), images)
    if not quiet:
        console.print(f"wrote {output}/images, {output}/sparse (and sparse/0), {output}/stereo")
    return report


def _import(ws: Workspace, colmap_db: Path, images: Path | None, **_: Any) -> dict[str, Any]:
    from .commands import import_colmap

    return import_colmap.run(ws, colmap_db, images)


def _align(ws: Workspace, gps: bool, ref: Path | None, model: Path | None,
           output: Path | None, max_error: float, text: bool, quiet: bool, **_: Any
           ) -> dict[str, Any]:
    from .commands import align

    report = align.run(ws, gps=gps, ref=ref, model=model, output=output, max_error=max_error,
                       text=text)
    if not quiet:
        console.print(f"wrote {report['output']}: scale {report['scale']:.6g}, inlier RMSE "
                      f"{report['errors']['inlier_rmse']:.3g} (residuals in "
                      f"{ws.report_path('align')})", highlight=False, soft_wrap=True)
    return report


_command("align", _align,
         [_flag("gps", "--gps", "align to the images' EXIF GPS positions (local east-north-up "
                                "metres, origin at their mean)"),
          _path_param("ref", "align to the positions of a file of 'name x y z' lines "
                             "(COLMAP's model_aligner ref_images)"),
          _MODEL, _option("output", Path | None, None, "-o", "--output",
                          help="model folder to write (default: the final model, replaced, "
                               "with WS/points.ply)"),
          _option("max_error", float, 0.0, "--max-error",
                  help="inlier threshold in the positions' units (metres for --gps); 0: 5 % "
                       "of their spread"), _TEXT],
         "Move, turn and scale the model onto known camera positions (a robust similarity), "
         "as COLMAP's model_aligner: per-image residuals in WS/reports/align.json.",
         locks=True)

_IMAGES_OPTION = _path_param("images", "the image folder (default: the one `sfm detect` "
                                       "recorded)")
_command("undistort", _undistort,
         [_MODEL, _option("output", Path, ..., "-o", "--output",
                          help="the dense workspace to write"), _IMAGES_OPTION,
          _option("max_image_size", int, -1, "--max-image-size",
                  help="largest side of the undistorted images (-1: no limit)"),
          _option("blank_pixels", float, 0.0, "--blank-pixels",
                  help="0: crop to the valid region (no black border); 1: keep every pixel")],
         "Undistort the images to PINHOLE cameras in COLMAP's dense workspace layout "
         "(OUT/images, OUT/sparse and OUT/sparse/0, OUT/stereo): for COLMAP's MVS, OpenMVS "
         "and Gaussian splatting.")
_command("import", _import,
         [_option("colmap_db", Path, ..., "--colmap-db",
                  help="a COLMAP database.db to take the features and verified matches from"),
          _path_param("images", "the image folder (optional: content hashes and keypoint "
                                "colours)")],
         "Keypoints, descriptors and verified matches from a COLMAP database into WS/features.h5 "
         "and WS/matches.h5, for `sfm bootstrap` and the stages after it.", locks=True)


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
         ["camera", "detect"], locks=True)
_command("compare", _compare,
         [_path_param("reference", "COLMAP model to compare with, text or binary (default "
                                   "WS/reference/sparse/0)")],
         "Our final model side by side with the reference, after a robust similarity "
         "alignment: WS/compare.json.", locks=True)
_command("evaluate", _evaluate,
         [_path_param("gt", "ground truth: a file or folder", required=True),
          _option("gt_format", str, "auto", "--gt-format",
                  help="auto, colmap, strecha, middlebury, bundler, kitti or tum"),
          _path_param("model", "model folder to evaluate (default WS/sparse/0), e.g. "
                               "WS/reference/sparse/0"),
          _path_param("output", "JSON file to write (default WS/evaluation.json)"), _JSON],
         "Accuracy against ground truth: pose errors after similarity alignment and "
         "relative-pose AUC@1/3/5/10: WS/evaluation.json.", locks=True)


@app.command("version")
def version() -> None:
    """Print the version."""
    print(__version__)


def main() -> None:  # pragma: no cover - the console script calls app()
    app(prog_name="sfm")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
