"""Stage `bundle-adjust`: final global bundle adjustment of every registered model.

The principal points of cameras with a prior (not a known K) are refined where the data
determine them (see ``IncrementalMapper.select_principal_points``); a robust adjustment, then
the observations with a large reprojection error and the points with a small
triangulation angle are dropped and the model adjusted again. Reads
``stages/registered/<k>/``; writes ``sparse/<k>/`` and ``points.ply`` (of model 0, the
largest, with colours sampled from the images at detection).
"""

from __future__ import annotations

import copy
import shutil
from typing import Any

from ..errors import SfmError
from ..geometry.camera_models import principal_point_indices
from ..io.colmap_model import read_model, write_model
from ..io.ply import write_ply
from ..options import Options
from ..scene.correspondence_graph import load_correspondence_graph
from ..scene.statistics import mean_reprojection_error
from ..sfm.incremental_mapper import IncrementalMapper
from ..workspace import Workspace
from .common import DEFAULT_CONTEXT, StageContext, Timer


def run(ws: Workspace, opts: Options, ctx: StageContext = DEFAULT_CONTEXT) -> dict[str, Any]:
    timer = Timer()
    model_root = ctx.input or ws.registered_root
    output_root = ctx.output or ws.sparse_root
    ply = ws.ply_path
    inputs = Workspace.numbered_models(ws.require(model_root, "register"))
    if not inputs:
        raise SfmError(f"{model_root}: holds no model folders 0/, 1/, ...: run `sfm register`")
    with timer("load"):
        graph = load_correspondence_graph(ws)
    # The final pass filters with the stage's own thresholds.
    mapper_opts = copy.copy(opts.mapper)
    mapper_opts.max_reproj_error = opts.bundle_adjust.filter_max_reproj_error
    mapper_opts.min_tri_angle = opts.bundle_adjust.filter_min_tri_angle
    models = []
    recs = []
    for path in inputs:
        mapper = IncrementalMapper(graph, mapper_opts, opts.bundle_adjust)
        with timer("load"):
            mapper.load_reconstruction(read_model(path))
        with timer("bundle_adjust"):
            # Chosen before the first pass filters at the final threshold: a principal point
            # still at the prior would lose the peripheral observations it spoils, and the one
            # refined on the rest would be pulled towards the prior.
            principal_points = None
            if opts.bundle_adjust.principal_point_max_std > 0:
                principal_points = mapper.select_principal_points(
                    opts.bundle_adjust.principal_point_max_std)
            first = mapper.adjust_global_bundle()
            mapper.retriangulate()
            second = mapper.adjust_global_bundle()
            for c, entry in (principal_points or {}).get("cameras", {}).items():
                if entry["refined"]:
                    entry["principal_point"] = [float(mapper.cameras[c].params[k]) for k in
                                                principal_point_indices(mapper.cameras[c].model)]
        rec = mapper.to_reconstruction()
        recs.append(rec)
        models.append({"input": str(path), "images": len(rec.images), "points": rec.num_points,
                       "observations": rec.num_observations,
                       "mean_track_length": rec.mean_track_length(),
                       "mean_reprojection_error": mean_reprojection_error(rec) if rec.num_points
                       else None,
                       "passes": [first, second], "principal_points": principal_points})
    with timer("write"):
        if output_root.exists():
            shutil.rmtree(output_root)
        for k, rec in enumerate(recs):
            write_model(rec, output_root / str(k), text=ctx.text)
        write_ply(ply, recs[0].xyz, recs[0].rgb)
    report = {"timings": timer.seconds, "counts": {"models": len(recs)}, "models": models,
              "output": str(output_root), "ply": str(ply), "options": opts.as_dict()}
    ws.write_report("bundle_adjust", report)
    return report
