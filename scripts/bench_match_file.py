"""How long matches.h5 takes to write and read for many pairs (the size of a large exhaustive or
sequential matching), with synthetic pairs of 1000 putative matches and 400 inliers each.

    python scripts/bench_match_file.py 20000       # pairs; prints write and read seconds

The layout is the one of this checkout: run it at an older commit for the layout before.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from sfm_cli.io.matches import PairMatches, read_matches, write_matches


def synthetic_pairs(count: int) -> list[PairMatches]:
    rows = np.random.default_rng(0).integers(0, 8000, (1000, 2)).astype(np.int32)
    return [PairMatches(f"{i:06d}a.jpg", f"{i:06d}b.jpg", putative=rows, inliers=rows[:400],
                        model="E", matrix=np.eye(3), config="calibrated", num_e_inliers=400,
                        R=np.eye(3), t=np.ones(3), median_tri_angle_deg=3.0, E=np.eye(3),
                        key="k" * 32)
            for i in range(count)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pairs", type=int)
    args = parser.parse_args()
    pairs = synthetic_pairs(args.pairs)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "matches.h5"
        start = time.perf_counter()
        write_matches(path, pairs, {}, "synthetic")
        written = time.perf_counter()
        if len(read_matches(path)) != len(pairs):
            raise SystemExit(f"{path}: read back a different number of pairs")
        read = time.perf_counter()
        size = path.stat().st_size / 1e6
    print(f"{len(pairs)} pairs, {size:.0f} MB: write {written - start:.2f} s, "
          f"read {read - written:.2f} s")


if __name__ == "__main__":
    main()
