"""Feature tracks: keypoints linked across images by verified matches.

A track is a connected component of the graph whose nodes are (image, keypoint) and whose
edges are the inlier matches of all verified pairs. A track may hold at most one keypoint
per image; where a component holds several (a chain of wrong matches), only the keypoint
with most matches in the component is kept for that image.

    tracks = build_tracks(num_keypoints, pair_images, pair_matches)
    tracks.elem_image[tracks.elems_of(42)]   # the images of track 42
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Tracks:
    """Track elements sorted by track: element e is keypoint ``elem_kp[e]`` of image
    ``elem_image[e]`` (image indices), in track ``elem_track[e]``."""

    elem_track: np.ndarray
    elem_image: np.ndarray
    elem_kp: np.ndarray
    track_start: np.ndarray  # (T + 1,) offsets into the element arrays

    @property
    def num_tracks(self) -> int:
        return len(self.track_start) - 1

    def lengths(self) -> np.ndarray:
        return np.diff(self.track_start)

    def elems_of(self, track: int) -> np.ndarray:
        return np.arange(self.track_start[track], self.track_start[track + 1])


def connected_components(num_nodes: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per node, the smallest node of its connected component in the undirected graph with
    edges (a[k], b[k]). Union-find, vectorised: every edge between two components hooks the
    larger root under the smaller, then each node jumps to its parent's parent until it points
    at its root.
    (Kept in numpy: importing scipy.sparse.csgraph costs every command 0.15 s.)"""
    labels = np.arange(num_nodes)
    a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
    while True:
        root_a, root_b = labels[a], labels[b]
        across = root_a != root_b
        if not across.any():
            return labels
        a, b, root_a, root_b = a[across], b[across], root_a[across], root_b[across]
        np.minimum.at(labels, np.maximum(root_a, root_b), np.minimum(root_a, root_b))
        while True:
            parent = labels[labels]
            if np.array_equal(parent, labels):
                break
            labels = parent


def build_tracks(num_keypoints: np.ndarray, pair_images: np.ndarray,
                 pair_matches: list[np.ndarray]) -> Tracks:
    """Tracks from the inlier matches ``pair_matches[k]`` (L, 2) of image pair
    ``pair_images[k] = (i, j)``; ``num_keypoints[i]`` is the keypoint count of image i."""
    offsets = np.concatenate([[0], np.cumsum(num_keypoints)]).astype(np.int64)
    num_nodes = int(offsets[-1])
    node_image = np.repeat(np.arange(len(num_keypoints)), num_keypoints)
    if pair_matches:
        a = np.concatenate([offsets[i] + m[:, 0] for (i, _), m in zip(pair_images, pair_matches)])
        b = np.concatenate([offsets[j] + m[:, 1] for (_, j), m in zip(pair_images, pair_matches)])
    else:
        a = b = np.zeros(0, np.int64)
    component = connected_components(num_nodes, a, b)
    degree = np.bincount(np.r_[a, b], minlength=num_nodes)

    # Keep matched nodes; per (component, image) keep the node of highest degree.
    nodes = np.flatnonzero(degree > 0)
    order = np.lexsort((nodes, -degree[nodes], node_image[nodes], component[nodes]))
    nodes = nodes[order]
    comp, img = component[nodes], node_image[nodes]
    first = np.ones(len(nodes), dtype=bool)
    first[1:] = (comp[1:] != comp[:-1]) | (img[1:] != img[:-1])
    nodes, comp = nodes[first], comp[first]
    # Components left with a single image are not tracks.
    sizes = np.bincount(comp, minlength=component.max(initial=0) + 1)
    nodes, comp = nodes[sizes[comp] >= 2], comp[sizes[comp] >= 2]
    # Renumber tracks 0..T-1 in order of their first node, so ids are deterministic.
    _, track = np.unique(comp, return_inverse=True)
    elem_image = node_image[nodes]
    elem_kp = nodes - offsets[elem_image]
    track_start = np.searchsorted(track, np.arange(track.max(initial=-1) + 2))
    return Tracks(track.astype(np.int64), elem_image.astype(np.int64),
                  elem_kp.astype(np.int64), track_start.astype(np.int64))
