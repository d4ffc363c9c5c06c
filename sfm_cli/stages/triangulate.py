"""Stage `triangulate`: triangulate every track seen by at least two posed images.

Reads a model with posed images (``stages/bootstrap/`` by default, or any COLMAP model via
``--model``, e.g. poses from odometry) with ``features.h5`` and ``matches.h5``; writes
``stages/triangulated/``. Poses are kept as they are.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..io.colmap_model import read_model, write_model
from ..options import Options
from ..scene.correspondence_graph import load_correspondence_graph
from ..scene.reconstruction import Reconstruction
from ..sfm.incremental_mapper import IncrementalMapper
from ..workspace import Workspace
from .common import DEFAULT_CONTEXT, StageContext, Timer


def load_mapper(ws: Workspace, opts: Options, model: Path, producer: str
                ) -> tuple[IncrementalMapper, Reconstruction]:
    """A mapper over the workspace's correspondence graph, holding the model at ``model``."""
    ws.require(model, producer)
    rec = read_model(model)
    mapper = IncrementalMapper(load_correspondence_graph(ws), opts.mapper,
                               opts.bundle_adjust)
    mapper.load_reconstruction(rec)
    return mapper, rec


def triangulate_all(mapper: IncrementalMapper) -> int:
    """Triangulate what the registered images allow, then drop outlying observations."""
    added = mapper.retriangulate()
    tracks = mapper.triangulated.nonzero()[0]
    mapper.filter_observations(tracks)
    return added


def run(ws: Workspace, opts: Options, ctx: StageContext = DEFAULT_CONTEXT) -> dict[str, Any]:
    timer = Timer()
    model = ctx.input or ws.bootstrap_dir
    output = ctx.output or ws.triangulated_dir
    with timer("load"):
        mapper, rec_in = load_mapper(ws, opts, model, "bootstrap")
    with timer("triangulate"):
        added = triangulate_all(mapper)
    rec = mapper.to_reconstruction()
    with timer("write"):
        write_model(rec, output, text=ctx.text)
    report = {
        "timings": timer.seconds,
        "counts": {"images": len(rec.images), "points_in": rec_in.num_points,
                   "points_added": added, "points": rec.num_points,
                   "observations": rec.num_observations},
        "input": str(model), "output": str(output),
        "options": opts.as_dict(),
    }
    ws.write_report("triangulate", report)
    return report
