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

from ..io.colmap_model import read_model, write_model
from ..options import as_dict
from ..scene.correspondence_graph import CorrespondenceGraph, load_correspondence_graph
from ..sfm.incremental_mapper import IncrementalMapper
from ..workspace import Timer, Workspace
from .bootstrap import initialize
from .triangulate import triangulate_all

# An image that failed PnP is tried again once it sees this much more of the model.
RETRY_GROWTH = 1.2


def reconstruct(mapper: IncrementalMapper, on_register: Callable[[int], None] | None = None
                ) -> None:
    """Register images one at a time, best first: PnP, triangulation, local bundle
    adjustment, and global adjustment with re-triangulation as the model grows."""
    tr = mapper.graph.tracks
    failed_at = np.zeros(mapper.graph.num_images)
    while True:
        sees = np.bincount(tr.elem_image[mapper.triangulated[tr.elem_track] & mapper.elem_valid],
                           minlength=mapper.graph.num_images)
        for image in mapper.find_next_images():
            if failed_at[image] and sees[image] < RETRY_GROWTH * failed_at[image]:
                continue
            if mapper.register_next_image(image):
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
            break
    mapper.retriangulate()
    mapper.adjust_global_bundle()


def seed_further_model(graph: CorrespondenceGraph, opts: dict[str, Any],
                       allowed: np.ndarray) -> IncrementalMapper | None:
    """A new model from the images no model holds yet, or None if no pair initialises."""
    mapper = IncrementalMapper(graph, opts["mapper"], opts["bundle_adjust"], allowed)
    if initialize(mapper) is None:
        return None
    triangulate_all(mapper)
    return mapper


def run(ws: Workspace, opts: dict[str, Any], model: Path | None = None,
        output: Path | None = None, text: bool = False,
        on_register: Callable[[int], None] | None = None) -> dict[str, Any]:
    timer = Timer()
    model = model or ws.triangulated_dir
    output_root = output or ws.registered_root
    with timer("load"):
        ws.require(model, "triangulate")
        graph = load_correspondence_graph(ws, opts["match"].min_inliers)
        mapper = IncrementalMapper(graph, opts["mapper"], opts["bundle_adjust"])
        mapper.load_reconstruction(read_model(model))
    mappers = []
    with timer("register"):
        reconstruct(mapper, on_register)
        mappers.append(mapper)
        in_model = mapper.registered.copy()
        while len(mappers) < opts["mapper"].max_models:
            further = seed_further_model(graph, opts, ~in_model)
            if further is None:
                break
            reconstruct(further, on_register)
            in_model |= further.registered
            if further.num_registered >= opts["mapper"].min_model_size:
                mappers.append(further)
    mappers.sort(key=lambda m: -m.num_registered)  # model 0 is the largest
    with timer("write"):
        if output_root.exists():
            shutil.rmtree(output_root)
        models = []
        for k, m in enumerate(mappers):
            rec = m.to_reconstruction()
            write_model(rec, output_root / str(k), text=text)
            models.append({"images": len(rec.images), "points": rec.num_points,
                           "observations": rec.num_observations,
                           "initial_pair": list(m.stats.initial_pair or ()),
                           "local_ba": m.stats.local_ba, "global_ba": len(m.stats.global_ba),
                           "last_global_ba": (m.stats.global_ba or [None])[-1]})
    registered = np.zeros(graph.num_images, bool)
    for m in mappers:
        registered |= m.registered
    report = {
        "timings": timer.seconds,
        "counts": {"images": graph.num_images, "registered": int(registered.sum()),
                   "models": len(mappers)},
        "models": models,
        "unregistered_images": [n for n, r in zip(graph.names, registered) if not r],
        "pnp_failures": {k: v for m in mappers for k, v in m.stats.pnp_failures.items()},
        "confirmed_by_two_view": [n for m in mappers for n in m.stats.confirmed_registrations],
        "input": str(model), "output": str(output_root),
        "options": as_dict(opts),
    }
    ws.write_report("register", report)
    return report
