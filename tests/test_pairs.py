"""Pair selection: retrieval recall on a synthetic loop of views whose overlaps are known,
loop closure, quadratic overlap, auto, WS/pairs.txt and the reuse of WS/retrieval.h5."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_script, sfm

from sfm_cli.errors import SfmError
from sfm_cli.features.pairs import (
    loop_closure_pairs,
    pair_mode,
    select_pairs,
    sequential_pairs,
    transitive_pairs,
)
from sfm_cli.features.retrieval import GlobalIndex, build_index
from sfm_cli.io.features import FeatureFile
from sfm_cli.io.matches import read_matches
from sfm_cli.options import MatchOptions, Options
from sfm_cli.stages import match
from sfm_cli.workspace import Workspace

VIEWS = 80


def _ring_module():
    return load_script("make_plane_views")


def _options(**match_options) -> Options:
    opts = Options()
    for name, value in match_options.items():
        setattr(opts.match, name, value)
    return opts


@pytest.fixture(scope="module")
def ring(tmp_path_factory):
    """80 views along a closed loop over a textured plane, detected; the true pairs are those
    that matching verifies with >= 100 inliers among the pairs whose footprints overlap (a
    pair without overlap shares no texture: an exhaustive run of this set, docs/DECISIONS.md,
    verified no inlier on any of them)."""
    root = tmp_path_factory.mktemp("ring")
    module = _ring_module()
    views = module.render_views(root / "data", VIEWS)
    ws = Workspace(root / "ws")
    # detect and the matching of the overlapping pairs run as `sfm`, whose BLAS is single
    # threaded (cli.py): in this process a threaded BLAS would stall on a busy machine
    sfm("detect", root / "data" / "images", "-w", ws.root, "--min-num-features", 256, "-q",
        code=0)
    overlapping = [(a.name, b.name) for i, a in enumerate(views) for b in views[i + 1:]
                   if module.overlap_fraction(a.footprint, b.footprint) > 0]
    pairs_file = root / "overlapping.txt"
    pairs_file.write_text("".join(f"{a} {b}\n" for a, b in overlapping))
    sfm("match", "-w", ws.root, "--pairs", pairs_file, "-q", code=0)
    true = {pair for pair, pm in read_matches(ws.matches_path).items()
            if pm.verified and pm.num_inliers >= 100}
    return {"ws": ws, "names": [v.name for v in views], "true": true}


def test_retrieval_finds_the_overlapping_pairs_with_a_few_of_all(ring):
    ws, true = ring["ws"], ring["true"]
    assert len(true) > 2 * VIEWS  # each view overlaps a few others well
    report = match.run(ws, _options(pairs="retrieval", num_neighbors=6, transitive_rounds=0))
    assert report["pairs"]["mode"] == "retrieval" and report["pairs"]["index"] == "built"
    proposed = {tuple(line.split()) for line in ws.pairs_path.read_text().splitlines()}
    assert len(proposed) == report["counts"]["pairs"]
    recall = len(proposed & true) / len(true)
    assert recall >= 0.95, (recall, sorted(true - proposed))
    assert len(proposed) <= 0.10 * VIEWS * (VIEWS - 1) / 2
    # a rerun reuses the stored global descriptors and proposes the same pairs; the pairs file
    # it wrote, given back as --pairs, reproduces them (every pair then re-used)
    saved = ws.pairs_path.read_text()
    again = match.run(ws, _options(pairs="retrieval", num_neighbors=6, transitive_rounds=0))
    assert again["pairs"]["index"] == "reused" and ws.pairs_path.read_text() == saved
    copy = ws.root.parent / "pairs-copy.txt"
    copy.write_text(saved)
    from_file = match.run(ws, _options(pairs=str(copy)))
    assert from_file["pairs"]["mode"] == "file" and ws.pairs_path.read_text() == saved
    assert from_file["counts"]["pairs_reused"] == from_file["counts"]["pairs"]


def test_transitive_rounds_find_the_pairs_that_retrieval_missed(ring, tmp_path):
    ws, true = Workspace(tmp_path / "ws"), ring["true"]
    ws.root.mkdir()
    (ws.root / "features.h5").symlink_to(ring["ws"].features_path)
    few = match.run(ws, _options(pairs="retrieval", num_neighbors=3, transitive_rounds=0))
    first = set(read_matches(ws.matches_path))
    assert len(first & true) / len(true) < 0.8  # three neighbours miss many true pairs
    report = match.run(ws, _options(pairs="retrieval", num_neighbors=3, transitive_rounds=2,
                                    transitive_per_image=3))
    pairs = [tuple(line.split()) for line in ws.pairs_path.read_text().splitlines()]
    assert set(pairs) == set(read_matches(ws.matches_path)) and len(pairs) == len(set(pairs))
    assert report["pairs"]["per_round"][0] == few["counts"]["pairs"]
    assert len(report["pairs"]["per_round"]) == 3 and sum(report["pairs"]["per_round"]) == \
        len(pairs) <= len(first) + 2 * 3 * VIEWS
    assert report["counts"]["pairs_reused"] == len(first)
    recall = len(set(pairs) & true) / len(true)
    assert recall >= 0.95, (recall, sorted(true - set(pairs)))
    # the rounds depend only on the verified pairs before them: a rerun re-uses every pair
    again = match.run(ws, _options(pairs="retrieval", num_neighbors=3, transitive_rounds=2,
                                   transitive_per_image=3))
    assert again["counts"]["pairs_computed"] == 0
    assert [tuple(line.split()) for line in ws.pairs_path.read_text().splitlines()] == pairs


def test_transitive_pairs_rank_the_partners_in_common():
    # 0-1, 0-2, 1-3, 2-3 verified: 0 and 3 share 1 and 2, so do 1 and 2; 4 shares only 3
    verified = [(0, 1), (0, 2), (1, 3), (2, 3), (3, 4)]
    assert transitive_pairs(5, verified, verified, per_image=5) == [(0, 3), (1, 2), (1, 4),
                                                                    (2, 4)]
    assert transitive_pairs(5, verified, verified, per_image=1) == [(0, 3), (1, 2), (1, 4)]
    assert transitive_pairs(5, verified, verified + [(1, 2)], per_image=1) == [(0, 3), (1, 4),
                                                                              (2, 4)]
    # two hubs, each with the same six spokes: a spoke keeps its per_image best, the hubs
    # (six partners in common) each other
    spokes = [(0, k) for k in range(1, 7)] + [(7, k) for k in range(1, 7)]
    chosen = transitive_pairs(8, spokes, spokes, per_image=2)
    assert (0, 7) in chosen and all(a >= 1 and b <= 6 for a, b in set(chosen) - {(0, 7)})
    assert len(chosen) <= 2 * 8
    assert transitive_pairs(3, [], [], per_image=5) == []


def test_query_expansion_only_without_transitive_rounds():
    # q at 0 deg; a, b, c on one side of it (-10, -11, -12), d on the other (+10.5) with e, f,
    # g beyond it (19-20): q's plain ranking is a, d, b; expanded by its three best (a, b, c),
    # q's query turns away from d, and d's (by e, f, g) away from q
    angles = np.radians([0.0, -10.0, -11.0, -12.0, 10.5, 19.0, 19.5, 20.0, 90.0])
    vectors = np.column_stack([np.cos(angles), np.sin(angles)]).astype(np.float32)
    names = ["0q", "1a", "2b", "3c", "4d", "5e", "6f", "7g", "8far"]  # sorted, as features.h5
    index = GlobalIndex(names, np.zeros((1, 2), np.float32), vectors)
    assert index.neighbors(3, queries=[0], expand=False)[0].tolist() == [1, 4, 2]
    assert index.neighbors(3, queries=[0])[0].tolist() == [1, 2, 3]
    with_rounds = select_pairs(names, MatchOptions(pairs="retrieval", num_neighbors=3),
                               index=lambda: index)
    without = select_pairs(names, MatchOptions(pairs="retrieval", num_neighbors=3,
                                               transitive_rounds=0), index=lambda: index)
    assert ("0q", "4d") in with_rounds and ("0q", "4d") not in without


def test_a_damaged_retrieval_file_is_made_again(ring, tmp_path):
    ws = Workspace(tmp_path / "ws")
    ws.root.mkdir()
    (ws.root / "features.h5").symlink_to(ring["ws"].features_path)
    ws.retrieval_path.write_bytes(b"not hdf5")
    features = match._read_features(ws.features_path)
    info: dict = {}
    opts = _options(pairs="retrieval", num_neighbors=2).match
    first = select_pairs(features.names, opts,
                         index=lambda: match._global_index(ws, features, match.Timer(), info))
    assert info["index"] == "built"
    second = select_pairs(features.names, opts,
                          index=lambda: match._global_index(ws, features, match.Timer(), info))
    assert info["index"] == "reused" and second == first


def test_the_index_is_reproducible(ring):
    with FeatureFile(ring["ws"].features_path) as ff:
        names = sorted(ff.names())[:20]
        descriptors = {n: ff.image(n).descriptors for n in names}
    a, b = (build_index(names, descriptors.__getitem__) for _ in range(2))
    assert np.array_equal(a.vocabulary, b.vocabulary) and np.array_equal(a.vectors, b.vectors)
    assert np.allclose(np.linalg.norm(a.vectors, axis=1), 1, atol=1e-5)


def test_loop_closure_proposes_the_pairs_that_close_the_loop(ring):
    ws, names, true = ring["ws"], ring["names"], ring["true"]
    first, last = names[0], names[-1]
    assert (first, last) in true  # the path returns to its start
    plain = match.run(ws, _options(pairs="sequential", overlap=3))
    plain_pairs = {tuple(line.split()) for line in ws.pairs_path.read_text().splitlines()}
    assert plain["counts"]["pairs"] == len(plain_pairs) and (first, last) not in plain_pairs
    looped = match.run(ws, _options(pairs="sequential", overlap=3, loop_closure=True,
                                    loop_closure_period=10, num_neighbors=5))
    pairs = {tuple(line.split()) for line in ws.pairs_path.read_text().splitlines()}
    assert looped["counts"]["pairs"] == len(pairs) and plain_pairs < pairs
    assert (first, last) in pairs
    added = pairs - plain_pairs
    assert len(added) <= 5 * len(range(0, VIEWS, 10))  # K per query at most
    index = {n: i for i, n in enumerate(names)}
    assert all(abs(index[a] - index[b]) > 3 for a, b in added)  # beyond the overlap only
    # the query at the seam (frame 0) finds every frame at the loop's end it overlaps
    seam = {(a, b) for a, b in true if a == first and index[b] > VIEWS // 2}
    assert len(seam) >= 2 and seam <= added


def test_loop_closure_leaves_out_the_rows_each_query_is_linked_to():
    rng = np.random.default_rng(1)
    vectors = rng.normal(size=(30, 128)).astype(np.float32)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    index = GlobalIndex([f"{i}.jpg" for i in range(30)], np.zeros((1, 128), np.float32), vectors)
    near = loop_closure_pairs(index, 29, 10, overlap=2)
    # every row but the query's own two on either side, for the queries 0, 10 and 20
    assert {(0, 3), (0, 29), (7, 10), (10, 13)} <= set(near) and (8, 10) not in near
    linked = [(max(0, q - 6), q + 7) for q in range(30)]
    far = set(loop_closure_pairs(index, 29, 10, overlap=2, linked=linked))
    assert far < set(near) and (0, 7) in far and (0, 6) not in far and (0, 3) not in far
    # each pair has a query at one end and a row outside the query's linked ones at the other
    assert all(any(q in pair and not q - 6 <= sum(pair) - q < q + 7 for q in (0, 10, 20))
               for pair in far)


def test_quadratic_overlap_and_auto():
    linear = set(sequential_pairs(40, 3))
    assert linear == {(i, j) for i in range(40) for j in range(i + 1, min(40, i + 4))}
    quadratic = set(sequential_pairs(40, 3, quadratic=True))
    assert quadratic - linear == {(i, i + 4) for i in range(36)}  # 2^k, k < 3: 1, 2, 4
    wide = set(sequential_pairs(40, 6, quadratic=True))
    assert {(0, 8), (0, 16), (0, 32)} <= wide and (0, 31) not in wide
    opts = MatchOptions()
    assert opts.pairs == "auto"
    assert pair_mode(opts.exhaustive_max_images, opts) == "exhaustive"
    assert pair_mode(opts.exhaustive_max_images + 1, opts) == "retrieval"
    names = [f"{i:03d}.jpg" for i in range(30)]
    assert select_pairs(names, opts) == select_pairs(names, MatchOptions(pairs="exhaustive"))
    with pytest.raises(ValueError, match="global descriptors"):
        select_pairs(names, MatchOptions(pairs="retrieval"))


def test_pairs_options_are_checked(tmp_path):
    for bad in ({"num_neighbors": 0}, {"loop_closure_period": 0}, {"exhaustive_max_images": 1},
                {"pairs": str(tmp_path / "missing.txt")}):
        with pytest.raises(SfmError, match="num_neighbors|missing.txt"):
            MatchOptions(**bad).check()


def test_neighbors_leave_out_the_query_and_the_excluded_rows():
    rng = np.random.default_rng(0)
    vectors = rng.normal(size=(6, 128)).astype(np.float32)
    vectors[1] = vectors[0] + 0.1 * vectors[1]  # row 1 is row 0's nearest
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    index = GlobalIndex([f"{i}.jpg" for i in range(6)], np.zeros((1, 128), np.float32), vectors)
    nn = index.neighbors(8)
    assert nn.shape == (6, 8) and (nn[:, 5:] == -1).all()  # 5 others at most
    assert all(i not in row for i, row in enumerate(nn)) and nn[0, 0] == 1
    assert sorted(nn[0, :5]) == [1, 2, 3, 4, 5]
    far = index.neighbors(3, queries=[0, 5], exclude=[(0, 2), (3, 6)])
    assert set(far[0]) <= {2, 3, 4, 5} and -1 not in far[0]
    assert sorted(far[1]) == [0, 1, 2]
