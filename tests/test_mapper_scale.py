"""The mapper's per-image steps read only the elements of the images and tracks they are
about (so that a registration's cost does not grow with the model), and give what the full
scans gave. Checked on the synthetic street of scripts/bench_mapper.py: a correspondence
graph with known poses, keypoint noise and wrong matches."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_script

from sfm_cli.options import Options
from sfm_cli.sfm import incremental_pipeline
from sfm_cli.sfm.incremental_mapper import IncrementalMapper, concat_ranges


@pytest.fixture(scope="module")
def bench_mapper():
    return load_script("bench_mapper")


@pytest.fixture(scope="module")
def street(bench_mapper):
    return bench_mapper.street_graph(24, seed=3)


def test_concat_ranges_is_every_range_in_order():
    starts, stops = np.array([5, 0, 9, 3]), np.array([8, 0, 10, 5])
    expected = np.concatenate([np.arange(a, b) for a, b in zip(starts, stops)])
    assert np.array_equal(concat_ranges(starts, stops), expected)
    assert len(concat_ranges(np.array([2]), np.array([2]))) == 0


def test_elements_of_images_and_tracks_match_the_full_scans(street):
    graph = street[0]
    mapper = IncrementalMapper(graph, Options().mapper, Options().bundle_adjust)
    tr = graph.tracks
    for images in ([0], [7, 3], [23, 0, 12]):
        expected = np.concatenate([np.flatnonzero(tr.elem_image == i) for i in images])
        assert np.array_equal(mapper.elems_of_images(np.array(images)), expected)
    tracks = np.array([0, 5, 6, tr.num_tracks - 1])
    assert np.array_equal(mapper.elems_of_tracks(tracks),
                          np.flatnonzero(np.isin(tr.elem_track, tracks)))


def test_next_images_are_the_frontier_and_the_street_is_recovered(street, bench_mapper):
    graph, R_true, centers_true = street
    opts = Options()
    mapper = incremental_pipeline.initialize_model(graph, opts).mapper
    incremental_pipeline.triangulate_all(mapper)
    pairs = {frozenset(p.images) for p in graph.pairs}
    registered = set(np.flatnonzero(mapper.registered))
    offered = mapper.find_next_images()
    assert offered, "the initial pair's neighbours see its points"
    for image in offered:  # only images with a verified pair into the model
        assert any(frozenset((image, r)) in pairs for r in registered)
    sees = mapper.num_visible_points(offered)
    tr = graph.tracks
    full = np.bincount(tr.elem_image[mapper.triangulated[tr.elem_track] & mapper.elem_valid],
                       minlength=graph.num_images)
    assert np.array_equal(sees[offered], full[offered])

    models = incremental_pipeline.reconstruct_all(mapper, opts)
    model = models.mappers[0]
    assert model.num_registered == graph.num_images
    errors = bench_mapper.rotation_errors(model.R, R_true, model.centers(), centers_true)
    assert np.median(errors) < 0.2 and errors.max() < 1.0


def test_global_adjustments_while_registering_stop_at_the_looser_tolerance(street):
    """The mapper's global_ba_function_tolerance ends the adjustments of the registration
    loop sooner; a strict one (the final adjustment's) goes on to 1e-6."""
    import copy
    from dataclasses import replace

    graph = street[0]
    opts = Options()
    opts.mapper = replace(opts.mapper, global_ba_function_tolerance=1e-2)
    mapper = incremental_pipeline.initialize_model(graph, opts).mapper
    incremental_pipeline.triangulate_all(mapper)
    incremental_pipeline.reconstruct(mapper)
    mapper.t[mapper.registered] += np.random.default_rng(0).normal(
        0, 0.02, (mapper.num_registered, 3))
    loose, strict = copy.deepcopy(mapper), copy.deepcopy(mapper)
    assert loose.adjust_global_bundle()["iterations"] < \
        strict.adjust_global_bundle(strict=True)["iterations"]


def test_a_weak_pnp_pose_is_confirmed_by_the_matches_of_its_pairs(street):
    """A weak PnP is trusted when a verified pair with a registered image agrees with it: by
    the pair's own relative pose, or, where that pose is poor (a narrow field of view fixes
    a pair's rotation badly), by the pair's matches fitting the epipolar geometry."""
    import copy
    from dataclasses import replace

    from sfm_cli.geometry.rotation import angle_axis_to_rotmat

    graph, R_true, centers_true = street
    t_true = -(R_true @ centers_true[:, :, None])[:, :, 0]
    image = 5
    pitched = angle_axis_to_rotmat(np.radians([3.0, 0.0, 0.0])) @ R_true[image]

    def confirmed(graph, R: np.ndarray) -> bool:
        """With every other image registered at its true pose."""
        mapper = IncrementalMapper(graph, Options().mapper, Options().bundle_adjust)
        mapper.R[:], mapper.t[:] = R_true, t_true
        mapper.registered[:] = True
        mapper.registered[image] = False
        return mapper.confirmed_by_two_view(image, R, t_true[image])

    assert confirmed(graph, R_true[image])
    assert not confirmed(graph, pitched)
    # The pairs' own rotations 10 deg off: the true pose still explains their matches.
    off = angle_axis_to_rotmat(np.radians([0.0, 10.0, 0.0]))
    poor = copy.copy(graph)
    poor.pairs = [replace(p, R=off @ p.R) if image in p.images else p for p in graph.pairs]
    assert confirmed(poor, R_true[image])
    assert not confirmed(poor, pitched)
