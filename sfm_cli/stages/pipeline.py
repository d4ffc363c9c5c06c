"""`sfm run`: every stage in order, skipping those that are up to date.

A stage is up to date when its output exists, is newer than each of its inputs, and its
report records the same options (of the sections it uses) as this run's. So, as with make,
touching ``matches.h5`` re-runs only the stages after it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..io.images import list_images
from ..options import as_dict
from ..workspace import Workspace
from . import bootstrap, bundle_adjust, detect, match, register, triangulate


@dataclass
class Step:
    name: str           # the report's name
    sections: list[str]  # the option sections it depends on
    inputs: list[Path]
    output: Path


def _mtime(path: Path) -> float:
    """Newest modification time of a file, or of a folder and everything in it."""
    if not path.exists():
        return float("inf")
    if path.is_dir():
        return max([path.stat().st_mtime] + [p.stat().st_mtime for p in path.rglob("*")])
    return path.stat().st_mtime


def is_up_to_date(ws: Workspace, step: Step, opts: dict[str, Any]) -> bool:
    report = ws.read_report(step.name)
    if report is None or not step.output.exists():
        return False
    wanted = {s: v for s, v in as_dict(opts).items() if s in step.sections}
    recorded = {s: v for s, v in report.get("options", {}).items() if s in step.sections}
    if wanted != recorded:
        return False
    newest_input = max((_mtime(p) for p in step.inputs), default=0.0)
    return _mtime(step.output) >= newest_input


def run(ws: Workspace, images: Path, opts: dict[str, Any], force: bool = False,
        text: bool = False, progress: Any = None,
        log: logging.Logger | None = None) -> dict[str, Any]:
    log = log or logging.getLogger("sfm_cli")
    image_files = [images / name for name in list_images(images)]
    mapper = ["mapper", "bundle_adjust"]
    steps = [
        (Step("detect", ["camera", "detect"], [images, *image_files], ws.features_path),
         lambda: detect.run(ws, images, opts, progress=progress)),
        (Step("match", ["match"], [ws.features_path], ws.matches_path),
         lambda: match.run(ws, None, opts, progress=progress)),
        (Step("bootstrap", mapper, [ws.features_path, ws.matches_path], ws.bootstrap_dir),
         lambda: bootstrap.run(ws, opts, text=text)),
        (Step("triangulate", mapper, [ws.bootstrap_dir], ws.triangulated_dir),
         lambda: triangulate.run(ws, opts, text=text)),
        (Step("register", mapper, [ws.triangulated_dir], ws.registered_root),
         lambda: register.run(ws, opts, text=text)),
        (Step("bundle_adjust", mapper, [ws.registered_root], ws.sparse_root),
         lambda: bundle_adjust.run(ws, opts, text=text)),
    ]
    ran, skipped = [], []
    timings: dict[str, float] = {}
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
    final = ws.read_report("bundle_adjust") or {}
    registered = ws.read_report("register") or {}
    models = final.get("models", [])
    counts = {"images": registered.get("counts", {}).get("images", 0),
              "registered": registered.get("counts", {}).get("registered", 0),
              "models": len(models),
              "points": models[0]["points"] if models else 0}
    if models and models[0].get("mean_reprojection_error") is not None:
        counts["mean reprojection error (px)"] = round(models[0]["mean_reprojection_error"], 3)
    report = {"timings": timings, "counts": counts, "ran": ran, "skipped": skipped,
              "unregistered_images": registered.get("unregistered_images", []),
              "options": as_dict(opts)}
    ws.write_report("run", report)
    return report
