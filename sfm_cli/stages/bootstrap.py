"""Stage `bootstrap`: choose the initial pair and reconstruct it (two views, their points).

Reads ``features.h5`` and ``matches.h5``; writes ``stages/bootstrap/`` (a COLMAP model).
"""

from __future__ import annotations

from typing import Any

from ..errors import SfmError
from ..io.colmap_model import write_model
from ..options import Options
from ..scene.correspondence_graph import load_correspondence_graph
from ..sfm.incremental_pipeline import initialize_model
from ..workspace import Workspace
from .common import DEFAULT_CONTEXT, StageContext, Timer


def run(ws: Workspace, opts: Options, ctx: StageContext = DEFAULT_CONTEXT) -> dict[str, Any]:
    timer = Timer()
    output = ctx.output or ws.bootstrap_dir
    with timer("load"):
        graph = load_correspondence_graph(ws, ctx.graphs, opts.mapper.max_rotation_error)
    with timer("initialize"):
        initial = initialize_model(graph, opts)
    if initial.pair is None:
        tried = "; ".join(f">= {a['init_min_inliers']} inliers and >= "
                          f"{a['init_min_tri_angle']:g} deg: {a['candidate_pairs']} candidates"
                          for a in initial.attempts)
        raise SfmError(
            f"{ws.matches_path}: no image pair is a good initial pair (it needs many inliers "
            "and a median triangulation angle, which a pure rotation does not have; tried "
            f"{tried}); {graph.view_graph.verified} verified pairs, {len(graph.pairs)} "
            "consistent with the view graph's loops. The images may have no baseline or too "
            "little overlap; try lowering mapper.init_min_inliers or init_min_tri_angle")
    rec = initial.mapper.to_reconstruction()
    with timer("write"):
        write_model(rec, output, text=ctx.text)
    report = {
        "timings": timer.seconds,
        "counts": {"images": graph.num_images, "verified_pairs": graph.view_graph.verified,
                   "consistent_pairs": len(graph.pairs),
                   "tracks": graph.tracks.num_tracks, "points": rec.num_points,
                   "candidate_pairs": initial.candidate_pairs},
        "initial_pair": list(initial.mapper.stats.initial_pair or ()),
        "initialization": initial.attempts,
        "view_graph": graph.view_graph.as_dict(),
        "bundle_adjustment": initial.mapper.stats.global_ba,
        "output": str(output),
        "options": opts.as_dict(),
    }
    ws.write_report("bootstrap", report)
    return report
