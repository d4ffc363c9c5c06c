"""Stage `triangulate`: triangulate every track seen by at least two posed images.

Reads a model with posed images (``stages/bootstrap/`` by default, or any COLMAP model via
``--model``, e.g. poses from odometry) with ``features.h5`` and ``matches.h5``; writes
``stages/triangulated/``. Poses are kept as they are.
"""

from __future__ import annotations

from typing import Any

from ..io.colmap_model import read_model, write_model
from ..options import Options
from ..scene.correspondence_graph import load_correspondence_graph
from ..sfm.incremental_pipeline import load_model, triangulate_all
from ..workspace import Workspace
from .common import DEFAULT_CONTEXT, StageContext, Timer


def run(ws: Workspace, opts: Options, ctx: StageContext = DEFAULT_CONTEXT) -> dict[str, Any]:
    timer = Timer()
    model = ctx.input or ws.bootstrap_dir
    output = ctx.output or ws.triangulated_dir
    with timer("load"):
        rec_in = read_model(ws.require(model, "bootstrap"))
        graph = load_correspondence_graph(ws, ctx.graphs, opts.mapper.max_rotation_error)
        mapper = load_model(graph, opts, rec_in)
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
