"""What the mapper knows before any pose: images, camera priors, verified pairs and tracks.

Loaded from ``features.h5`` and ``matches.h5``; images are indexed 0..I-1 in sorted name
order, and written to models with ``image_id = index + 1`` so ids are stable across stages.

    graph = load_correspondence_graph(ws)
    graph.pairs[0].images, graph.pairs[0].inliers     # (i, j), (L, 2) keypoint indices
    graphs = GraphCache()                             # a caller running several stages
    load_correspondence_graph(ws, graphs) is load_correspondence_graph(ws, graphs)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SfmError
from ..geometry import camera_models
from ..io.features import read_features
from ..io.matches import read_matches
from ..workspace import Workspace
from .reconstruction import Camera
from .tracks import Tracks, build_tracks
from .view_graph import find_inconsistent_pairs, normalized_inliers


@dataclass
class VerifiedPair:
    images: tuple[int, int]
    inliers: np.ndarray  # (L, 2) keypoint indices into images[0], images[1]
    config: str
    num_h_inliers: int
    median_tri_angle_deg: float
    R: np.ndarray  # relative pose x_cam1 = R x_cam0 + t (t unit), NaN where unknown
    t: np.ndarray


@dataclass(frozen=True)
class ViewGraphReport:
    """What the view graph filter did (see ``scene.view_graph``), for the reports."""

    max_rotation_error: float
    verified: int                   # the verified pairs of matches.h5, before the filter
    focal_scale: float              # the prior's focal scale that explains the most matches
    rejected: list[dict[str, Any]]  # per dropped pair: images, inliers, residual_deg

    def as_dict(self) -> dict[str, Any]:
        return {"max_rotation_error_deg": self.max_rotation_error,
                "verified_pairs": self.verified, "rejected_pairs": len(self.rejected),
                "prior_focal_scale": self.focal_scale, "rejected": self.rejected}


@dataclass
class CorrespondenceGraph:
    names: list[str]
    image_camera: np.ndarray          # (I,) camera id of each image
    keypoints: list[np.ndarray]       # per image (N, 2) pixels
    colors: list[np.ndarray]          # per image (N, 3) uint8
    cameras: dict[int, Camera]        # priors
    known_intrinsics: dict[int, bool]  # camera id -> K was given by the user
    pairs: list[VerifiedPair]
    tracks: Tracks
    view_graph: ViewGraphReport  # the pairs dropped as wrong two-view geometries

    @property
    def num_images(self) -> int:
        return len(self.names)

    def image_id(self, index: int) -> int:
        return index + 1


def _file_identity(path: Path) -> tuple[str, int, int, int]:
    st = path.stat()
    return str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns


class GraphCache:
    """The last graph loaded, for a caller that runs several stages: `sfm run` loads the same
    graph in four stages, and reads it once. Keyed by both files' identity (a rewritten file
    has a new inode or mtime); the graph is never modified."""

    def __init__(self) -> None:
        self._last: tuple[tuple, CorrespondenceGraph] | None = None

    def load(self, ws: Workspace, key: tuple, max_rotation_error: float) -> CorrespondenceGraph:
        if self._last is None or self._last[0] != key:
            self._last = None  # the old graph's memory is free before the new one is read
            self._last = key, _read_correspondence_graph(ws, max_rotation_error)
        return self._last[1]


def load_correspondence_graph(ws: Workspace, cache: GraphCache | None = None,
                              max_rotation_error: float = 0.0) -> CorrespondenceGraph:
    """The graph of the workspace's features.h5 and matches.h5, without the pairs whose
    relative rotation disagrees with the view graph's loops by more than
    ``max_rotation_error`` deg (0: every verified pair); with a cache, the same object again
    while neither file nor the threshold changed."""
    key = (_file_identity(ws.require(ws.features_path, "detect")),
           _file_identity(ws.require(ws.matches_path, "match")), max_rotation_error)
    if cache is None:
        return _read_correspondence_graph(ws, max_rotation_error)
    return cache.load(ws, key, max_rotation_error)


def _read_correspondence_graph(ws: Workspace, max_rotation_error: float
                               ) -> CorrespondenceGraph:
    features = read_features(ws.features_path, descriptors=False)  # the graph needs none
    matches = read_matches(ws.matches_path)
    names = sorted(features.images)
    index = {name: i for i, name in enumerate(names)}
    cameras = {cid: Camera(cid, c.model, c.width, c.height, np.asarray(c.params, np.float64))
               for cid, c in features.cameras.items()}
    known = {cid: bool(c.known) for cid, c in features.cameras.items()}
    image_camera = np.array([features.images[n].camera_id for n in names], dtype=np.int64)
    keypoints = [np.asarray(features.images[n].keypoints[:, :2], np.float64) for n in names]
    colors = [np.asarray(features.images[n].colors, np.uint8) for n in names]

    pairs = []
    for (n0, n1), m in sorted(matches.items()):
        if n0 not in index or n1 not in index:
            raise SfmError(f"{ws.matches_path}: pair {n0} {n1} names an image missing from "
                           f"{ws.features_path}: run `sfm match` again")
        if m.model == "none":  # the match stage's verdict: too few inliers
            continue
        pairs.append(VerifiedPair((index[n0], index[n1]), np.asarray(m.inliers, np.int64),
                                  m.config, int(m.num_h_inliers),
                                  float(m.median_tri_angle_deg),
                                  np.asarray(m.R, np.float64), np.asarray(m.t, np.float64)))
    pairs, view_graph = _drop_inconsistent_pairs(pairs, names, keypoints, cameras, known,
                                                 image_camera, max_rotation_error)
    tracks = build_tracks(np.array([len(k) for k in keypoints], np.int64),
                          np.array([p.images for p in pairs], np.int64).reshape(-1, 2),
                          [p.inliers for p in pairs])
    graph = CorrespondenceGraph(names, image_camera, keypoints, colors, cameras, known,
                                pairs, tracks, view_graph)
    _freeze(graph)
    return graph


def _drop_inconsistent_pairs(pairs: list[VerifiedPair], names: list[str],
                             keypoints: list[np.ndarray], cameras: dict[int, Camera],
                             known: dict[int, bool], image_camera: np.ndarray,
                             max_rotation_error: float
                             ) -> tuple[list[VerifiedPair], ViewGraphReport]:
    """The pairs the view graph keeps (see ``scene.view_graph``), and what it dropped."""
    images = np.array([p.images for p in pairs], np.int64).reshape(-1, 2)
    prior_camera = np.array([-1 if known[int(c)] else int(c) for c in image_camera], np.int64)
    points = (normalized_inliers(keypoints, cameras, image_camera, images,
                                 [p.inliers for p in pairs]) if max_rotation_error > 0 else [])
    focal = {cid: camera_models.focal_length(c.model, c.params) for cid, c in cameras.items()}
    pair_focals = np.array([np.sqrt(focal[int(image_camera[i])] * focal[int(image_camera[j])])
                            for i, j in images], np.float64)
    verdict = find_inconsistent_pairs(
        images, np.array([p.R for p in pairs]).reshape(-1, 3, 3),
        np.array([len(p.inliers) for p in pairs], np.float64), points, pair_focals,
        prior_camera, len(names), max_rotation_error)
    rejected = [{"images": [names[p.images[0]], names[p.images[1]]],
                 "inliers": len(p.inliers), "residual_deg": float(r)}
                for p, keep, r in zip(pairs, verdict.kept, verdict.residual_deg) if not keep]
    kept = [p for p, keep in zip(pairs, verdict.kept) if keep]
    return kept, ViewGraphReport(max_rotation_error, len(pairs), verdict.focal_scale, rejected)


def _freeze(value: object) -> None:
    """Make every array of the graph read-only: a cache shares it between stages."""
    if isinstance(value, np.ndarray):
        value.setflags(write=False)
    elif isinstance(value, (list, tuple)):
        for item in value:
            _freeze(item)
    elif isinstance(value, dict):
        for item in value.values():
            _freeze(item)
    elif hasattr(value, "__dataclass_fields__"):
        for name in value.__dataclass_fields__:
            _freeze(getattr(value, name))
