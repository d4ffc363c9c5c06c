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
    identity there), and per node the root of its tree (-1 for a node on no edge). R_rel
    (..., E, 3, 3): graphs of the same edges, each chained alike."""
    R = np.tile(np.eye(3), (*R_rel.shape[:-3], num_nodes, 1, 1))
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
                step = R_rel[..., k, :, :]
                R[..., b, :, :] = (step if edges[k, 0] == a else np.swapaxes(step, -1, -2)) \
                    @ R[..., a, :, :]
                root_of[b] = start
                stack.append(b)
    return R, root_of


def rotation_residuals_deg(R: np.ndarray, edges: np.ndarray, R_rel: np.ndarray) -> np.ndarray:
    """Per edge, the angle (deg) between its relative rotation and the one of ``R``."""
    return np.degrees(np.linalg.norm(_edge_errors(R, edges, R_rel), axis=-1))


def _edge_errors(R: np.ndarray, edges: np.ndarray, R_rel: np.ndarray) -> np.ndarray:
    """log(R_j^T R_rel R_i) per edge, (..., E, 3): zero where the edge agrees with ``R``."""
    i, j = edges[:, 0], edges[:, 1]
    return rotmat_to_angle_axis(np.swapaxes(R[..., j, :, :], -1, -2) @ R_rel @ R[..., i, :, :])


def average_rotations(num_nodes: int, edges: np.ndarray, R_rel: np.ndarray,
                      weights: np.ndarray, robust_scale_deg: float = ROBUST_SCALE_DEG
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Global rotations (N, 3, 3) that best agree with the edges' relative rotations under a
    Cauchy loss, and per node whether an edge reaches it (the others keep the identity).
    Each tree of the graph has its own gauge: its smallest node keeps the identity. R_rel
    (S, E, 3, 3) averages S graphs of the same edges and weights at once: (S, N, 3, 3), each
    as it would be alone.

    Two iterations start from the maximum spanning tree: one with the final, narrow loss
    (it keeps the tree's strong pairs, right when the strongest pairs are the true ones) and
    one that narrows it from INITIAL_SCALE_DEG (it recovers from a wrong pair in the tree).
    The second replaces the first only when it costs GRADUATED_MIN_GAIN times less."""
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    weights = np.asarray(weights, np.float64)
    R_rel = np.asarray(R_rel, np.float64)
    single = R_rel.ndim == 3
    R_rel = R_rel[None] if single else R_rel
    R, root_of = tree_rotations(num_nodes, edges, R_rel,
                                maximum_spanning_tree(num_nodes, edges, weights))
    reached = root_of >= 0
    free = reached & (root_of != np.arange(num_nodes))
    if free.any():
        scale = np.radians(robust_scale_deg)

        def cost(R: np.ndarray) -> np.ndarray:
            r = np.linalg.norm(_edge_errors(R, edges, R_rel), axis=-1)
            return np.sum(weights * np.log1p((r / scale) ** 2), axis=-1)

        narrow = _refine(R.copy(), free, edges, R_rel, weights, robust_scale_deg,
                         robust_scale_deg)
        graduated = _refine(R.copy(), free, edges, R_rel, weights, INITIAL_SCALE_DEG,
                            robust_scale_deg)
        better = GRADUATED_MIN_GAIN * cost(graduated) < cost(narrow)
        R = np.where(better[:, None, None, None], graduated, narrow)
    return (R[0] if single else R), reached


def _refine(R: np.ndarray, free: np.ndarray, edges: np.ndarray, R_rel: np.ndarray,
            weights: np.ndarray, initial_scale_deg: float, final_scale_deg: float
            ) -> np.ndarray:
    """IRLS on the free nodes' rotations from ``R`` (S, N, 3, 3), the Cauchy scale halving
    from the initial to the final one; each of the S graphs stops when it converged."""
    # Unknowns: a correction w_n of every free node (R_n <- R_n Exp(w_n)); an edge (i, j)
    # asks for w_j - w_i = log(R_j^T R_rel R_i).
    unknown = np.cumsum(free) - 1
    n, n_graphs = int(free.sum()), len(R)
    i, j = edges[:, 0], edges[:, 1]
    # Normal equations: the weighted graph Laplacian over the free nodes, the same for the
    # three coordinates (the Jacobian's blocks are +-identity). Its entries (row, col) with
    # their edge and sign: each free end on the diagonal, each edge between free nodes off it;
    # and the right-hand side's, each free end with the sign of its edge's error.
    both = free[i] & free[j]
    end_node = np.concatenate([unknown[i[free[i]]], unknown[j[free[j]]]])
    end_edge = np.concatenate([np.flatnonzero(free[i]), np.flatnonzero(free[j])])
    end_sign = np.repeat([-1.0, 1.0], [free[i].sum(), free[j].sum()])
    rows = np.concatenate([end_node, unknown[i[both]], unknown[j[both]]])
    cols = np.concatenate([end_node, unknown[j[both]], unknown[i[both]]])
    entry_edge = np.concatenate([end_edge, np.flatnonzero(both), np.flatnonzero(both)])
    entry_sign = np.repeat([1.0, -1.0], [len(end_node), 2 * both.sum()])
    graph_offset = np.arange(n_graphs)[:, None]
    active = np.arange(n_graphs)  # the graphs still iterating
    if n > DENSE_MAX_NODES:
        from scipy.sparse import coo_matrix
        from scipy.sparse.linalg import spsolve
    for iteration in range(MAX_ITERATIONS):
        scale_deg = max(final_scale_deg, initial_scale_deg / 2**iteration)
        R_active = R[active]
        err = _edge_errors(R_active, edges, R_rel[active])  # (A, E, 3)
        w = weights / (1.0 + (np.linalg.norm(err, axis=-1) / np.radians(scale_deg)) ** 2)
        n_active = len(active)
        # rhs (A, n, 3) and the Laplacians' entries, every graph's in its own block.
        rhs_index = (graph_offset[:n_active] * n + end_node).ravel()
        weighted = (end_sign * w[:, end_edge])[:, :, None] * err[:, end_edge]
        rhs = np.stack([np.bincount(rhs_index, weighted[..., c].ravel(), minlength=n_active * n)
                        for c in range(3)], axis=-1).reshape(n_active, n, 3)
        vals = entry_sign * w[:, entry_edge]
        if n <= DENSE_MAX_NODES:
            index = (graph_offset[:n_active] * n * n + rows * n + cols).ravel()
            laplacian = np.bincount(index, vals.ravel(), minlength=n_active * n * n)
            step = np.linalg.solve(laplacian.reshape(n_active, n, n), rhs)
        else:
            step = np.stack([spsolve(coo_matrix((v, (rows, cols)), shape=(n, n)).tocsc(), b)
                             .reshape(n, 3) for v, b in zip(vals, rhs)])
        R_active[:, free] = R_active[:, free] @ angle_axis_to_rotmat(step)
        R[active] = R_active
        done = (np.abs(step).max(axis=(1, 2)) < CONVERGED_RAD) & (scale_deg <= final_scale_deg)
        active = active[~done]
        if not len(active):
            break
    return R
