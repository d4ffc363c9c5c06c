"""Stage `bundle-adjust`: final global bundle adjustment of every registered model.

The principal points of cameras with a prior (not a known K) are refined where the data
determine them (see ``IncrementalMapper.select_principal_points``); a robust adjustment, then
the observations with a large reprojection error and the points with a small
triangulation angle are dropped and the model adjusted again. Then the frames of `sfm
track` that are in no model (those between keyframes) are localized through their tracks
(``sfm.localization.localize_by_tracks``: PnP and a pose-only refinement, the points fixed),
each in the first model, largest first, that localizes it. Reads
``stages/registered/<k>/``; writes ``sparse/<k>/`` and ``points.ply`` (of model 0, the
largest, with colours sampled from the images at detection).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import SfmError
from ..io.colmap_model import read_model, write_model
from ..io.features import FeatureFile
from ..io.files import atomic_path
from ..io.ply import write_ply
from ..options import Options
from ..scene.correspondence_graph import load_correspondence_graph
from ..scene.statistics import mean_reprojection_error
from ..sfm.incremental_pipeline import adjust_final, final_point_filter, load_model
from ..sfm.localization import localize_by_tracks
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
        graph = load_correspondence_graph(ws, ctx.graphs, opts.mapper.max_rotation_error)
        track_ids = tracked_keypoints(ws)
    point_filter = final_point_filter(opts.bundle_adjust)
    localized: dict[str, int] = {}
    not_localized: dict[str, str] = {}
    models = []
    recs = []
    for path in inputs:
        with timer("load"):
            mapper = load_model(graph, opts, read_model(path), point_filter)
        with timer("bundle_adjust"):
            final = adjust_final(mapper, opts.bundle_adjust.principal_point_max_std)
        rec = mapper.to_reconstruction()
        if track_ids:
            with timer("localize"):
                before = set(im.name for im in rec.images.values())
                failed = localize_by_tracks(rec, graph, {
                    n: ids for n, ids in track_ids.items() if n not in localized},
                    opts.mapper, opts.bundle_adjust.filter_max_reproj_error)
                for name in {im.name for im in rec.images.values()} - before:
                    localized[name] = len(recs)
                    not_localized.pop(name, None)
                for name, why in failed.items():
                    not_localized.setdefault(name, why)
        recs.append(rec)
        models.append({"input": str(path), "images": len(rec.images), "points": rec.num_points,
                       "observations": rec.num_observations,
                       "mean_track_length": rec.mean_track_length(),
                       "mean_reprojection_error": mean_reprojection_error(rec) if rec.num_points
                       else None,
                       "passes": final.passes, "principal_points": final.principal_points})
    with timer("write"):
        # points.ply first, then the folder of models in one rename: an interrupted write
        # leaves the previous models whole (and older than their inputs: redone), never some
        # of the new ones beside the previous run's others.
        write_ply(ply, recs[0].xyz, recs[0].rgb)
        with atomic_path(output_root) as tmp:
            tmp.mkdir()
            for k, rec in enumerate(recs):
                write_model(rec, tmp / str(k), text=ctx.text)
    report = {"timings": timer.seconds,
              "counts": {"models": len(recs), "localized": len(localized),
                         "not_localized": len(not_localized)},
              "models": models, "localized": dict(sorted(localized.items())),
              "not_localized": dict(sorted(not_localized.items())),
              "output": str(output_root), "ply": str(ply), "options": opts.as_dict()}
    ws.write_report("bundle_adjust", report)
    return report


def tracked_keypoints(ws: Workspace) -> dict[str, np.ndarray]:
    """The track id of each keypoint of each image, when `sfm track` made features.h5 (else
    empty: detect's keypoints have no tracks)."""
    with FeatureFile(ws.features_path) as ff:
        if ff.detect_options.get("tracker") != "klt":
            return {}
        return {n: ids for n in ff.names()
                if (ids := ff.image(n, descriptors=False).track_ids) is not None}


def notice(ws: Workspace, report: dict[str, Any]) -> str | None:
    """The warning after a run: tracked frames that no model could localize."""
    missing = report.get("not_localized") or {}
    if not missing:
        return None
    shown = ", ".join(f"{n} ({why})" for n, why in list(missing.items())[:5])
    return (f"{len(missing)} tracked frames could not be localized: {shown}"
            + (" ..." if len(missing) > 5 else ""))
