"""Robust rotation averaging over a view graph, and each relative rotation's residual.

A view graph has nodes (images) and edges (verified pairs) that carry a relative rotation.
The global rotations that agree best with all of them, robustly, are found by Chatterjee and
Govindu's Lie-algebraic iteration (PAMI 2018): start from a maximum spanning tree (the
strongest pairs), then repeatedly solve the linearised problem for a correction of every
rotation with iteratively reweighted least squares. A pair whose relative rotation the
average does not reproduce disagrees with the loops of the graph around it: a wrong two-view
geometry (look-alike structure, repeated walls) rather than noise.

Conventions: global rotations are world-to-camera; edge k = (i, j) carries
``R_rel[k] = R_j R_i^T`` (camera i to camera j, as the verified pairs store it).

    R, reached = average_rotations(num_images, edges, R_rel, weights)
    residual_deg = rotation_residuals_deg(R, edges, R_rel)
"""

from __future__ import annotations

import numpy as np

from .rotation import angle_axis_to_rotmat, rotmat_to_angle_axis

# Scale of the Cauchy weight of a residual (deg): residuals well above it (a wrong pair,
# tens of degrees off) barely pull on the average, while noise (a fraction of it) counts fully.
ROBUST_SCALE_DEG = 2.0
# A graduated start (the scale halving every iteration down to ROBUST_SCALE_DEG): a wrong
# pair in the spanning tree rotates a whole branch, and a narrow loss from the start would
# take that branch's true pairs, not the wrong one, for the outliers.
INITIAL_SCALE_DEG = 64.0
# A wrong pair in the tree makes a whole branch disagree with every true pair across it:
# a loss far above what a few look-alike pairs that happen to agree with each other (walls
# seen from two groups of views) can tip either way. Only a gain that large is taken.
GRADUATED_MIN_GAIN = 2.0
MAX_ITERATIONS = 60
# Up to this many unknown rotations the normal equations are solved dense: faster than a
# sparse factorisation's setup for the small graphs the view graph filter solves 40 times.
DENSE_MAX_NODES = 400
# The iteration stops when no rotation moves by more than this (radians).
CONVERGED_RAD = 1e-6


def maximum_spanning_tree(num_nodes: int, edges: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per edge, whether it is in the maximum spanning forest (Kruskal, heaviest first; ties
    by edge order, so that the forest is deterministic)."""
    parent = list(range(num_nodes))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    in_tree = np.zeros(len(edges), bool)
    for k in np.argsort(-np.asarray(weights, np.float64), kind="stable"):
        a, b = root(int(edges[k, 0])), root(int(edges[k, 1]))
        if a != b:
            parent[max(a, b)] = min(a, b)
            in_tree[k] = True
    return in_tree


def tree_rotations(num_nodes: int, edges: np.ndarray, R_rel: np.ndarray, in_tree: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Rotations chained along the forest's edges from the smallest node of each tree (the
    identity there), and per node the root of its tree (-1 for a node on no edge)."""
    R = np.tile(np.eye(3), (num_nodes, 1, 1))
    root_of = np.full(num_nodes, -1)
    neighbours: list[list[tuple[int, int]]] = [[] for _ in range(num_nodes)]
    for k in np.flatnonzero(in_tree):
        i, j = int(edges[k, 0]), int(edges[k, 1])
        neighbours[i].append((j, k))
        neighbours[j].append((i, k))
    for start in range(num_nodes):
        if root_of[start] >= 0 or not neighbours[start]:
            continue
        root_of[start] = start
        stack = [start]
        while stack:
            a = stack.pop()
            for b, k in neighbours[a]:
                if root_of[b] >= 0:
                    continue
                # R_j = R_rel R_i along (i, j); R_i = R_rel^T R_j against it.
                R[b] = R_rel[k] @ R[a] if edges[k, 0] == a else R_rel[k].T @ R[a]
                root_of[b] = start
                stack.append(b)
    return R, root_of


def rotation_residuals_deg(R: np.ndarray, edges: np.ndarray, R_rel: np.ndarray) -> np.ndarray:
    """Per edge, the angle (deg) between its relative rotation and the one of ``R``."""
    return np.degrees(np.linalg.norm(_edge_errors(R, edges, R_rel), axis=1))


def _edge_errors(R: np.ndarray, edges: np.ndarray, R_rel: np.ndarray) -> np.ndarray:
    """log(R_j^T R_rel R_i) per edge, (E, 3): zero where the edge agrees with ``R``."""
    i, j = edges[:, 0], edges[:, 1]
    return rotmat_to_angle_axis(np.swapaxes(R[j], 1, 2) @ R_rel @ R[i])


def average_rotations(num_nodes: int, edges: np.ndarray, R_rel: np.ndarray,
                      weights: np.ndarray, robust_scale_deg: float = ROBUST_SCALE_DEG
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Global rotations (N, 3, 3) that best agree with the edges' relative rotations under a
    Cauchy loss, and per node whether an edge reaches it (the others keep the identity).
    Each tree of the graph has its own gauge: its smallest node keeps the identity.

    Two iterations start from the maximum spanning tree: one with the final, narrow loss
    (it keeps the tree's strong pairs, right when the strongest pairs are the true ones) and
    one that narrows it from INITIAL_SCALE_DEG (it recovers from a wrong pair in the tree).
    The second replaces the first only when it costs GRADUATED_MIN_GAIN times less."""
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    weights = np.asarray(weights, np.float64)
    R, root_of = tree_rotations(num_nodes, edges, R_rel,
                                maximum_spanning_tree(num_nodes, edges, weights))
    reached = root_of >= 0
    free = reached & (root_of != np.arange(num_nodes))
    if not free.any():
        return R, reached
    scale = np.radians(robust_scale_deg)

    def cost(R: np.ndarray) -> float:
        r = np.linalg.norm(_edge_errors(R, edges, R_rel), axis=1)
        return float(np.sum(weights * np.log1p((r / scale) ** 2)))

    narrow = _refine(R.copy(), free, edges, R_rel, weights, robust_scale_deg, robust_scale_deg)
    graduated = _refine(R.copy(), free, edges, R_rel, weights, INITIAL_SCALE_DEG,
                        robust_scale_deg)
    return (graduated if GRADUATED_MIN_GAIN * cost(graduated) < cost(narrow) else narrow), reached


def _refine(R: np.ndarray, free: np.ndarray, edges: np.ndarray, R_rel: np.ndarray,
            weights: np.ndarray, initial_scale_deg: float, final_scale_deg: float
            ) -> np.ndarray:
    """IRLS on the free nodes' rotations from ``R``, the Cauchy scale halving from the
    initial to the final one."""
    # Unknowns: a correction w_n of every free node (R_n <- R_n Exp(w_n)); an edge (i, j)
    # asks for w_j - w_i = log(R_j^T R_rel R_i).
    unknown = np.cumsum(free) - 1
    n = int(free.sum())
    i, j = edges[:, 0], edges[:, 1]
    if n > DENSE_MAX_NODES:
        from scipy.sparse import coo_matrix
        from scipy.sparse.linalg import spsolve
    for iteration in range(MAX_ITERATIONS):
        scale_deg = max(final_scale_deg, initial_scale_deg / 2**iteration)
        err = _edge_errors(R, edges, R_rel)
        w = weights / (1.0 + (np.linalg.norm(err, axis=1) / np.radians(scale_deg)) ** 2)
        # Normal equations: the weighted graph Laplacian over the free nodes, the same for
        # the three coordinates (the Jacobian's blocks are +-identity).
        rows, cols, vals = [], [], []
        rhs = np.zeros((n, 3))
        for a, sign in ((i, -1.0), (j, 1.0)):
            sel = free[a]
            np.add.at(rhs, unknown[a[sel]], sign * w[sel, None] * err[sel])
            rows.append(unknown[a[sel]])
            cols.append(unknown[a[sel]])
            vals.append(w[sel])
        both = free[i] & free[j]
        for a, b in ((i, j), (j, i)):
            rows.append(unknown[a[both]])
            cols.append(unknown[b[both]])
            vals.append(-w[both])
        rows, cols, vals = (np.concatenate(x) for x in (rows, cols, vals))
        if n <= DENSE_MAX_NODES:
            laplacian = np.zeros((n, n))
            np.add.at(laplacian, (rows, cols), vals)
            step = np.linalg.solve(laplacian, rhs)
        else:
            laplacian = coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsc()
            step = spsolve(laplacian, rhs).reshape(n, 3)
        R[free] = R[free] @ angle_axis_to_rotmat(step)
        if np.abs(step).max() < CONVERGED_RAD and scale_deg <= final_scale_deg:
            break
    return R
