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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import WORKSPACE_FORMAT_VERSION
from ..errors import SfmError
from ..io.files import newest_mtime
from ..io.images import list_images
from ..options import Options
from ..scene.correspondence_graph import GraphCache
from ..workspace import Workspace
from . import bootstrap, bundle_adjust, detect, match, register, triangulate
from .common import StageContext


@dataclass
class Step:
    name: str           # the report's name
    sections: list[str]  # the option sections it depends on
    inputs: list[Path]
    output: Path


def is_up_to_date(ws: Workspace, step: Step, opts: Options) -> bool:
    try:
        report = ws.read_report(step.name)
    except SfmError:  # a damaged report: the stage is redone and writes a new one
        return False
    if report is None or not step.output.exists():
        return False
    if report.get("format_version") != WORKSPACE_FORMAT_VERSION:
        return False  # written by another layout version: redo it
    wanted = {s: v for s, v in opts.as_dict().items() if s in step.sections}
    recorded = {s: v for s, v in report.get("options", {}).items() if s in step.sections}
    if wanted != recorded:
        return False
    newest_input = max((newest_mtime(p) for p in step.inputs), default=0.0)
    return newest_mtime(step.output) >= newest_input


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


def run(ws: Workspace, images: Path, opts: Options, force: bool = False,
        text: bool = False, progress: Any = None,
        log: logging.Logger | None = None) -> dict[str, Any]:
    log = log or logging.getLogger("sfm_cli")
    started = time.perf_counter()
    image_files = [images / name for name in list_images(images)]
    mapper = ["mapper", "bundle_adjust"]
    # The four mapper stages load one correspondence graph; it is read once for all of them.
    mapper_ctx = StageContext(text=text, graphs=GraphCache())
    steps = [
        (Step("detect", ["camera", "detect"], [images, *image_files], ws.features_path),
         lambda: detect.run(ws, opts, StageContext(images=images, progress=progress))),
        (Step("match", ["match"], [ws.features_path], ws.matches_path),
         lambda: match.run(ws, opts, StageContext(progress=progress))),
        (Step("bootstrap", mapper, [ws.features_path, ws.matches_path], ws.bootstrap_dir),
         lambda: bootstrap.run(ws, opts, mapper_ctx)),
        (Step("triangulate", mapper, [ws.bootstrap_dir], ws.triangulated_dir),
         lambda: triangulate.run(ws, opts, mapper_ctx)),
        (Step("register", mapper, [ws.triangulated_dir], ws.registered_root),
         lambda: register.run(ws, opts, mapper_ctx)),
        (Step("bundle_adjust", mapper, [ws.registered_root], ws.sparse_root),
         lambda: bundle_adjust.run(ws, opts, mapper_ctx)),
    ]
    ran, skipped = [], []
    timings: dict[str, float] = {}
    parts: dict[str, dict[str, float]] = {}
    for step, run_step in steps:
        if not force and is_up_to_date(ws, step, opts):
            log.info("%s is up to date: skipped", step.name)
            skipped.append(step.name)
        else:
            log.info("running %s", step.name)
            run_step()
            ran.append(step.name)
        report = ws.read_report(step.name) or {}
        timings[step.name] = sum(report.get("timings", {}).values())
        parts[step.name] = report.get("timings", {}) if step.name in ran else {}
    final = ws.read_report("bundle_adjust") or {}
    registered = ws.read_report("register") or {}
    models = final.get("models", [])
    unregistered = registered.get("unregistered_images", [])
    counts = {"images": registered.get("counts", {}).get("images", 0),
              "registered": registered.get("counts", {}).get("registered", 0),
              "unregistered": len(unregistered),
              "models": len(models),
              "points": models[0]["points"] if models else 0}
    if models and models[0].get("mean_reprojection_error") is not None:
        counts["mean reprojection error (px)"] = round(models[0]["mean_reprojection_error"], 3)
    report = {"timings": timings, "counts": counts, "ran": ran, "skipped": skipped,
              "unregistered_images": unregistered,
              "options": opts.as_dict()}
    ws.write_report("run", report)
    ws.write_report("profile", profile(parts, ran, time.perf_counter() - started))
    if len(models) > 1:
        log.info("the images make %d separate models (no points in common, each in its own "
                 "coordinate frame): %s", len(models),
                 ", ".join(f"{ws.sparse_dir(k)} ({m['images']} images)"
                           for k, m in enumerate(models)))
    message = register.unregistered_message(registered, ws.report_path("register"))
    if message:
        log.warning("%s", message)
    return report
