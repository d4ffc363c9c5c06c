"""The incremental loop: the order in which the mapper's steps run, from the initial pair to
the final adjustment (COLMAP's incremental pipeline controller). Each stage of the mapper
calls one part of it.

    first = initialize_model(graph, opts).mapper        # sfm bootstrap
    triangulate_all(first)                              # sfm triangulate
    models = reconstruct_all(first, opts).mappers       # sfm register, largest first
    final = load_model(graph, opts, models[0].to_reconstruction(),
                       final_point_filter(opts.bundle_adjust))
    adjust_final(final, opts.bundle_adjust.principal_point_max_std)  # sfm bundle-adjust

Between the stages a model goes through its COLMAP files, read back with ``load_model``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..options import BundleAdjustOptions, MapperOptions, Options
from ..scene.correspondence_graph import CorrespondenceGraph
from ..scene.reconstruction import Reconstruction
from ..scene.tracks import connected_components
from .incremental_mapper import IncrementalMapper, PointFilter

MAX_INITIAL_PAIR_TRIALS = 20  # candidate pairs tried, best first, before giving up

# When no pair passes the initial pair's thresholds, COLMAP relaxes them in turn: the inliers
# halved, then the triangulation angle halved, twice over (kNumInitRelaxations = 2). A weakly
# textured set (few features, so few inliers per pair) then still starts.
INIT_RELAXATIONS = 2

# The relaxation stops here: fewer inliers would not give a two-view model the points that
# PnP needs to register a third image (abs_pose_min_inliers' default).
MIN_INITIAL_INLIERS = 30

# An image that failed PnP is tried again once it sees this much more of the model.
RETRY_GROWTH = 1.2

# When no image registers, re-triangulation and global adjustment are repeated at most this
# many times, and only while they add at least this fraction of the model's points (COLMAP's
# ba_global_max_refinements and ba_global_max_refinement_change). Without the bound, tracks
# that adjustment filters out and re-triangulation brings back kept a 51-frame drive
# (kitti-vo-seq1) in full global adjustments of 7-15 s each, round after round.
MAX_GLOBAL_REFINEMENTS = 5
MIN_REFINEMENT_CHANGE = 0.0005


@dataclass(frozen=True)
class InitialModel:
    """A new model and how it started."""

    mapper: IncrementalMapper
    candidate_pairs: int               # initial pairs the graph offers
    pair: tuple[int, int] | None       # the one registered; None if every candidate failed
    attempts: list[dict[str, Any]]     # per set of thresholds tried: the thresholds, the
                                       # candidates and the pair registered (or None)


@dataclass(frozen=True)
class Models:
    """The models grown from one graph, and what they leave out."""

    mappers: list[IncrementalMapper]      # largest first
    registered: np.ndarray                # (I,) bool: the image is in a model
    pnp_failures: dict[str, int]          # image name -> failed PnP tries, over the models
    unregistered_reasons: dict[str, str]  # image name -> why it is in no model


@dataclass(frozen=True)
class FinalAdjustment:
    """What the final adjustment of one model did, for the report."""

    passes: list[dict[str, Any] | None]       # the summaries of the two global adjustments
    principal_points: dict[str, Any] | None   # select_principal_points' choice, None if off


def initialize(mapper: IncrementalMapper) -> tuple[int, int] | None:
    """Register the best initial pair that survives its checks; None if none does."""
    for i, j in mapper.find_initial_pairs()[:MAX_INITIAL_PAIR_TRIALS]:
        if mapper.register_initial_pair(i, j):
            return i, j
    return None


def relaxed_thresholds(options: MapperOptions) -> list[MapperOptions]:
    """The mapper options to start a model with, in order: as given, then relaxed."""
    steps = [options]
    for _ in range(INIT_RELAXATIONS):
        last = steps[-1]
        floor = min(MIN_INITIAL_INLIERS, last.init_min_inliers)
        steps.append(replace(last, init_min_inliers=max(last.init_min_inliers // 2, floor)))
        steps.append(replace(steps[-1], init_min_tri_angle=last.init_min_tri_angle / 2))
    return steps


def initialize_model(graph: CorrespondenceGraph, opts: Options) -> InitialModel:
    """A new model of the graph, started from its best initial pair; when no pair passes
    the thresholds, they are relaxed step by step (``relaxed_thresholds``)."""
    attempts = []
    for options in relaxed_thresholds(opts.mapper):
        mapper = IncrementalMapper(graph, options, opts.bundle_adjust)
        candidates = len(mapper.find_initial_pairs())
        pair = initialize(mapper) if candidates else None
        attempts.append({"init_min_inliers": options.init_min_inliers,
                         "init_min_tri_angle": options.init_min_tri_angle,
                         "candidate_pairs": candidates,
                         "pair": [graph.names[k] for k in pair] if pair else None})
        if pair is not None:
            break
    return InitialModel(mapper, candidates, pair, attempts)


def load_model(graph: CorrespondenceGraph, opts: Options, rec: Reconstruction,
               point_filter: PointFilter | None = None) -> IncrementalMapper:
    """A mapper over the graph holding the model ``rec`` (its filter the mapper options')."""
    mapper = IncrementalMapper(graph, opts.mapper, opts.bundle_adjust,
                               point_filter=point_filter)
    mapper.load_reconstruction(rec)
    return mapper


def triangulate_all(mapper: IncrementalMapper) -> int:
    """Triangulate what the registered images allow, then drop outlying observations."""
    added = mapper.retriangulate()
    mapper.filter_points()
    return added


def reconstruct(mapper: IncrementalMapper, on_register: Callable[[int], None] | None = None
                ) -> None:
    """Register images one at a time, best first: PnP, triangulation, local bundle
    adjustment, and global adjustment with re-triangulation as the model grows. When no
    image registers, a re-triangulation and global adjustment may make more points visible:
    the loop goes on until a round registers nothing and adds (almost) no point."""
    refinements = 0  # rounds in a row that registered nothing
    while True:
        registered = _register_until_stuck(mapper, on_register)
        added = mapper.retriangulate()
        mapper.adjust_global_bundle()
        refinements = 0 if registered else refinements + 1
        if refinements and (added <= MIN_REFINEMENT_CHANGE * mapper.num_triangulated
                            or refinements >= MAX_GLOBAL_REFINEMENTS):
            break


def _register_until_stuck(mapper: IncrementalMapper,
                          on_register: Callable[[int], None] | None) -> int:
    """Register next images until none of them registers; the number registered."""
    failed_at = np.zeros(mapper.graph.num_images)
    registered = 0
    while True:
        candidates = mapper.find_next_images()
        sees = mapper.num_visible_points(candidates)
        for image in candidates:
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
                    on_register: Callable[[int], None] | None = None) -> Models:
    """Grow the first model; then seed further models from the images left out, grow them,
    and merge each into an earlier model when they share enough points (the merged model
    then grows again)."""
    mappers = _grow_and_merge(first, opts, on_register)
    registered = np.zeros(first.graph.num_images, bool)
    for m in mappers:
        registered |= m.registered
    pnp_failures = {k: v for m in mappers for k, v in m.stats.pnp_failures.items()}
    return Models(mappers, registered, pnp_failures,
                  unregistered_reasons(first.graph, registered, pnp_failures,
                                       opts.mapper.min_model_size))


def _grow_and_merge(first: IncrementalMapper, opts: Options,
                    on_register: Callable[[int], None] | None) -> list[IncrementalMapper]:
    """The models of reconstruct_all, largest first."""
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


def final_point_filter(ba_options: BundleAdjustOptions) -> PointFilter:
    """The final adjustment's own thresholds, stricter than the incremental steps'."""
    return PointFilter(ba_options.filter_max_reproj_error, ba_options.filter_min_tri_angle)


def adjust_final(mapper: IncrementalMapper, principal_point_max_std: float) -> FinalAdjustment:
    """The final adjustment of a model (loaded with ``final_point_filter``): principal points
    chosen, a global adjustment that filters, re-triangulation and a second adjustment."""
    # Chosen before the first pass filters at the final threshold: a principal point still at
    # the prior would lose the peripheral observations it spoils, and the one refined on the
    # rest would be pulled towards the prior.
    principal_points = None
    if principal_point_max_std > 0:
        principal_points = mapper.select_principal_points(principal_point_max_std)
    first = mapper.adjust_global_bundle(strict=True)
    mapper.retriangulate()
    second = mapper.adjust_global_bundle(strict=True)
    for camera, entry in (principal_points or {}).get("cameras", {}).items():
        if entry["refined"]:
            entry["principal_point"] = mapper.principal_point(camera)
    return FinalAdjustment([first, second], principal_points)
