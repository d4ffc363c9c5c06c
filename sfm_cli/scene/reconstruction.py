"""The reconstruction: cameras, posed images and 3D points with their observations.

Points and observations are stored as flat arrays (structure of arrays) so that bundle
adjustment, filtering and statistics are vectorised:

    rec = Reconstruction(cameras={1: cam}, images={1: img0, 2: img1})
    rec.add_points(xyz, rgb, errors, obs_point, obs_image, obs_keypoint)
    rec.point3d_ids_of(1)        # (N,) ids into rec.point_ids per keypoint, -1 where none

Only registered (posed) images are held in ``images``. Point ids are stable integers
(``point_ids``); ``obs_point`` indexes rows of the point arrays, not ids.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def index_groups(keys: np.ndarray) -> dict[int, np.ndarray]:
    """Per distinct key, the indices of its entries in increasing order: one sort for a loop
    over the keys (a mask of every entry per key would grow as keys x entries)."""
    keys = np.asarray(keys)
    order = np.argsort(keys, kind="stable")
    ids, starts = np.unique(keys[order], return_index=True)
    return dict(zip(ids.tolist(), np.split(order, starts[1:])))


@dataclass
class Camera:
    """Intrinsics of one physical camera, in COLMAP's model names and parameter order."""

    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray  # float64, COLMAP order

    def __post_init__(self) -> None:
        self.params = np.asarray(self.params, dtype=np.float64)


@dataclass
class Image:
    """A posed image: world-to-camera rotation R and translation t, and all its keypoints."""

    image_id: int
    name: str
    camera_id: int
    R: np.ndarray  # (3, 3) world-to-camera
    t: np.ndarray  # (3,)
    keypoints: np.ndarray  # (N, 2) float64 pixels, COLMAP convention

    def __post_init__(self) -> None:
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        self.keypoints = np.asarray(self.keypoints, dtype=np.float64).reshape(-1, 2)

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


def _empty(shape: tuple[int, ...], dtype: type) -> np.ndarray:
    return np.zeros(shape, dtype=dtype)


@dataclass
class Reconstruction:
    cameras: dict[int, Camera] = field(default_factory=dict)
    images: dict[int, Image] = field(default_factory=dict)
    point_ids: np.ndarray = field(default_factory=lambda: _empty((0,), np.int64))
    xyz: np.ndarray = field(default_factory=lambda: _empty((0, 3), np.float64))
    rgb: np.ndarray = field(default_factory=lambda: _empty((0, 3), np.uint8))
    errors: np.ndarray = field(default_factory=lambda: _empty((0,), np.float64))
    obs_point: np.ndarray = field(default_factory=lambda: _empty((0,), np.int64))
    obs_image: np.ndarray = field(default_factory=lambda: _empty((0,), np.int64))
    obs_keypoint: np.ndarray = field(default_factory=lambda: _empty((0,), np.int64))

    @property
    def num_points(self) -> int:
        return len(self.point_ids)

    @property
    def num_observations(self) -> int:
        return len(self.obs_point)

    def mean_track_length(self) -> float:
        return self.num_observations / self.num_points if self.num_points else 0.0

    def track_lengths(self) -> np.ndarray:
        return np.bincount(self.obs_point, minlength=self.num_points)

    def add_points(
        self,
        xyz: np.ndarray,
        rgb: np.ndarray,
        errors: np.ndarray,
        obs_point: np.ndarray,
        obs_image: np.ndarray,
        obs_keypoint: np.ndarray,
    ) -> np.ndarray:
        """Append points; ``obs_point`` indexes the new points (0..len(xyz)-1). Returns new ids."""
        first_id = int(self.point_ids.max()) + 1 if self.num_points else 1
        new_ids = np.arange(first_id, first_id + len(xyz), dtype=np.int64)
        offset = self.num_points
        self.point_ids = np.concatenate([self.point_ids, new_ids])
        self.xyz = np.concatenate([self.xyz, np.asarray(xyz, np.float64).reshape(-1, 3)])
        self.rgb = np.concatenate([self.rgb, np.asarray(rgb, np.uint8).reshape(-1, 3)])
        self.errors = np.concatenate([self.errors, np.asarray(errors, np.float64).reshape(-1)])
        self.obs_point = np.concatenate([self.obs_point, np.asarray(obs_point, np.int64) + offset])
        self.obs_image = np.concatenate([self.obs_image, np.asarray(obs_image, np.int64)])
        self.obs_keypoint = np.concatenate([self.obs_keypoint, np.asarray(obs_keypoint, np.int64)])
        return new_ids

    def keep_points(self, keep: np.ndarray) -> None:
        """Drop points where ``keep`` is False, with their observations."""
        new_row = np.cumsum(keep) - 1
        obs_keep = keep[self.obs_point]
        self.point_ids = self.point_ids[keep]
        self.xyz = self.xyz[keep]
        self.rgb = self.rgb[keep]
        self.errors = self.errors[keep]
        self.obs_point = new_row[self.obs_point[obs_keep]]
        self.obs_image = self.obs_image[obs_keep]
        self.obs_keypoint = self.obs_keypoint[obs_keep]

    def observations_by_image(self) -> dict[int, np.ndarray]:
        """Per image id, the indices of its observations (see :func:`index_groups`)."""
        return index_groups(self.obs_image)

    def point3d_ids_of(self, image_id: int, obs: np.ndarray | None = None) -> np.ndarray:
        """Per keypoint of the image, the id of the 3D point it observes, or -1; ``obs``: the
        image's observations if known (``observations_by_image``)."""
        ids = np.full(len(self.images[image_id].keypoints), -1, dtype=np.int64)
        sel = np.flatnonzero(self.obs_image == image_id) if obs is None else obs
        ids[self.obs_keypoint[sel]] = self.point_ids[self.obs_point[sel]]
        return ids
