"""Which image pairs to match, in the order of the sorted names (``MatchOptions.pairs``):

- ``exhaustive``: every pair;
- ``sequential``: each image with the next ``overlap`` ones in name order (video frames); with
  ``quadratic_overlap`` also with the images 2^k after it (k < overlap), as COLMAP's sequential
  matcher; with ``loop_closure`` every ``loop_closure_period``-th image also with its
  ``num_neighbors`` most similar images more than ``overlap`` frames away (retrieval), which
  closes a loop when the camera comes back;
- ``retrieval``: each image with its ``num_neighbors`` most similar images (global descriptors,
  :mod:`sfm_cli.features.retrieval`), the pairs of both directions merged; once they are
  verified, the match stage adds ``transitive_rounds`` rounds of :func:`transitive_pairs`;
- ``auto``: exhaustive up to ``exhaustive_max_images`` images, retrieval above;
- otherwise a text file of ``name0 name1`` lines ('#' comments; a name may contain spaces when
  the split is unambiguous), hloc's and COLMAP's format, as `sfm match` writes WS/pairs.txt.

    pairs = select_pairs(names, MatchOptions(pairs="sequential", overlap=10))
    pairs = select_pairs(names, opts, index=lambda: build_index(sorted(names), read))
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from ..errors import SfmError
from ..options import PAIR_MODES, MatchOptions
from .retrieval import GlobalIndex

log = logging.getLogger("sfm_cli")

Pair = tuple[str, str]
IndexPair = tuple[int, int]


def exhaustive_pairs(n: int) -> list[IndexPair]:
    """Every pair (i, j), i < j, of ``n`` images."""
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def sequential_pairs(n: int, overlap: int, quadratic: bool = False) -> list[IndexPair]:
    """Each of ``n`` images with the next ``overlap`` ones, and with ``quadratic`` also with
    the ones 2^k after it, k < overlap (COLMAP's quadratic overlap: a few long jumps per image
    that tie distant parts of a sequence together, where drift would bend it)."""
    pairs = {(i, j) for i in range(n) for j in range(i + 1, min(n, i + 1 + overlap))}
    if quadratic:
        pairs |= {(i, i + (1 << k)) for i in range(n) for k in range(overlap)
                  if i + (1 << k) < n}
    return sorted(pairs)


def retrieval_pairs(index: GlobalIndex, num_neighbors: int, expand: bool = True
                    ) -> list[IndexPair]:
    """Each image with its ``num_neighbors`` most similar ones, (i, j) and (j, i) merged; with
    ``expand``, by query expansion (:meth:`GlobalIndex.neighbors`)."""
    return _merged(index.neighbors(num_neighbors, expand=expand))


def loop_closure_pairs(index: GlobalIndex, num_neighbors: int, period: int, overlap: int,
                       linked: Sequence[tuple[int, int]] | None = None) -> list[IndexPair]:
    """Every ``period``-th image (0, period, ...) with its ``num_neighbors`` most similar
    images more than ``overlap`` frames away, before or after it: a loop that returns to
    frames matched long ago is found whichever of its ends the query falls on. With
    ``linked`` (per image, the rows ``[start, stop)`` it is linked to already, by tracks say),
    outside those rows too."""
    queries = list(range(0, len(index.names), period))
    near = [(max(0, q - overlap), q + overlap + 1) for q in queries]
    if linked is not None:
        near = [(min(a, linked[q][0]), max(b, linked[q][1])) for q, (a, b) in zip(queries, near)]
    return _merged(index.neighbors(num_neighbors, queries=queries, exclude=near), queries)


def _merged(neighbors: np.ndarray, queries: Iterable[int] | None = None) -> list[IndexPair]:
    """The pairs (min, max) of each query row (0, 1, ... by default) and its neighbours."""
    rows = range(len(neighbors)) if queries is None else queries
    pairs = {(min(q, int(j)), max(q, int(j))) for q, row in zip(rows, neighbors)
             for j in row if j >= 0 and j != q}
    return sorted(pairs)


def transitive_pairs(num_images: int, verified: Iterable[IndexPair], matched: Iterable[IndexPair],
                     per_image: int) -> list[IndexPair]:
    """Pairs (i, j), i < j, not in ``matched``, whose images have a verified partner in common
    (``verified``: the pairs that passed verification); each image with the ``per_image`` of
    them with the most partners in common (ties: the lower index), (i, j) and (j, i) merged.

    COLMAP's transitive matcher matches every i-k-j path. In a street or along a road, where
    look-alike facades rank the true neighbours of an image low in retrieval, that recovers
    the pairs retrieval missed, but it proposes partners^2 pairs per image: ranked by the
    partners in common, a budget per image keeps those most likely to overlap."""
    import scipy.sparse as sp  # imported on use: only retrieval needs it

    edges = np.asarray(list(verified), np.int64).reshape(-1, 2)
    if per_image < 1 or len(edges) == 0:
        return []
    ones = np.ones(len(edges), np.float32)
    graph = sp.coo_matrix((ones, (edges[:, 0], edges[:, 1])), shape=(num_images,) * 2).tocsr()
    graph = ((graph + graph.T) > 0).astype(np.float32)
    common = (graph @ graph).tocoo()  # common[i, j]: the partners i and j share
    i, j, count = common.row.astype(np.int64), common.col.astype(np.int64), common.data
    done = np.asarray(list(matched), np.int64).reshape(-1, 2)
    done_keys = np.concatenate([done[:, 0] * num_images + done[:, 1],
                                done[:, 1] * num_images + done[:, 0]])
    keep = (i != j) & ~np.isin(i * num_images + j, done_keys)
    i, j, count = i[keep], j[keep], count[keep]
    order = np.lexsort((j, -count, i))  # by image, then the most partners in common first
    i, j = i[order], j[order]
    first = np.searchsorted(i, i)  # each row's start: the rank of an entry within its image
    chosen = (np.arange(len(i)) - first) < per_image
    return sorted({(int(min(a, b)), int(max(a, b))) for a, b in zip(i[chosen], j[chosen])})


def split_pair_line(line: str, index: dict[str, int]) -> Pair | None:
    """The two known names of a pairs-file line, or None when no split (or more than one)
    gives two names of ``index``."""
    tokens = line.split()
    if len(tokens) == 2 and tokens[0] in index and tokens[1] in index:
        return tokens[0], tokens[1]
    found = [(line[:i], line[i + 1:]) for i, c in enumerate(line)
             if c == " " and line[:i] in index and line[i + 1:] in index]
    return found[0] if len(found) == 1 else None


def pairs_from_file(path: Path, index: dict[str, int]) -> list[Pair]:
    """The pairs (name0 < name1) a pairs file lists, ordered as ``index`` (name -> position)."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise SfmError(f"pairs file {path}: cannot read it: {err}") from err
    pairs: set[Pair] = set()
    unknown: list[str] = []
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        pair = split_pair_line(line, index)
        if pair is None:
            tokens = line.split()
            if len(tokens) < 2:
                raise SfmError(f"pairs file {path}, line {number}: expected 'name0 name1', "
                               f"got {line!r}")
            bad = [t for t in (tokens[0], " ".join(tokens[1:])) if t not in index]
            unknown.extend(bad or [line])  # no known split: ambiguous names with spaces
            continue
        a, b = pair
        if a == b:
            log.warning("pairs file %s, line %d: an image paired with itself, ignored", path,
                        number)
            continue
        pairs.add((a, b) if a < b else (b, a))
    if unknown:
        shown = sorted(set(unknown))
        more = f" and {len(shown) - 10} more" if len(shown) > 10 else ""
        raise SfmError(f"pairs file {path} names images that are not in features.h5: "
                       f"{', '.join(shown[:10])}{more}")
    return sorted(pairs, key=lambda p: (index[p[0]], index[p[1]]))


def pair_mode(num_images: int, opts: MatchOptions) -> str:
    """The mode ``opts.pairs`` stands for with ``num_images`` images: ``auto`` resolved to
    exhaustive or retrieval, ``file`` for a pairs file."""
    if opts.pairs == "auto":
        return "exhaustive" if num_images <= opts.exhaustive_max_images else "retrieval"
    return opts.pairs if opts.pairs in PAIR_MODES else "file"


def needs_index(num_images: int, opts: MatchOptions) -> bool:
    """Whether the pairs of ``opts`` need the global descriptors of the images."""
    mode = pair_mode(num_images, opts)
    return mode == "retrieval" or (mode == "sequential" and opts.loop_closure)


def select_pairs(names: list[str], opts: MatchOptions,
                 index: Callable[[], GlobalIndex] | None = None) -> list[Pair]:
    """Image pairs (name0 < name1), sorted by the positions of the names in sorted order.
    ``index()`` gives the global descriptors of the sorted names, asked only for retrieval."""
    names = sorted(names)
    mode = pair_mode(len(names), opts)
    if mode == "file":
        return pairs_from_file(Path(opts.pairs), {n: i for i, n in enumerate(names)})
    if mode == "exhaustive":
        found = exhaustive_pairs(len(names))
    else:
        gi = None
        if needs_index(len(names), opts):
            if index is None:
                raise ValueError(f"pairs {mode}: the global descriptors are needed")
            gi = index()
            if gi.names != names:
                raise ValueError("the global descriptors are not of these images")
        if mode == "retrieval":
            # The transitive rounds find what query expansion would, without turning a
            # query away from one side of it (docs/DECISIONS.md): expansion only without them.
            found = retrieval_pairs(gi, opts.num_neighbors, expand=opts.transitive_rounds == 0)
        else:
            found = sequential_pairs(len(names), opts.overlap, opts.quadratic_overlap)
            if gi is not None:
                found = sorted(set(found) | set(loop_closure_pairs(
                    gi, opts.num_neighbors, opts.loop_closure_period, opts.overlap)))
    return [(names[i], names[j]) for i, j in found]


def write_pairs_file(path: Path, pairs: list[Pair]) -> None:
    """``name0 name1`` per line (``path``: a temporary name of ``atomic_path``)."""
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs), encoding="utf-8")
