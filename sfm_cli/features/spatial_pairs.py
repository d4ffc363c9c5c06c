"""Pairs by position: each image with its ``num_neighbors`` nearest images by their GPS
positions (``--pairs spatial``), as COLMAP's spatial matcher. Images without a position get
no pairs (COLMAP skips them too); the stage warns about them.

    pairs = spatial_pairs(names, enu, num_neighbors=20)   # enu (N, 3) metres, NaN rows: none
"""

from __future__ import annotations

import numpy as np

Pair = tuple[str, str]


def spatial_pairs(names: list[str], positions: np.ndarray, num_neighbors: int) -> list[Pair]:
    """Pairs (name0 < name1) of each image with its ``num_neighbors`` nearest others (both
    directions merged), in the order of the sorted names; rows of NaN have no position."""
    order = sorted(range(len(names)), key=lambda k: names[k])
    names = [names[k] for k in order]
    positions = np.asarray(positions, np.float64).reshape(-1, 3)[order]
    known = np.flatnonzero(np.isfinite(positions).all(axis=1))
    if len(known) < 2:
        return []
    # Imported here: at the top it cost every match stage 0.3-0.5 s of start-up.
    from scipy.spatial import cKDTree

    k = min(num_neighbors, len(known) - 1) + 1  # the image itself comes first
    _, nearest = cKDTree(positions[known]).query(positions[known], k=k)
    pairs = {(min(a, b), max(a, b)) for row, a in zip(nearest, known)
             for b in known[row[1:]] if a != b}
    return [(names[a], names[b]) for a, b in sorted(pairs)]
