"""Image retrieval for pair selection: one global descriptor per image, aggregated from its own
RootSIFT descriptors, and the most similar images by inner product.

    index = build_index(names, descriptors_of)     # GlobalIndex: vocabulary, one unit row each
    nn = index.neighbors(20)                        # (n, 20) row indices, best first; -1: none
    nn = index.neighbors(5, queries=[90], exclude=[(80, 101)])  # not rows 80..100

The descriptor is VLAD (Jegou et al., CVPR 2010): every local descriptor is assigned to its
nearest visual word, the residuals to the word are summed per word, signed-square-rooted (a
power law that damps large components), L2-normalised per word ("intra-normalisation",
Arandjelovic and Zisserman, CVPR 2013: no single burst of repeated texture dominates), and the
whole vector L2-normalised, so that an inner product is a cosine. The vocabulary is learnt by
k-means (faiss, seeded, so a run is reproducible) on a sample of the images' own descriptors:
no training data ships with the package, and the words fit the scene at hand. Neighbours are an
exact inner-product search (faiss ``IndexFlatIP``), optionally refined by average query
expansion (Chum et al., ICCV 2007): each image's vector is averaged with those of its best
neighbours and the search is run again, which finds the images that share the view of its
neighbours but less of its own. Retrieval pairs followed by transitive rounds (the default)
search without it: the rounds find those images from verified pairs.
docs/DECISIONS.md has the measurements behind the constants.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

VOCABULARY_SIZE = 64           # visual words: VLAD vectors of 64 x 128 = 8,192 dimensions
SAMPLE_DESCRIPTORS = 20_000    # descriptors the vocabulary is learnt from, spread over images
KMEANS_ITERATIONS = 20
QUERY_EXPANSION = 3            # neighbours averaged into each query before the second search
SEED = 0                       # of the descriptor sample and of k-means
RETRIEVAL_VERSION = 1          # part of the index's key: a change of the descriptor redoes it


def index_constants() -> dict[str, int]:
    """What an index depends on besides the descriptors (part of its stored key)."""
    return {"version": RETRIEVAL_VERSION, "vocabulary_size": VOCABULARY_SIZE,
            "sample_descriptors": SAMPLE_DESCRIPTORS, "kmeans_iterations": KMEANS_ITERATIONS,
            "seed": SEED}


@dataclass
class GlobalIndex:
    """The vocabulary and the unit-norm global descriptor (one row) of every image."""

    names: list[str]
    vocabulary: np.ndarray     # (k, 128) float32
    vectors: np.ndarray        # (n, k * 128) float32, unit rows (zero for an image without
                               # descriptors)

    def neighbors(self, k: int, queries: Sequence[int] | None = None,
                  exclude: Sequence[tuple[int, int]] | None = None,
                  expand: bool = True) -> np.ndarray:
        """The ``k`` most similar rows of each query row (all rows by default), best first,
        the query itself left out; with ``exclude``, query q does not look at the rows
        ``exclude[q][0] <= row < exclude[q][1]``. -1 where fewer than ``k`` rows qualify.

        With ``expand``, average query expansion: the first search (over all rows) finds the
        query's ``QUERY_EXPANSION`` best rows, the query's vector is averaged with theirs, and
        the second search, with the expanded vector, gives the neighbours. It finds more of
        the images that share the view of the query's neighbours, but where the query's best
        rows all lie on one side of it (the last frame before the street turns), the
        expanded query turns away from the other side."""
        import faiss  # imported on use: only retrieval needs it

        rows = np.arange(len(self.names)) if queries is None else np.asarray(queries, int)
        if k < 1 or len(rows) == 0:
            return np.full((len(rows), max(k, 0)), -1, np.int64)
        with _one_thread():
            index = faiss.IndexFlatIP(self.vectors.shape[1])
            index.add(np.ascontiguousarray(self.vectors, np.float32))
            vectors = self.vectors[rows]
            if expand:
                first = _search(index, vectors, rows, QUERY_EXPANSION)
                vectors = _expanded(self.vectors, rows, first)
            return _search(index, vectors, rows, k, exclude)


def _search(index: Any, queries: np.ndarray, rows: np.ndarray, k: int,
            exclude: Sequence[tuple[int, int]] | None = None) -> np.ndarray:
    """The ``k`` rows of the faiss ``index`` with the largest inner product with each query,
    the query's own row (``rows[q]``) left out, and the rows in ``exclude[q]``; -1 where fewer
    qualify."""
    import faiss

    n = index.ntotal
    out = np.full((len(queries), k), -1, np.int64)
    if k < 1 or len(queries) == 0:
        return out
    queries = np.ascontiguousarray(queries, np.float32)
    if exclude is None:  # one batched search; k + 1 for the query's own row
        _, found = index.search(queries, min(k + 1, n))
        for q, row in enumerate(rows):
            hits = found[q][(found[q] != row) & (found[q] >= 0)][:k]
            out[q, :len(hits)] = hits
        return out
    for q, (row, (start, stop)) in enumerate(zip(rows, exclude)):
        near = faiss.IDSelectorRange(int(start), int(stop))
        far = faiss.IDSelectorNot(near)  # `near` must outlive the search: a named reference
        params = faiss.SearchParameters(sel=far)
        _, found = index.search(queries[q:q + 1], min(k + 1, n), params=params)
        hits = found[0][(found[0] != row) & (found[0] >= 0)][:k]
        out[q, :len(hits)] = hits
    return out


def _expanded(vectors: np.ndarray, rows: np.ndarray, neighbors: np.ndarray) -> np.ndarray:
    """Each query row's vector averaged with those of its ``neighbors`` (-1: none), unit."""
    out = vectors[rows].astype(np.float32, copy=True)
    for q in range(len(rows)):
        hits = neighbors[q][neighbors[q] >= 0]
        out[q] += vectors[hits].sum(axis=0)
    return _unit_rows(out)


def _unit_rows(x: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.maximum(norm, 1e-12)


def rootsift_floats(descriptors: np.ndarray) -> np.ndarray:
    """features.h5's uint8 RootSIFT (N, 128) as float32 rows of unit L2 norm."""
    return _unit_rows(np.asarray(descriptors, np.float32).reshape(-1, 128))


def descriptor_sample(descriptors: np.ndarray, count: int, rng: np.random.Generator
                      ) -> np.ndarray:
    """``count`` rows (all when fewer) of an image's descriptors, chosen at random."""
    if len(descriptors) <= count:
        return descriptors
    return descriptors[np.sort(rng.choice(len(descriptors), count, replace=False))]


def learn_vocabulary(sample: np.ndarray, size: int = VOCABULARY_SIZE, seed: int = SEED
                     ) -> np.ndarray:
    """``size`` visual words (k, 128) float32: k-means of the unit-norm ``sample`` rows."""
    import faiss

    sample = np.ascontiguousarray(rootsift_floats(sample))
    size = max(1, min(size, len(sample)))
    kmeans = faiss.Kmeans(128, size, niter=KMEANS_ITERATIONS, seed=seed, verbose=False,
                          min_points_per_centroid=1, max_points_per_centroid=1 << 30)
    kmeans.train(sample)
    return np.ascontiguousarray(kmeans.centroids, np.float32)


def vlad(descriptors: np.ndarray, vocabulary: np.ndarray) -> np.ndarray:
    """The VLAD vector (k * 128,) float32 of one image's uint8 RootSIFT descriptors: residual
    sums per nearest word, signed square root, intra-normalised per word, L2-normalised."""
    k = len(vocabulary)
    x = rootsift_floats(descriptors)
    if len(x) == 0:
        return np.zeros(k * 128, np.float32)
    # nearest word by L2: argmin |c|^2 - 2 x.c
    word = np.argmin((vocabulary * vocabulary).sum(axis=1) - 2.0 * (x @ vocabulary.T), axis=1)
    onehot = np.zeros((len(x), k), np.float32)
    onehot[np.arange(len(x)), word] = 1.0
    residual = onehot.T @ x - onehot.sum(axis=0)[:, None] * vocabulary
    residual = np.sign(residual) * np.sqrt(np.abs(residual))
    residual = _unit_rows(residual)
    return _unit_rows(residual.reshape(-1)).astype(np.float32)


def build_index(names: list[str], descriptors_of: Callable[[str], np.ndarray],
                vocabulary_size: int = VOCABULARY_SIZE, seed: int = SEED) -> GlobalIndex:
    """The index of ``names``: a vocabulary learnt from a sample of every image's descriptors
    (``descriptors_of(name)``: uint8 RootSIFT, read twice), then one VLAD vector per image."""
    with _one_thread():
        return _build_index(names, descriptors_of, vocabulary_size, seed)


@contextlib.contextmanager
def _one_thread() -> Iterator[None]:
    """faiss on one OpenMP thread: its k-means and searches are small here, and threads that
    wait for each other stall on busy cores (cli.py keeps BLAS on one thread for the same
    reason)."""
    import faiss

    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)


def _build_index(names: list[str], descriptors_of: Callable[[str], np.ndarray],
                 vocabulary_size: int, seed: int) -> GlobalIndex:
    rng = np.random.default_rng(seed)
    per_image = max(1, -(-SAMPLE_DESCRIPTORS // max(1, len(names))))
    samples = [descriptor_sample(np.asarray(descriptors_of(n)), per_image, rng) for n in names]
    sample = np.concatenate([s.reshape(-1, 128) for s in samples]) if samples \
        else np.zeros((0, 128), np.uint8)
    if len(sample) == 0:
        vocabulary = np.zeros((1, 128), np.float32)
    else:
        vocabulary = learn_vocabulary(sample, vocabulary_size, seed)
    vectors = np.stack([vlad(descriptors_of(n), vocabulary) for n in names]) if names \
        else np.zeros((0, len(vocabulary) * 128), np.float32)
    return GlobalIndex(list(names), vocabulary, vectors)
