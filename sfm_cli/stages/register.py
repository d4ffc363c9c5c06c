"""Stage `register`: the incremental loop, until no further image can be registered.

Reads ``stages/triangulated/`` with ``features.h5`` and ``matches.h5``; writes
``stages/registered/0/`` and, when a connected group of images could not join the first
model, further models ``1/``, ``2/``, ... seeded with the bootstrap and triangulate steps.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..io.colmap_model import write_model
from ..options import Options
from ..scene.correspondence_graph import CorrespondenceGraph
from ..scene.tracks import connected_components
from ..sfm.incremental_mapper import IncrementalMapper
from ..workspace import Workspace
from .bootstrap import initialize
from .common import DEFAULT_CONTEXT, StageContext, Timer
from .triangulate import load_mapper, triangulate_all

# An image that failed PnP is tried again once it sees this much more of the model.
RETRY_GROWTH = 1.2


def reconstruct(mapper: IncrementalMapper, on_register: Callable[[int], None] | None = None
                ) -> None:
    """Register images one at a time, best first: PnP, triangulation, local bundle
    adjustment, and global adjustment with re-triangulation as the model grows. When no
    image registers, a re-triangulation and global adjustment may make more points visible:
    the loop goes on until a round registers nothing and adds no point."""
    while True:
        registered = _register_until_stuck(mapper, on_register)
        added = mapper.retriangulate()
        mapper.adjust_global_bundle()
        if registered == 0 and added == 0:
            break


def _register_until_stuck(mapper: IncrementalMapper,
                          on_register: Callable[[int], None] | None) -> int:
    tr = mapper.graph.tracks
    failed_at = np.zeros(mapper.graph.num_images)
    registered = 0
    while True:
        sees = np.bincount(tr.elem_image[mapper.triangulated[tr.elem_track] & mapper.elem_valid],
                           minlength=mapper.graph.num_images)
        for image in mapper.find_next_images():
            if failed_at[image] and sees[image] < RETRY_GROWTH * failed_at[image]:
                continue
            if mapper.register_next_image(image):
                registered += 1
                mapper.triangulate_image(image)
                mapper.adjust_local_bundle(image)
                if mapper.needs_global_bundle():
                    mapper.adjust_global_bundle()
                    mapper.retriangulate()
                if on_register:
                    on_register(image)
                break
            failed_at[image] = max(sees[image], 1)
        else:
            return registered


def seed_further_model(graph: CorrespondenceGraph, opts: Options,
                       seed_images: np.ndarray) -> IncrementalMapper | None:
    """A new model whose initial pair is among ``seed_images`` (those no model holds yet);
    it may then grow into any image. None if no pair initialises."""
    mapper = IncrementalMapper(graph, opts.mapper, opts.bundle_adjust, seed_images)
    if initialize(mapper) is None:
        return None
    triangulate_all(mapper)
    mapper.allowed[:] = True
    return mapper


def reconstruct_all(first: IncrementalMapper, opts: Options,
                    on_register: Callable[[int], None] | None = None
                    ) -> list[IncrementalMapper]:
    """Grow the first model; then seed further models from the images left out, grow them,
    and merge each into an earlier model when they share enough points (the merged model
    then grows again). Returns the models, largest first."""
    reconstruct(first, on_register)
    models = [first]
    in_model = first.registered.copy()
    for _ in range(opts.mapper.max_models * 2):
        further = seed_further_model(first.graph, opts, ~in_model)
        if further is None:
            break
        reconstruct(further, on_register)
        in_model |= further.registered
        target = next((m for m in models if m.merge_model(further)), None)
        if target is not None:
            reconstruct(target, on_register)
            in_model |= target.registered
        elif further.num_registered >= opts.mapper.min_model_size:
            models.append(further)
            if len(models) >= opts.mapper.max_models:
                break
    return sorted(models, key=lambda m: -m.num_registered)


def run(ws: Workspace, opts: Options, ctx: StageContext = DEFAULT_CONTEXT) -> dict[str, Any]:
    timer = Timer()
    model = ctx.input or ws.triangulated_dir
    output_root = ctx.output or ws.registered_root
    on_register = None
    if ctx.progress is not None:
        task = ctx.progress.add_task("registering images", total=None)
        on_register = lambda _: ctx.progress.advance(task)  # noqa: E731
    with timer("load"):
        mapper, _ = load_mapper(ws, opts, model, "triangulate")
        graph = mapper.graph
    with timer("register"):
        mappers = reconstruct_all(mapper, opts, on_register)
    with timer("write"):
        if output_root.exists():
            shutil.rmtree(output_root)
        models = []
        for k, m in enumerate(mappers):
            rec = m.to_reconstruction()
            write_model(rec, output_root / str(k), text=ctx.text)
            models.append({"images": len(rec.images), "points": rec.num_points,
                           "observations": rec.num_observations,
                           "initial_pair": list(m.stats.initial_pair or ()),
                           "local_ba": m.stats.local_ba, "global_ba": len(m.stats.global_ba),
                           "merged_models": m.stats.merged_models,
                           "last_global_ba": (m.stats.global_ba or [None])[-1]})
    registered = np.zeros(graph.num_images, bool)
    for m in mappers:
        registered |= m.registered
    pnp_failures = {k: v for m in mappers for k, v in m.stats.pnp_failures.items()}
    report = {
        "timings": timer.seconds,
        "counts": {"images": graph.num_images, "registered": int(registered.sum()),
                   "unregistered": int((~registered).sum()), "models": len(mappers)},
        "models": models,
        "unregistered_images": [n for n, r in zip(graph.names, registered) if not r],
        "unregistered_reasons": unregistered_reasons(graph, registered, pnp_failures,
                                                     opts.mapper.min_model_size),
        "pnp_failures": pnp_failures,
        "confirmed_by_two_view": [n for m in mappers for n in m.stats.confirmed_registrations],
        "input": str(model), "output": str(output_root),
        "options": opts.as_dict(),
    }
    ws.write_report("register", report)
    return report


def unregistered_reasons(graph: CorrespondenceGraph, registered: np.ndarray,
                         pnp_failures: dict[str, int], min_model_size: int) -> dict[str, str]:
    """Why each image is in no model, for the report: a name -> a short explanation."""
    n = graph.num_images
    ij = np.array([p.images for p in graph.pairs], np.int64).reshape(-1, 2)
    group = connected_components(n, ij[:, 0], ij[:, 1])
    degree = np.bincount(ij.ravel(), minlength=n)
    reasons = {}
    for i in np.flatnonzero(~registered):
        name = graph.names[i]
        members = group == group[i]
        if degree[i] == 0:
            reasons[name] = "no verified pair with any other image"
        elif not registered[members].any():
            size = int(members.sum())
            reasons[name] = (f"its group of {size} images connected by verified pairs "
                             "shares none with the models"
                             + (f" and is smaller than min_model_size={min_model_size}"
                                if size < min_model_size else " and made no model"))
        elif name in pnp_failures:
            reasons[name] = f"PnP failed ({pnp_failures[name]} tries)"
        else:
            reasons[name] = "too few of its matches are triangulated points of a model"
    return reasons


def unregistered_message(report: dict[str, Any], report_path: Path) -> str | None:
    """One line for the user about the images in no model, or None if every image is in one."""
    names = report.get("unregistered_images") or []
    if not names:
        return None
    shown = ", ".join(names[:10]) + (f", ... ({len(names) - 10} more)" if len(names) > 10
                                     else "")
    return (f"{len(names)} of {report['counts']['images']} images were not registered (they "
            f"are in no model): {shown}; the list and the reasons are in {report_path}")


def notice(ws: Workspace, report: dict[str, Any]) -> str | None:
    """The warning after a run: which images are in no model, and where the reasons are."""
    return unregistered_message(report, ws.report_path("register"))
