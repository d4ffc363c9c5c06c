"""Recall of retrieval pairs against exhaustive matching, and the time retrieval takes.

    python scripts/bench_retrieval.py --work DIR [--ring 80] [--grid 800] [IMAGES ...]

For each image folder (and, with ``--ring N``, the synthetic loop of make_plane_views.py,
rendered into DIR/ringN-data), the workspace DIR/<set name> (DIR/ringN for the loop) gets `sfm
detect` and `sfm match --pairs exhaustive` unless it already has an exhaustive matches.h5.
``--grid N`` adds make_plane_views.py's survey of N views, matched on the pairs whose
footprints overlap only: exhaustive matching of a ring and of a 100-view grid verified no
inlier on any other pair, and it costs n^2. The true pairs are those that exhaustive matching
verifies with >= 100 inliers. For K = 5, 10, 20 it prints the share of them that `--pairs
retrieval --num-neighbors K` proposes, with and without query expansion, the pairs proposed
(and their share of all pairs), and the recall of ranking each image's partners by their true
inlier counts (what a perfect similarity would give: an image with more than K good partners
loses some at any ranking). Then the seconds of the index (reading the descriptors, the
vocabulary, VLAD) and of the search, and exhaustive matching's seconds per pair (from its
report), which say where retrieval's pairs become cheaper than exhaustive ones.

The last row, ``all sets``, retrieves over the images of every set at once: each set's images
are distractors for the others' (a pair across sets is never true), which a set alone cannot
show; ``cross`` is the share of the proposed pairs that join two sets.

With ``--variants`` it also prints, per set, the recall of the alternatives that were tried and
left out (docs/DECISIONS.md): other vocabulary sizes and samples, PCA whitening learnt on the
set, and a re-ranking of the 2K best by the mutual nearest neighbours of 512 descriptors.
"""

from __future__ import annotations

import os

# single-threaded BLAS and OpenMP, as the `sfm` command runs (cli.py); set before numpy loads
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from make_plane_views import overlap_fraction, render_views  # noqa: E402

from sfm_cli.features import retrieval  # noqa: E402
from sfm_cli.features.matching import match_descriptors, normalized_descriptors  # noqa: E402
from sfm_cli.io.features import FeatureFile  # noqa: E402
from sfm_cli.io.matches import MatchFile, read_matches  # noqa: E402

KS = (5, 10, 20)
MIN_INLIERS = 100


def sfm(*args: object) -> None:
    subprocess.run([sys.executable, "-m", "sfm_cli", *map(str, args), "-q"], cwd=ROOT,
                   check=True)


def prepare(images: Path, ws: Path, pairs: str = "exhaustive") -> None:
    """features.h5 and a matches.h5 of ``pairs`` in ``ws`` (kept when already there)."""
    if (ws / "matches.h5").exists():
        with MatchFile(ws / "matches.h5") as mf:
            if str(mf.attrs.get("pairs_mode", "")) == pairs:
                return
    sfm("detect", images, "-w", ws)
    sfm("match", "-w", ws, "--pairs", pairs)


def overlapping_pairs(data: Path) -> Path:
    """A pairs file of the views of ``data/footprints.txt`` whose footprints overlap."""
    footprints = {}
    for line in (data / "footprints.txt").read_text().splitlines():
        name, *corners = line.split()
        footprints[name] = np.array([float(c) for c in corners]).reshape(4, 2)
    names = sorted(footprints)
    path = data / "overlapping-pairs.txt"
    path.write_text("".join(f"{a} {b}\n" for i, a in enumerate(names) for b in names[i + 1:]
                            if overlap_fraction(footprints[a], footprints[b]) > 0))
    return path


def union(neighbors: np.ndarray, k: int) -> set[tuple[int, int]]:
    return {(min(i, int(j)), max(i, int(j))) for i, row in enumerate(neighbors)
            for j in row[:k] if j >= 0 and j != i}


def verified_inliers(ws: Path, row: dict[str, int]) -> dict[tuple[int, int], int]:
    """The inliers of the verified pairs of ``ws``'s matches.h5, by rows of ``row``."""
    return {(row[a], row[b]): pm.num_inliers for (a, b), pm in
            read_matches(ws / "matches.h5").items() if pm.verified}


def measure(ws: Path) -> dict:
    with FeatureFile(ws / "features.h5") as ff:
        names = sorted(ff.names())
        t0 = time.perf_counter()
        index = retrieval.build_index(names, lambda n: ff.image(n).descriptors)
        t_index = time.perf_counter() - t0
    inliers = verified_inliers(ws, {n: i for i, n in enumerate(names)})
    true = {p for p, v in inliers.items() if v >= MIN_INLIERS}
    n = len(names)
    scores = np.full((n, n), -1.0)
    for (i, j), v in inliers.items():
        scores[i, j] = scores[j, i] = v
    np.fill_diagonal(scores, -np.inf)
    oracle = np.argsort(-scores, axis=1, kind="stable")[:, :max(KS)]
    t0 = time.perf_counter()
    with_qe = index.neighbors(max(KS))
    t_search = time.perf_counter() - t0
    expansion, retrieval.QUERY_EXPANSION = retrieval.QUERY_EXPANSION, 0
    try:
        without_qe = index.neighbors(max(KS))
    finally:
        retrieval.QUERY_EXPANSION = expansion
    report = json.loads((ws / "reports" / "match.json").read_text())
    result = {"name": ws.name, "images": n, "true": len(true), "all": n * (n - 1) // 2,
              "index_s": t_index, "search_s": t_search,
              "match_s_per_pair": report["seconds_total"] / report["counts"]["pairs"]}
    for k in KS:
        proposed = union(with_qe, k)
        result[k] = {"qe": len(proposed & true) / len(true),
                     "plain": len(union(without_qe, k) & true) / len(true),
                     "oracle": len(union(oracle, k) & true) / len(true),
                     "pairs": len(proposed)}
    return result


def measure_together(workspaces: list[Path]) -> dict:
    """Retrieval over the images of all ``workspaces`` at once (named ``set/image``)."""
    files = {ws.name: FeatureFile(ws / "features.h5") for ws in workspaces}
    try:
        names = sorted(f"{s}/{n}" for s, ff in files.items() for n in ff.names())
        t0 = time.perf_counter()
        index = retrieval.build_index(
            names, lambda n: files[n.split("/", 1)[0]].image(n.split("/", 1)[1]).descriptors)
        t_index = time.perf_counter() - t0
    finally:
        for ff in files.values():
            ff.close()
    row = {n: i for i, n in enumerate(names)}
    true: set[tuple[int, int]] = set()
    for ws in workspaces:
        local = {n.split("/", 1)[1]: i for n, i in row.items() if n.startswith(ws.name + "/")}
        true |= {p for p, v in verified_inliers(ws, local).items() if v >= MIN_INLIERS}
    t0 = time.perf_counter()
    neighbors = index.neighbors(max(KS))
    t_search = time.perf_counter() - t0
    n = len(names)
    result = {"name": "all sets", "images": n, "true": len(true), "all": n * (n - 1) // 2,
              "index_s": t_index, "search_s": t_search}
    for k in KS:
        proposed = union(neighbors, k)
        cross = sum(names[i].split("/")[0] != names[j].split("/")[0] for i, j in proposed)
        result[k] = {"qe": len(proposed & true) / len(true), "pairs": len(proposed),
                     "cross": cross / len(proposed)}
    return result


def recall_line(label: str, neighbors: np.ndarray, true: set[tuple[int, int]]) -> str:
    cells = [f"K={k}: {len(union(neighbors, k) & true) / len(true):.3f}" for k in KS]
    return f"  {label:28s} " + "  ".join(cells)


def variants(ws: Path) -> None:
    """Recall of the alternatives to the chosen descriptor and ranking."""
    with FeatureFile(ws / "features.h5") as ff:
        names = sorted(ff.names())
        descriptors = {n: ff.image(n).descriptors for n in names}
    true = {p for p, v in verified_inliers(ws, {n: i for i, n in enumerate(names)}).items()
            if v >= MIN_INLIERS}
    print(ws.name, flush=True)
    for size, sample in ((16, 20_000), (64, 20_000), (256, 20_000), (64, 100_000)):
        kept, retrieval.SAMPLE_DESCRIPTORS = retrieval.SAMPLE_DESCRIPTORS, sample
        try:
            t0 = time.perf_counter()
            index = retrieval.build_index(names, descriptors.__getitem__, size)
            seconds = time.perf_counter() - t0
        finally:
            retrieval.SAMPLE_DESCRIPTORS = kept
        print(recall_line(f"{size} words, {sample} sampled, {seconds:.1f} s",
                          index.neighbors(max(KS)), true), flush=True)
    index = retrieval.build_index(names, descriptors.__getitem__)
    centred = index.vectors - index.vectors.mean(axis=0)
    _, sv, vt = np.linalg.svd(centred, full_matrices=False)
    dims = min(len(names) - 1, 256)
    for power in (0.5, 1.0):
        projected = centred @ (vt[:dims] / sv[:dims, None] ** power).T
        whitened = retrieval.GlobalIndex(names, index.vocabulary,
                                         retrieval._unit_rows(projected).astype(np.float32))
        print(recall_line(f"PCA {dims} dims, whitening^{power}", whitened.neighbors(max(KS)),
                          true), flush=True)
    candidates = index.neighbors(2 * max(KS))
    strongest = {i: normalized_descriptors(descriptors[n][:512]) for i, n in enumerate(names)}
    counts: dict[tuple[int, int], int] = {}
    reranked = np.full_like(candidates, -1)
    t0 = time.perf_counter()
    for i, row in enumerate(candidates):
        row = row[row >= 0]
        for j in row:
            key = (min(i, int(j)), max(i, int(j)))
            if key not in counts:
                counts[key] = len(match_descriptors(strongest[key[0]], strongest[key[1]]))
        order = np.argsort([-counts[(min(i, int(j)), max(i, int(j)))] for j in row],
                           kind="stable")
        reranked[i, :len(row)] = row[order]
    print(recall_line(f"re-ranked by 512 mutual NN, {time.perf_counter() - t0:.1f} s",
                      reranked, true), flush=True)


def table(results: list[dict]) -> str:
    head = ["set", "images", "pairs >= 100 inliers"]
    for k in KS:
        head += [f"K={k}: recall (no QE; by inliers)", f"K={k}: pairs (share)"]
    head += ["index s", "search s", "exhaustive match s/pair"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        cells = [r["name"], str(r["images"]), f"{r['true']} of {r['all']}"]
        for k in KS:
            m = r[k]
            if "plain" in m:
                cells += [f"{m['qe']:.3f} ({m['plain']:.3f}; {m['oracle']:.3f})",
                          f"{m['pairs']} ({m['pairs'] / r['all']:.1%})"]
            else:
                cells += [f"{m['qe']:.3f}", f"{m['pairs']} ({m['pairs'] / r['all']:.1%}; "
                                            f"cross {m['cross']:.1%})"]
        per_pair = r.get("match_s_per_pair")
        cells += [f"{r['index_s']:.1f}", f"{r['search_s']:.2f}",
                  f"{per_pair:.3f}" if per_pair is not None else ""]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("images", nargs="*", type=Path, help="image folders")
    parser.add_argument("--work", type=Path, required=True, help="folder of the workspaces")
    parser.add_argument("--ring", type=int, default=0, help="also a synthetic loop of N views")
    parser.add_argument("--grid", type=int, default=0,
                        help="also a synthetic survey of N views, matched on the pairs whose "
                        "footprints overlap only (no other pair shares texture)")
    parser.add_argument("--variants", action="store_true",
                        help="also the recall of the alternatives that were left out")
    args = parser.parse_args()
    # a data set's folder of images is often `<set>/images`: name the workspace after the set
    folders = [(p.resolve(), args.work / (p.resolve().parent.name if p.resolve().name == "images"
                                          else p.resolve().name), "exhaustive")
               for p in args.images]
    for path, n in (("grid", args.grid), ("ring", args.ring)):
        if n:
            data = args.work / f"{path}{n}-data"
            if not (data / "images").exists():
                render_views(data, n, path)
            pairs = "exhaustive" if path == "ring" else str(overlapping_pairs(data).resolve())
            folders.insert(0, (data / "images", args.work / f"{path}{n}", pairs))
    results = []
    for images, ws, pairs in folders:
        prepare(images, ws, pairs)
        results.append(measure(ws))
        print(json.dumps(results[-1], default=str), flush=True)
        if args.variants:
            variants(ws)
    if len(folders) > 1:
        results.append(measure_together([ws for _, ws, _ in folders]))
    print(table(results))


if __name__ == "__main__":
    main()
