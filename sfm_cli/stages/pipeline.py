"""`sfm run`: every stage in order, skipping those that are up to date.

A stage is up to date when its output exists, is newer than each of its inputs, and its
report records the same options (of the sections it uses) as this run's. So, as with make,
touching ``matches.h5`` re-runs only the stages after it.
"""

from __future__ import annotations

import logging
import os
import resource
import time
from pathlib import Path
from typing import Any

from .. import WORKSPACE_FORMAT_VERSION
from ..errors import SfmError
from ..io.files import newest_mtime
from ..io.images import list_images
from ..options import Options
from ..scene.correspondence_graph import GraphCache
from ..workspace import Workspace
from .common import StageContext, cpu_seconds, release_heap
from .frames import images_folder
from .registry import Stage, pipeline_stages, writes_same

log = logging.getLogger("sfm_cli")


def is_up_to_date(ws: Workspace, stage: Stage, inputs: list[Path], opts: Options) -> bool:
    """Whether ``stage``'s output exists, is newer than ``inputs`` and was made by this layout
    version with the same options of its sections as ``opts``."""
    try:
        report = ws.read_report(stage.report)
    except SfmError:  # a damaged report: the stage is redone and writes a new one
        return False
    output = stage.output_path(ws)
    if report is None or not output.exists():
        return False
    if report.get("format_version") != WORKSPACE_FORMAT_VERSION:
        return False  # written by another layout version: redo it
    recorded = {s: v for s, v in report.get("options", {}).items() if s in stage.sections}
    if opts.as_dict(stage.sections) != recorded:
        return False
    if _overwritten(ws, stage):
        return False
    newest_input = max((newest_mtime(p) for p in inputs), default=0.0)
    return newest_mtime(output) >= newest_input


def _overwritten(ws: Workspace, stage: Stage) -> bool:
    """Whether a stage that writes the same file ran after ``stage`` (its report is newer):
    then the output is that stage's, not this one's (detect after track, say)."""
    mine = ws.report_path(stage.report).stat().st_mtime_ns
    for other in writes_same(stage):
        path = ws.report_path(other.report)
        if path.exists() and path.stat().st_mtime_ns > mine:
            return True
    return False


def stage_inputs(ws: Workspace, stage: Stage, images: Path, image_files: list[Path],
                 opts: Options) -> list[Path]:
    """What ``stage``'s output must be newer than: its inputs, the images for the stage that
    reads them, and detect's mask folder (a mask edited in place redoes it)."""
    inputs = stage.input_paths(ws) + ([images, *image_files] if stage.reads_images else [])
    if stage.name == "detect" and opts.detect.mask_path:
        inputs.append(Path(opts.detect.mask_path))
    return inputs


def stages_to_run(ws: Workspace, opts: Options, images: Path) -> list[str]:
    """The stages `sfm run` would run now on the image folder ``images`` (none: the workspace
    is up to date). Reads only reports and modification times, so it costs next to nothing."""
    image_files = [images / name for name in list_images(images)]
    return [stage.name for stage in pipeline_stages(opts.pipeline.tracker)
            if not is_up_to_date(ws, stage, stage_inputs(ws, stage, images, image_files, opts),
                                 opts)]


def _process_age() -> float | None:
    """Seconds since this process started (Linux), so that start-up and imports count. The
    start is in clock ticks since boot; /proc/stat's boot time is whole seconds, too coarse."""
    try:
        start_ticks = int(open("/proc/self/stat").read().rsplit(")", 1)[1].split()[19])
        since_boot = time.clock_gettime(time.CLOCK_BOOTTIME)
    except (OSError, ValueError, IndexError, AttributeError):
        return None
    return since_boot - start_ticks / os.sysconf("SC_CLK_TCK")


def profile(parts: dict[str, dict[str, float]], ran: list[str], run_seconds: float
            ) -> dict[str, Any]:
    """Where the time of this `sfm run` went: each stage that ran and its parts (seconds and
    share of the stages' total), the largest parts first, the time outside the stages, CPU
    time and the peak memory (largest resident set) of this process and of its workers."""
    stage_total = sum(sum(p.values()) for p in parts.values())
    share = (lambda x: round(100.0 * x / stage_total, 1)) if stage_total > 0 else (lambda x: 0.0)
    largest = sorted(((f"{stage}.{part}", seconds) for stage, p in parts.items()
                      for part, seconds in p.items()), key=lambda item: -item[1])
    own, workers = resource.getrusage(resource.RUSAGE_SELF), \
        resource.getrusage(resource.RUSAGE_CHILDREN)
    age = _process_age()
    return {
        "ran": ran,
        "stages": {stage: {"seconds": sum(p.values()), "percent": share(sum(p.values())),
                           "parts": p} for stage, p in parts.items() if stage in ran},
        "largest_parts": [{"part": name, "seconds": seconds, "percent": share(seconds)}
                          for name, seconds in largest[:8]],
        "seconds": {"stages": stage_total, "run": run_seconds,
                    "process": age, "outside_stages": run_seconds - stage_total,
                    "start_up_and_imports": None if age is None else age - run_seconds},
        "cpu_seconds": {"user": own.ru_utime + workers.ru_utime,
                        "system": own.ru_stime + workers.ru_stime},
        "peak_rss_mb": {"process": own.ru_maxrss / 1024, "largest_worker": workers.ru_maxrss
                        / 1024},
    }


def run(ws: Workspace, opts: Options, ctx: StageContext, force: bool = False
        ) -> dict[str, Any]:
    """Every stage of the table in order on the images of ``ctx.images`` (a folder, or a video
    whose frames are written to ``ws.frames_dir`` first), detect and match or track by
    ``opts.pipeline.tracker``; ``force`` redoes those that are up to date."""
    started = time.perf_counter()
    images = images_folder(ws, Path(ctx.images), opts)
    stages = pipeline_stages(opts.pipeline.tracker)
    image_files = [images / name for name in list_images(images)]
    # The mapper stages load one correspondence graph: it is read once for all of them.
    graphs = GraphCache()
    ran, skipped = [], []
    cpu: dict[str, float] = {}  # CPU seconds of each stage that ran (its reports time wall only)
    reports: dict[str, dict[str, Any]] = {}  # each stage's report, read once
    for stage in stages:
        inputs = stage_inputs(ws, stage, images, image_files, opts)
        if not force and is_up_to_date(ws, stage, inputs, opts):
            log.info("%s is up to date: skipped", stage.name)
            skipped.append(stage.report)
        else:
            log.info("running %s", stage.name)
            progress = ctx.progress if stage.shows_progress else None
            cpu_start = cpu_seconds()
            stage.run(ws, opts, StageContext(images=images, text=ctx.text, progress=progress,
                                             graphs=graphs, executor=ctx.executor))
            cpu[stage.report] = cpu_seconds() - cpu_start
            ran.append(stage.report)
            release_heap()
        reports[stage.report] = ws.read_report(stage.report) or {}
    timings = {name: sum(r.get("timings", {}).values()) for name, r in reports.items()}
    parts = {name: r.get("timings", {}) if name in ran else {} for name, r in reports.items()}
    final, registered = reports["bundle_adjust"], reports["register"]
    models = final.get("models", [])
    # The frames that bundle-adjust localized through their tracks (`sfm track`) are in a
    # model too.
    localized = final.get("localized") or {}
    unregistered = [n for n in registered.get("unregistered_images", []) if n not in localized]
    counts = {"images": registered.get("counts", {}).get("images", 0),
              "registered": registered.get("counts", {}).get("registered", 0) + len(localized),
              "unregistered": len(unregistered),
              "models": len(models),
              "points": models[0]["points"] if models else 0}
    if localized:
        counts["localized (between keyframes)"] = len(localized)
    if models and models[0].get("mean_reprojection_error") is not None:
        counts["mean reprojection error (px)"] = round(models[0]["mean_reprojection_error"], 3)
    report = {"timings": timings, "cpu_seconds": cpu, "counts": counts, "ran": ran,
              "skipped": skipped,
              "unregistered_images": unregistered,
              "options": opts.as_dict()}
    ws.write_report("run", report)
    ws.write_report("profile", profile(parts, ran, time.perf_counter() - started))
    if len(models) > 1:
        log.info("the images make %d separate models (no points in common, each in its own "
                 "coordinate frame): %s", len(models),
                 ", ".join(f"{ws.sparse_dir(k)} ({m['images']} images)"
                           for k, m in enumerate(models)))
    for stage in stages:
        message = stage.notice(ws, reports[stage.report])
        if message:
            log.warning("%s", message)
    return report
