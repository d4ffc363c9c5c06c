"""Stage `register`: the incremental loop (``sfm.incremental_pipeline.reconstruct_all``),
until no further image can be registered.

Reads ``stages/triangulated/`` with ``features.h5`` and ``matches.h5``; writes
``stages/registered/0/`` and, when a connected group of images could not join the first
model, further models ``1/``, ``2/``, ... seeded with the bootstrap and triangulate steps.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ..io.colmap_model import read_model, write_model
from ..io.features import FeatureFile
from ..io.files import atomic_path
from ..options import Options
from ..scene.correspondence_graph import load_correspondence_graph
from ..sfm.incremental_pipeline import load_model, reconstruct_all
from ..workspace import Workspace
from .common import DEFAULT_CONTEXT, StageContext, Timer, progress_task


def run(ws: Workspace, opts: Options, ctx: StageContext = DEFAULT_CONTEXT) -> dict[str, Any]:
    timer = Timer()
    model = ctx.input or ws.triangulated_dir
    output_root = ctx.output or ws.registered_root
    with timer("load"):
        rec_in = read_model(ws.require(model, "triangulate"))
        graph = load_correspondence_graph(ws, ctx.graphs, opts.mapper.max_rotation_error)
        mapper = load_model(graph, opts, rec_in)
    # Images registered of all, with the mean time per image so far: at scale the rate tells
    # whether a run will finish tonight.
    task = progress_task(ctx.progress, "registering images", graph.num_images)
    task.advance(mapper.num_registered)
    start, count = time.perf_counter(), [0]

    def on_register(_: int) -> None:
        count[0] += 1
        rate = (time.perf_counter() - start) / count[0]
        task.advance(description=f"registering images ({rate:.2f} s per image)")

    with timer("register"):
        result = reconstruct_all(mapper, opts, on_register)
    # The folder of models replaced in one rename: an interrupted write never leaves some of
    # the models beside the previous run's others.
    with timer("write"), atomic_path(output_root) as tmp:
        tmp.mkdir()
        models = []
        for k, m in enumerate(result.mappers):
            rec = m.to_reconstruction()
            write_model(rec, tmp / str(k), text=ctx.text)
            models.append({"images": len(rec.images), "points": rec.num_points,
                           "observations": rec.num_observations,
                           "initial_pair": list(m.stats.initial_pair or ()),
                           "local_ba": m.stats.local_ba, "global_ba": len(m.stats.global_ba),
                           "merged_models": m.stats.merged_models,
                           "last_global_ba": (m.stats.global_ba or [None])[-1]})
    registered = result.registered
    report = {
        "timings": timer.seconds,
        "counts": {"images": graph.num_images, "registered": int(registered.sum()),
                   "unregistered": int((~registered).sum()), "models": len(result.mappers)},
        "models": models,
        "unregistered_images": [n for n, r in zip(graph.names, registered) if not r],
        "unregistered_reasons": result.unregistered_reasons,
        "between_keyframes": between_keyframes(ws),
        "pnp_failures": result.pnp_failures,
        "confirmed_by_two_view": [n for m in result.mappers
                                  for n in m.stats.confirmed_registrations],
        "pnp_focal_scales": {k: v for m in result.mappers for k, v in m.stats.focal_scales.items()},
        "input": str(model), "output": str(output_root),
        "options": opts.as_dict(),
    }
    ws.write_report("register", report)
    return report


def unregistered_message(report: dict[str, Any], report_path: Path) -> str | None:
    """One line for the user about the images in no model, or None if every image is in one."""
    # The frames between keyframes have no pairs on purpose: bundle-adjust localizes them.
    between = set(report.get("between_keyframes") or ())
    names = [n for n in report.get("unregistered_images") or [] if n not in between]
    if not names:
        return None
    shown = ", ".join(names[:10]) + (f", ... ({len(names) - 10} more)" if len(names) > 10
                                     else "")
    return (f"{len(names)} of {report['counts']['images'] - len(between)} images were not "
            f"registered (they are in no model): {shown}; the list and the reasons are in "
            f"{report_path}")


def between_keyframes(ws: Workspace) -> list[str]:
    """The frames `sfm track` did not make keyframes (none for detect's features.h5)."""
    with FeatureFile(ws.features_path) as ff:
        return ff.between_keyframes()


def notice(ws: Workspace, report: dict[str, Any]) -> str | None:
    """The warning after a run: which images are in no model, and where the reasons are."""
    return unregistered_message(report, ws.report_path("register"))
