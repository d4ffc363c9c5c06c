"""The incremental mapper: the steps of incremental SfM, each a method named after it.

The loop that sequences the steps lives in ``incremental_pipeline``; the mapper holds the
state they share. Points are tracks of the correspondence graph: a track is triangulated or
not, and its elements in registered images are its observations unless they were rejected
as outliers.

    mapper = IncrementalMapper(graph, options, ba_options)
    for i, j in mapper.find_initial_pairs():
        if mapper.register_initial_pair(i, j):
            break
    for image in mapper.find_next_images():
        if mapper.register_next_image(image):
            mapper.triangulate_image(image)
            mapper.adjust_local_bundle(image)
    mapper.adjust_global_bundle()
    rec = mapper.to_reconstruction()
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..geometry import camera_models
from ..geometry.absolute_pose import (
    estimate_pose_and_focal_ransac,
    estimate_pose_ransac,
    refine_pose,
)
from ..geometry.bundle_adjustment import (
    BAOptions,
    BAProblem,
    bundle_adjust,
    intrinsics_step_and_std,
)
from ..geometry.rotation import rotation_angle_deg
from ..geometry.similarity import robust_align
from ..geometry.triangulation import (
    max_triangulation_angle,
    point_depths,
    refine_points,
    triangulate_dlt,
)
from ..geometry.two_view import (
    essential_from_pose,
    estimate_essential,
    pose_from_essential,
    prefer_homography_pose,
    sampson_error,
)
from ..options import BundleAdjustOptions, MapperOptions
from ..scene.correspondence_graph import CorrespondenceGraph, VerifiedPair
from ..scene.reconstruction import Camera, Image, Reconstruction, index_groups
from ..scene.view_graph import RECHECK_MAX_ERROR_PX, RECHECK_MIN_FRACTION

# A local adjustment only polishes a neighbourhood that the next global one revisits; as in
# COLMAP, a few iterations give most of its benefit (measured in docs/DECISIONS.md).
LOCAL_BA_MAX_ITERATIONS = 25
LOCAL_BA_FUNCTION_TOLERANCE = 1e-3
GLOBAL_BA_FUNCTION_TOLERANCE = 1e-6

# A model of up to this many images is still finding its shape: every registration adjusts
# it globally, whatever global_ba_growth says.
GLOBAL_BA_EVERY_IMAGE_UP_TO = 5

# Intrinsics are refined once this many images are registered: a two-view model
# determines a focal length poorly.
MIN_IMAGES_TO_REFINE_INTRINSICS = 3

# A prior's principal point is refined only when the data would move it by this many of its
# standard deviations: below that the move is noise (see select_principal_points).
PRINCIPAL_POINT_MIN_SIGNIFICANCE = 3.0

# An initial pair's triangulation angle helps up to this many degrees; beyond, matches, not
# geometry, limit the accuracy, so a wider pair scores no better.
INITIAL_PAIR_MAX_USEFUL_ANGLE_DEG = 15.0

# Triangulation rounds: a point with a large error loses its worst element and is
# triangulated again from the rest, up to twice.
TRIANGULATION_ROUNDS = 3

# Levels of the visibility pyramid (COLMAP's) that scores the next images: grids of 2 x 2 up
# to 64 x 64 cells, so that the finest level still tells a spread from a cluster.
VISIBILITY_PYRAMID_LEVELS = 6

# A weak PnP pose is trusted when it agrees with a verified two-view pose this well: the
# rotation within 2 deg and the baseline's direction (known only up to scale) within 10 deg.
TWO_VIEW_MAX_ROTATION_DEG = 2.0
TWO_VIEW_MAX_DIRECTION_DEG = 10.0

# Two models merge through at least this many shared points, of which at least this
# fraction (and this many) fit the similarity: fewer could agree by coincidence.
MERGE_MIN_COMMON_POINTS = 10
MERGE_MIN_INLIER_RATIO = 0.5
# Failing that, through the images both registered: at least two, each giving the same
# rotation between the models within this many degrees, and their centres fitting the
# similarity within this fraction of their spread.
MERGE_MAX_IMAGE_ROTATION_DEG = 5.0
MERGE_MAX_IMAGE_CENTER_ERROR = 0.05


@dataclass(frozen=True)
class PointFilter:
    """What an observation and a point need to stay in the model."""

    max_reproj_error: float  # px: observations with a larger error are rejected
    min_tri_angle: float     # deg: points with a smaller triangulation angle are dropped

    @staticmethod
    def of(options: MapperOptions) -> PointFilter:
        """The mapper's own thresholds, those of the incremental steps."""
        return PointFilter(options.max_reproj_error, options.min_tri_angle)


@dataclass(frozen=True, eq=False)
class AdjustmentConfig:
    """What a bundle adjustment moves (COLMAP's BundleAdjustmentConfig); the rest is held.

    Which intrinsics of a refined camera move is the bundle options' choice; a camera whose
    K is known is held unless they say to refine known intrinsics too."""

    free_images: np.ndarray          # (I,) bool: the poses that move
    refine_intrinsics: bool = False  # the cameras' intrinsics move
    focal_only: bool = False         # of them, only the focal length
    fixed_points: bool = False       # the points are held (the poses fit to them)
    # Cameras whose principal point moves besides the mapper's principal_point_cameras.
    principal_point_cameras: frozenset[int] = frozenset()


@dataclass
class MapperStats:
    """Counts and bundle adjustment summaries, for the stage reports."""

    initial_pair: tuple[str, str] | None = None
    pnp_failures: dict[str, int] = field(default_factory=dict)
    confirmed_registrations: list[str] = field(default_factory=list)
    # image -> the scale of its own camera's prior focal that PnP chose (when not 1)
    focal_scales: dict[str, float] = field(default_factory=dict)
    merged_models: int = 0
    local_ba: int = 0
    global_ba: list[dict[str, Any]] = field(default_factory=list)


def concat_ranges(starts: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """The integers of every range [starts[k], stops[k]), concatenated in order."""
    lengths = np.asarray(stops, np.int64) - starts
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    return np.repeat(starts - np.cumsum(lengths) + lengths, lengths) + np.arange(total)


class IncrementalMapper:
    def __init__(self, graph: CorrespondenceGraph, options: MapperOptions,
                 ba_options: BundleAdjustOptions, allowed_images: np.ndarray | None = None,
                 point_filter: PointFilter | None = None):
        self.graph = graph
        self.options = options
        self.ba_options = ba_options
        self.point_filter = point_filter or PointFilter.of(options)
        n = graph.num_images
        self.allowed = np.ones(n, bool) if allowed_images is None else allowed_images.copy()
        self.registered = np.zeros(n, dtype=bool)
        self.R = np.tile(np.eye(3), (n, 1, 1))
        self.t = np.zeros((n, 3))
        self.cameras = {cid: Camera(c.camera_id, c.model, c.width, c.height, c.params.copy())
                        for cid, c in graph.cameras.items()}
        tr = graph.tracks
        # The elements of each image, as the track table holds those of each track: a step
        # about one image (or its neighbours) reads only theirs, so that the cost of a
        # registration does not grow with the model.
        self.image_elems = np.argsort(tr.elem_image, kind="stable")
        self.image_elem_start = np.searchsorted(tr.elem_image[self.image_elems],
                                                np.arange(n + 1))
        self.elem_xy = np.zeros((len(tr.elem_kp), 2))
        for i in range(n):
            sel = self.elems_of_images(i)
            self.elem_xy[sel] = graph.keypoints[i][tr.elem_kp[sel]]
        self.elem_camera = graph.image_camera[tr.elem_image]
        self.camera_elems = index_groups(self.elem_camera)  # a camera without any: absent
        # The images each image shares a verified pair with (find_next_images' frontier).
        ij = np.array([p.images for p in graph.pairs], np.int64).reshape(-1, 2)
        ends = np.r_[ij, ij[:, ::-1]]
        ends = ends[np.argsort(ends[:, 0], kind="stable")]
        self.neighbours = ends[:, 1]
        self.neighbour_start = np.searchsorted(ends[:, 0], np.arange(n + 1))
        self.elem_valid = np.ones(len(tr.elem_kp), dtype=bool)
        self.xyz = np.zeros((tr.num_tracks, 3))
        self.triangulated = np.zeros(tr.num_tracks, dtype=bool)
        self.gauge: tuple[int, int] | None = None
        # cameras whose principal point is refined with the focal (see select_principal_points)
        self.principal_point_cameras: set[int] = set()
        self.num_reg_at_last_global_ba = 0
        self.stats = MapperStats()
        self._normalize_elements()

    # --- state helpers --------------------------------------------------------------------
    def _normalize_elements(self, cameras: list[int] | None = None) -> None:
        """Normalised (undistorted) coordinates of the elements of ``cameras`` (default: every
        camera) under their current intrinsics."""
        if cameras is None:
            self.elem_y = np.zeros_like(self.elem_xy)
        for cid in self.cameras if cameras is None else cameras:
            cam = self.cameras[cid]
            sel = self.camera_elems.get(cid, ())
            if len(sel):
                self.elem_y[sel] = camera_models.pixel_to_normalized(
                    cam.model, cam.params, self.elem_xy[sel])

    def _scale_focal(self, camera: int, scale: float) -> None:
        """Multiply a camera's focal length(s) by ``scale`` and renormalise its elements."""
        cam = self.cameras[camera]
        cam.params = np.asarray(cam.params, np.float64).copy()
        cam.params[list(camera_models.focal_indices(cam.model))] *= scale
        self._normalize_elements([camera])

    def observations(self) -> np.ndarray:
        """Indices of the elements that are observations of triangulated points."""
        tr = self.graph.tracks
        return np.flatnonzero(self.triangulated[tr.elem_track] & self.registered[tr.elem_image]
                              & self.elem_valid)

    def _observations_among(self, elems: np.ndarray) -> np.ndarray:
        """Of the elements ``elems``, those that are observations (in their order)."""
        tr = self.graph.tracks
        return elems[self.triangulated[tr.elem_track[elems]]
                     & self.registered[tr.elem_image[elems]] & self.elem_valid[elems]]

    def elems_of_images(self, images: np.ndarray | int) -> np.ndarray:
        """The elements of the given images, in increasing order per image."""
        images = np.atleast_1d(images)
        return self.image_elems[concat_ranges(self.image_elem_start[images],
                                              self.image_elem_start[images + 1])]

    def elems_of_tracks(self, tracks: np.ndarray) -> np.ndarray:
        """The elements of the given tracks (increasing when the tracks are)."""
        start = self.graph.tracks.track_start
        tracks = np.asarray(tracks, np.int64)
        return concat_ranges(start[tracks], start[tracks + 1])

    def reprojection_errors(self, elems: np.ndarray) -> np.ndarray:
        """Pixel reprojection error of the given elements (their tracks must have xyz)."""
        tr = self.graph.tracks
        img = tr.elem_image[elems]
        Xc = np.einsum("mij,mj->mi", self.R[img], self.xyz[tr.elem_track[elems]]) + self.t[img]
        err = np.full(len(elems), np.inf)
        front = Xc[:, 2] > 1e-9
        # Grouped by camera with one sort: with a camera per image, a mask of every element
        # per camera would cost cameras x elements per call.
        for cid, group in index_groups(self.elem_camera[elems]).items():
            cam = self.cameras[cid]
            sel = group[front[group]]
            if len(sel):
                uv = camera_models.project(cam.model, cam.params, Xc[sel])
                err[sel] = np.linalg.norm(uv - self.elem_xy[elems[sel]], axis=1)
        return err

    def focal(self, image: int) -> float:
        cam = self.cameras[int(self.graph.image_camera[image])]
        return float(camera_models.focal_length(cam.model, cam.params))

    def principal_point(self, camera: int) -> list[float]:
        cam = self.cameras[camera]
        return [float(cam.params[k]) for k in camera_models.principal_point_indices(cam.model)]

    def centers(self) -> np.ndarray:
        return -np.einsum("nji,nj->ni", self.R, self.t)

    @property
    def num_registered(self) -> int:
        return int(self.registered.sum())

    @property
    def num_triangulated(self) -> int:
        return int(self.triangulated.sum())

    def num_visible_points(self, images: list[int] | np.ndarray) -> np.ndarray:
        """Per image, how many triangulated points it observes (registered or not); counted
        for ``images`` only, 0 for the others."""
        tr = self.graph.tracks
        elems = self.elems_of_images(np.asarray(images, np.int64))
        seen = elems[self.triangulated[tr.elem_track[elems]] & self.elem_valid[elems]]
        return np.bincount(tr.elem_image[seen], minlength=self.graph.num_images)

    # --- initial pair ---------------------------------------------------------------------
    def find_initial_pairs(self) -> list[tuple[int, int]]:
        """Candidate initial pairs, best first: many inliers, enough triangulation angle,
        calibrated cameras preferred. Pairs a homography explains come last, and only with a
        measured angle of at least ``init_min_tri_angle``."""
        o = self.options
        candidates = []
        for p in self.graph.pairs:
            i, j = p.images
            if not (self.allowed[i] and self.allowed[j]) or self.registered[[i, j]].any():
                continue
            n = len(p.inliers)
            if n < o.init_min_inliers:
                continue
            angle = p.median_tri_angle_deg
            # H-dominant: a plane seen with a baseline, or a pure rotation (a panorama). As in
            # COLMAP (which takes planar pairs' pose from H and gates every initial pair by
            # its triangulation angle), a planar pair may start the model, so that a planar
            # scene reconstructs; a pure rotation has an angle of ~0 deg (NaN when no point
            # was in front) and stays out. Planar pairs are tried after all others.
            planar = p.num_h_inliers > o.init_max_h_ratio * n
            if planar and not np.isfinite(angle):
                continue
            if np.isfinite(angle) and angle < o.init_min_tri_angle:
                continue
            calibrated = all(self.graph.known_intrinsics[int(self.graph.image_camera[k])]
                             for k in (i, j))
            quality = n * min(angle if np.isfinite(angle) else o.init_min_tri_angle,
                              INITIAL_PAIR_MAX_USEFUL_ANGLE_DEG)
            candidates.append((planar, not calibrated, -quality, i, j))
        return [(i, j) for *_, i, j in sorted(candidates)]

    def register_initial_pair(self, i: int, j: int) -> bool:
        """E-RANSAC, the cheirality test among the four poses, two-view triangulation and
        two-view bundle adjustment. Leaves the mapper unchanged when the pair fails."""
        pair = next(p for p in self.graph.pairs if p.images == (i, j))
        tr = self.graph.tracks
        # The normalised coordinates of the matched keypoints, through the element table.
        y0 = self._normalized_keypoints(i, pair.inliers[:, 0])
        y1 = self._normalized_keypoints(j, pair.inliers[:, 1])
        threshold = self.options.abs_pose_max_error / 2 / np.sqrt(self.focal(i) * self.focal(j))
        E, inliers = estimate_essential(y0, y1, threshold, seed=self.options.seed)
        if E is None or inliers.sum() < self.options.init_min_inliers:
            return False
        R, t, in_front = pose_from_essential(E, y0[inliers], y1[inliers])
        # A plane allows two essential matrices and RANSAC may return the wrong one: a
        # homography's decompositions then fit more points (see prefer_homography_pose).
        R, t, in_front = prefer_homography_pose(R, t, in_front, y0[inliers], y1[inliers],
                                                threshold, seed=self.options.seed + 1)
        if in_front.sum() < self.options.init_min_inliers:
            return False
        self.R[i], self.t[i] = np.eye(3), np.zeros(3)
        self.R[j], self.t[j] = R, t
        self.registered[[i, j]] = True
        self.gauge = (i, j)
        self.triangulate_tracks(np.flatnonzero(self._tracks_in_images([i, j])))
        self.adjust_global_bundle(strict=True)
        ok = self.triangulated.sum() >= self.options.init_min_inliers // 2
        if ok:
            angles = self._track_angles(np.flatnonzero(self.triangulated))
            ok = np.median(angles) >= self.options.init_min_tri_angle / 2
        if not ok:
            self.registered[[i, j]] = False
            self.triangulated[:] = False
            self.elem_valid[np.isin(tr.elem_image, [i, j])] = True
            self.gauge = None
            return False
        self.stats.initial_pair = (self.graph.names[i], self.graph.names[j])
        return True

    def _normalized_keypoints(self, image: int, kps: np.ndarray) -> np.ndarray:
        cam = self.cameras[int(self.graph.image_camera[image])]
        return camera_models.pixel_to_normalized(cam.model, cam.params,
                                                 self.graph.keypoints[image][kps])

    def _tracks_in_images(self, images: list[int]) -> np.ndarray:
        """Per track, whether it has at least two valid elements among ``images``."""
        tr = self.graph.tracks
        sel = np.isin(tr.elem_image, images) & self.elem_valid
        return np.bincount(tr.elem_track[sel], minlength=tr.num_tracks) >= 2

    # --- triangulation --------------------------------------------------------------------
    def triangulate_tracks(self, tracks: np.ndarray) -> int:
        """Triangulate the given (untriangulated) tracks from their valid elements in
        registered images: DLT, refinement, then the depth, error and angle checks. The worst
        element of a point with a large error is rejected and the point re-triangulated, up
        to twice."""
        tr = self.graph.tracks
        limits = self.point_filter
        tracks = np.unique(tracks)
        candidates = self.elems_of_tracks(tracks[~self.triangulated[tracks]])
        candidates = candidates[self.registered[tr.elem_image[candidates]]]
        for _ in range(TRIANGULATION_ROUNDS):
            elems = candidates[self.elem_valid[candidates]]
            _, local, counts = np.unique(tr.elem_track[elems], return_inverse=True,
                                         return_counts=True)
            elems = elems[counts[local] >= 2]
            if len(elems) == 0:
                return 0
            track_ids, local = np.unique(tr.elem_track[elems], return_inverse=True)
            img = tr.elem_image[elems]
            X = triangulate_dlt(local, self.R[img], self.t[img], self.elem_y[elems],
                                len(track_ids))
            X = refine_points(X, local, self.R[img], self.t[img], self.elem_y[elems])
            self.xyz[track_ids] = X
            err = self.reprojection_errors(elems)
            bad = ~(err <= limits.max_reproj_error)
            if not bad.any():
                break
            # One wrong element spoils the whole point: reject only the worst of each point
            # and triangulate again from the rest.
            order = np.lexsort((-np.where(bad, err, -1.0), local))
            worst = order[np.r_[True, local[order][1:] != local[order][:-1]]]
            self.elem_valid[elems[worst[bad[worst]]]] = False
        depth_ok = point_depths(X, local, self.R[img], self.t[img]) > 0
        all_front = np.bincount(local, weights=~depth_ok, minlength=len(track_ids)) == 0
        angle = max_triangulation_angle(X, local, self.centers()[img])
        good = all_front & (angle >= limits.min_tri_angle)
        err = self.reprojection_errors(elems)
        good &= np.bincount(local, weights=err > limits.max_reproj_error,
                            minlength=len(track_ids)) == 0
        self.triangulated[track_ids[good]] = True
        return int(good.sum())

    def triangulate_image(self, image: int) -> int:
        """Continue the triangulated tracks seen by a new image (keeping its observations
        that reproject well) and triangulate the tracks it makes triangulable."""
        tr = self.graph.tracks
        mine = self.elems_of_images(image)
        mine = mine[self.elem_valid[mine]]
        cont = mine[self.triangulated[tr.elem_track[mine]]]
        err = self.reprojection_errors(cont)
        self.elem_valid[cont[err > self.point_filter.max_reproj_error]] = False
        new_tracks = tr.elem_track[mine[~self.triangulated[tr.elem_track[mine]]]]
        return self.triangulate_tracks(new_tracks)

    def retriangulate(self) -> int:
        """Try again every track with two registered views that is not triangulated yet."""
        tr = self.graph.tracks
        sel = self.registered[tr.elem_image] & self.elem_valid & ~self.triangulated[tr.elem_track]
        counts = np.bincount(tr.elem_track[sel], minlength=tr.num_tracks)
        return self.triangulate_tracks(np.flatnonzero(counts >= 2))

    def _track_angles(self, tracks: np.ndarray) -> np.ndarray:
        tr = self.graph.tracks
        obs = self._observations_among(self.elems_of_tracks(tracks))
        track_ids, local = np.unique(tr.elem_track[obs], return_inverse=True)
        angles = np.zeros(len(tracks))
        a = max_triangulation_angle(self.xyz[track_ids], local,
                                    self.centers()[tr.elem_image[obs]])
        angles[np.searchsorted(tracks, track_ids)] = a
        return angles

    # --- next images ----------------------------------------------------------------------
    def frontier(self) -> np.ndarray:
        """The unregistered images (allowed to join) that share a verified pair with a
        registered one: the only ones whose view of the model a registration can change."""
        reg = np.flatnonzero(self.registered)
        near = self.neighbours[concat_ranges(self.neighbour_start[reg],
                                             self.neighbour_start[reg + 1])]
        near = np.unique(near)
        return near[~self.registered[near] & self.allowed[near]]

    def find_next_images(self) -> list[int]:
        """Unregistered images of the frontier by a score of how many triangulated points
        they see and how well these spread over the image (COLMAP's visibility pyramid),
        best first. (An image linked to the model only through other unregistered images is
        left for later: it is in the frontier once one of them registers.)"""
        tr = self.graph.tracks
        elems = self.elems_of_images(self.frontier())
        elems = elems[self.triangulated[tr.elem_track[elems]] & self.elem_valid[elems]]
        img = tr.elem_image[elems]
        xy = self.elem_xy[elems]
        cams = self.graph.cameras
        size = np.array([[cams[int(c)].width, cams[int(c)].height]
                         for c in self.graph.image_camera], np.float64)[img]
        counts = np.bincount(img, minlength=self.graph.num_images)
        score = np.zeros(self.graph.num_images)
        for level in range(1, VISIBILITY_PYRAMID_LEVELS + 1):
            cells = 2**level
            cx = np.clip((xy[:, 0] / size[:, 0] * cells).astype(np.int64), 0, cells - 1)
            cy = np.clip((xy[:, 1] / size[:, 1] * cells).astype(np.int64), 0, cells - 1)
            occupied = np.unique(img * cells * cells + cy * cells + cx)
            score += np.bincount(occupied // (cells * cells),
                                 minlength=self.graph.num_images) * cells
        # As few as a confirmed PnP needs (abs_pose_min_inliers_confirmed): across a weak
        # link of the view graph an image may see fewer points than a PnP alone needs.
        ok = counts >= min(self.options.abs_pose_min_inliers,
                           self.options.abs_pose_min_inliers_confirmed)
        order = np.lexsort((np.arange(len(score)), -score))
        return [int(i) for i in order if ok[i]]

    def register_next_image(self, image: int) -> bool:
        """PnP-RANSAC on the image's 2D-3D correspondences, then pose refinement."""
        tr = self.graph.tracks
        o = self.options
        elems = self.elems_of_images(image)
        elems = elems[self.elem_valid[elems] & self.triangulated[tr.elem_track[elems]]]
        X = self.xyz[tr.elem_track[elems]]
        f = self.focal(image)
        seed = o.seed + 7919 * (image + 1)
        cam = int(self.graph.image_camera[image])
        # The image's own camera, with only a prior focal: its focal length is searched with
        # the pose (a prior several times off makes PnP fail or register the view wrongly).
        own_prior = not self.graph.known_intrinsics[cam] and \
            not self.registered[self.graph.image_camera == cam].any()
        scale = 1.0  # of the focal length, for the camera if the image registers
        if own_prior:
            result = estimate_pose_and_focal_ransac(X, self.elem_y[elems],
                                                    o.abs_pose_max_error / f, seed)
            if result is not None:
                result, scale = result[:3], result[3]
        else:
            result = estimate_pose_ransac(X, self.elem_y[elems], o.abs_pose_max_error / f, seed)
        y, f = self.elem_y[elems] / scale, f * scale
        name = self.graph.names[image]
        if result is None:
            self.stats.pnp_failures[name] = self.stats.pnp_failures.get(name, 0) + 1
            return False
        R, t, inliers = result
        enough = inliers.sum() >= o.abs_pose_min_inliers
        if not enough and inliers.sum() >= o.abs_pose_min_inliers_confirmed:
            R, t = refine_pose(R, t, X[inliers], y[inliers], huber=1.0 / f)
            enough = self.confirmed_by_two_view(image, R, t)
            if enough:
                self.stats.confirmed_registrations.append(name)
        if not enough or inliers.mean() < o.abs_pose_min_inlier_ratio:
            self.stats.pnp_failures[name] = self.stats.pnp_failures.get(name, 0) + 1
            return False
        R, t = refine_pose(R, t, X[inliers], y[inliers], huber=1.0 / f)
        self.R[image], self.t[image] = R, t
        if own_prior:  # refine the focal with the pose
            if scale != 1.0:
                self._scale_focal(cam, scale)
                self.stats.focal_scales[name] = scale
            free = np.zeros(self.graph.num_images, bool)
            free[image] = True
            self._bundle_adjust(elems[inliers], AdjustmentConfig(
                free, refine_intrinsics=True, focal_only=True, fixed_points=True))
        self.registered[image] = True
        return True

    def confirmed_by_two_view(self, image: int, R: np.ndarray, t: np.ndarray) -> bool:
        """Whether a pose agrees with a verified pair with a registered image, by the pair's
        relative pose or by its matches (:meth:`_pose_fits_pair`): a weak PnP (few 2D-3D
        inliers across a weak link of the view graph) is trusted when two independent
        estimates agree."""
        C = -R.T @ t
        for p in self.graph.pairs:
            if image not in p.images or not np.isfinite(p.R).all():
                continue
            other = p.images[1] if p.images[0] == image else p.images[0]
            if not self.registered[other] or len(p.inliers) < self.options.abs_pose_min_inliers:
                continue
            # The pair's pose maps camera images[0] to images[1]: x1 = R_rel x0 + t_rel.
            if p.images[0] == image:
                R_rel_model = self.R[other] @ R.T
                baseline = R @ (self.centers()[other] - C)      # in the frame of image
                baseline_pair = -p.R.T @ p.t
            else:
                R_rel_model = R @ self.R[other].T
                baseline = self.R[other] @ (C - self.centers()[other])
                baseline_pair = -p.R.T @ p.t
            rot_deg = rotation_angle_deg(R_rel_model, p.R)
            cos_d = baseline @ baseline_pair / max(np.linalg.norm(baseline), 1e-300)
            dir_deg = np.degrees(np.arccos(np.clip(cos_d, -1, 1)))
            if rot_deg < TWO_VIEW_MAX_ROTATION_DEG and dir_deg < TWO_VIEW_MAX_DIRECTION_DEG:
                return True
            if self._pose_fits_pair(p, image, R, t):
                return True
        return False

    def _pose_fits_pair(self, pair: VerifiedPair, image: int, R: np.ndarray,
                        t: np.ndarray) -> bool:
        """Whether the epipolar geometry of ``image`` at (R, t) and the pair's other,
        registered image explains most of the pair's inliers. A narrow field of view fixes
        a pair's own rotation poorly (middlebury's dino, 11 deg: 13-23 deg off on pairs of 40
        inliers) while its matches still fit the true geometry."""
        i, j = pair.images
        R_i, t_i = (R, t) if i == image else (self.R[i], self.t[i])
        R_j, t_j = (R, t) if j == image else (self.R[j], self.t[j])
        R_rel = R_j @ R_i.T
        E = essential_from_pose(R_rel, t_j - R_rel @ t_i)
        y0 = self._normalized_keypoints(i, pair.inliers[:, 0])
        y1 = self._normalized_keypoints(j, pair.inliers[:, 1])
        threshold = RECHECK_MAX_ERROR_PX / np.sqrt(self.focal(i) * self.focal(j))
        return np.mean(sampson_error(E, y0, y1) <= threshold) >= RECHECK_MIN_FRACTION

    # --- bundle adjustment ----------------------------------------------------------------
    def adjust_local_bundle(self, image: int) -> dict[str, Any] | None:
        """Adjust the new image and its most connected registered neighbours, with the
        points they see; the other images observing those points stay fixed."""
        tr = self.graph.tracks
        mine = self._observations_among(self.elems_of_images(image))
        shared = self._observations_among(self.elems_of_tracks(np.unique(tr.elem_track[mine])))
        counts = np.bincount(tr.elem_image[shared], minlength=self.graph.num_images)
        counts[image] = 0
        neighbours = np.argsort(-counts, kind="stable")[: self.options.local_ba_images - 1]
        free = np.zeros(self.graph.num_images, bool)
        free[neighbours[counts[neighbours] > 0]] = True
        if self.gauge is not None:
            free[list(self.gauge)] = False
        free[image] = True  # the new image always moves
        seen = self._observations_among(self.elems_of_images(np.flatnonzero(free)))
        local_tracks = np.unique(tr.elem_track[seen])
        summary = self._bundle_adjust(self._observations_among(self.elems_of_tracks(local_tracks)),
                                      AdjustmentConfig(free),
                                      max_iterations=LOCAL_BA_MAX_ITERATIONS,
                                      function_tolerance=LOCAL_BA_FUNCTION_TOLERANCE)
        self.stats.local_ba += 1
        self.filter_observations(local_tracks)
        return summary

    def adjust_global_bundle(self, strict: bool = False) -> dict[str, Any] | None:
        """Adjust every registered image and point; intrinsics as the options say. While
        registering, the adjustment stops at the mapper's looser function tolerance (the
        next one revisits the model); a ``strict`` one (the final adjustment, the initial
        pair's) at GLOBAL_BA_FUNCTION_TOLERANCE."""
        refine_intrinsics = self.num_registered >= MIN_IMAGES_TO_REFINE_INTRINSICS
        # A principal point the data determine is freed as soon as they do: poses registered
        # under a wrong one are not all set right by the final adjustment (castle-P19 without
        # K: AUC@3 92.1 when it is freed only at the end, 96.5 when freed while registering).
        if not strict and refine_intrinsics and self.options.registration_principal_points \
                and self.ba_options.principal_point_max_std > 0:
            self.select_principal_points(self.ba_options.principal_point_max_std)
        config = AdjustmentConfig(self._free_for_global(), refine_intrinsics=refine_intrinsics)
        cameras = np.unique(self.graph.image_camera[self.registered])
        refines = config.refine_intrinsics and any(
            len(self._refined_params(int(c), config)) for c in cameras)
        # One that refines a prior's intrinsics stops at the loose tolerance only once they
        # have settled (BAOptions.settled_function_tolerance).
        loose = self.options.global_ba_function_tolerance
        tolerance = GLOBAL_BA_FUNCTION_TOLERANCE if strict or refines else loose
        summary = self._bundle_adjust(self.observations(), config,
                                      function_tolerance=tolerance,
                                      settled_function_tolerance=0.0 if strict else loose)
        self.num_reg_at_last_global_ba = self.num_registered
        if summary is not None:
            self.stats.global_ba.append(summary)
        self.filter_points()
        return summary

    def _free_for_global(self) -> np.ndarray:
        """The images a global adjustment moves: every registered one but the gauge's first."""
        free = self.registered.copy()
        if self.gauge is not None:
            free[self.gauge[0]] = False
        return free

    def select_principal_points(self, max_std: float) -> dict[str, Any]:
        """Choose the prior (not known) cameras whose principal point the next adjustments
        refine: those the data determine (both coordinates' standard deviation, points
        marginalised, at most ``max_std`` px) and would move by at least
        PRINCIPAL_POINT_MIN_SIGNIFICANCE of those standard deviations in one coordinate."""
        # A wide field of view over a deep scene pins the principal point down; a narrow one
        # cannot tell it from a rotation, and one at the image centre moves within its noise:
        # those two stay put (the measured deviations are in docs/DECISIONS.md).
        candidates = {c for c in self.cameras
                      if not self.graph.known_intrinsics[c]} - self.principal_point_cameras
        free = self._free_for_global()
        obs = self.observations()
        result: dict[str, Any] = {"max_std_px": max_std, "cameras": {}}
        if not candidates or len(obs) == 0:
            return result
        problem, _, _, cam_ids = self._ba_problem(obs, AdjustmentConfig(
            free, refine_intrinsics=True, principal_point_cameras=frozenset(candidates)))
        ba = self.ba_options
        steps, stds = intrinsics_step_and_std(problem, BAOptions(loss=ba.loss,
                                                                 loss_scale=ba.loss_scale))
        for c, refined, step, std in zip(cam_ids, problem.refine_params, steps, stds):
            if c not in candidates:
                continue
            pp = [list(refined).index(k)
                  for k in camera_models.principal_point_indices(self.cameras[c].model)]
            pp_std, pp_step = std[pp], step[pp]
            keep = bool(np.all(np.isfinite(pp_std)) and pp_std.max() <= max_std
                        and np.max(np.abs(pp_step) / pp_std) >= PRINCIPAL_POINT_MIN_SIGNIFICANCE)
            result["cameras"][c] = {"std_px": pp_std.tolist(), "step_px": pp_step.tolist(),
                                    "refined": keep}
            if keep:
                self.principal_point_cameras.add(c)
        return result

    def needs_global_bundle(self) -> bool:
        last = max(self.num_reg_at_last_global_ba, 1)
        return self.num_registered >= last * (1 + self.options.global_ba_growth) + 1 \
            or self.num_registered <= GLOBAL_BA_EVERY_IMAGE_UP_TO

    def _bundle_adjust(self, obs: np.ndarray, config: AdjustmentConfig,
                       max_iterations: int | None = None,
                       function_tolerance: float = GLOBAL_BA_FUNCTION_TOLERANCE,
                       settled_function_tolerance: float = 0.0) -> dict[str, Any] | None:
        """Adjust the observations ``obs`` as ``config`` says and take the result back."""
        if len(obs) == 0:
            return None
        problem, img_ids, trk_ids, cam_ids = self._ba_problem(obs, config)
        ba = self.ba_options
        summary = bundle_adjust(problem, BAOptions(
            loss=ba.loss, loss_scale=ba.loss_scale,
            max_iterations=min(max_iterations or ba.max_iterations, ba.max_iterations),
            function_tolerance=function_tolerance,
            settled_function_tolerance=settled_function_tolerance))
        self.R[img_ids], self.t[img_ids] = problem.R, problem.t
        self.xyz[trk_ids] = problem.points
        refined = [c for c, r in zip(cam_ids, problem.refine_params) if len(r)]
        if refined:
            for c, params in zip(cam_ids, problem.camera_params):
                self.cameras[c].params = np.asarray(params, np.float64)
            self._normalize_elements(refined)
        return summary.as_dict()

    def _refined_params(self, camera: int, config: AdjustmentConfig) -> np.ndarray:
        """Indices of the camera's parameters that an adjustment with ``config`` refines."""
        ba = self.ba_options
        known = self.graph.known_intrinsics[camera] and not ba.refine_intrinsics
        if not config.refine_intrinsics or known:
            return np.zeros(0, np.int64)
        model = self.cameras[camera].model
        pp_cameras = self.principal_point_cameras | config.principal_point_cameras
        idx = []
        if ba.refine_focal or config.focal_only:
            idx += list(camera_models.focal_indices(model))
        if (ba.refine_principal_point or camera in pp_cameras) and not config.focal_only:
            idx += list(camera_models.principal_point_indices(model))
        if ba.refine_distortion and not config.focal_only:
            idx += list(camera_models.distortion_indices(model))
        return np.array(sorted(idx), np.int64)

    def _ba_problem(self, obs: np.ndarray, config: AdjustmentConfig
                    ) -> tuple[BAProblem, np.ndarray, np.ndarray, list[int]]:
        """The adjustment of the observations ``obs`` as ``config`` says, with the image,
        track and camera ids of its images, points and cameras."""
        tr = self.graph.tracks
        free_images = config.free_images
        img_ids, obs_img = np.unique(tr.elem_image[obs], return_inverse=True)
        trk_ids, obs_pt = np.unique(tr.elem_track[obs], return_inverse=True)
        cam_ids = sorted({int(self.graph.image_camera[i]) for i in img_ids})
        cam_index = {c: k for k, c in enumerate(cam_ids)}
        refine_params = [self._refined_params(c, config) for c in cam_ids]
        fixed_scale_image, fixed_scale_coord = -1, 0
        if self.gauge is not None and free_images[self.gauge[1]] and \
                not free_images[self.gauge[0]] and self.gauge[1] in img_ids:
            fixed_scale_image = int(np.searchsorted(img_ids, self.gauge[1]))
            fixed_scale_coord = int(np.argmax(np.abs(self.t[self.gauge[1]])))
        problem = BAProblem(
            camera_models=[self.cameras[c].model for c in cam_ids],
            camera_params=[self.cameras[c].params.copy() for c in cam_ids],
            image_camera=np.array([cam_index[int(self.graph.image_camera[i])]
                                   for i in img_ids], np.int64),
            R=self.R[img_ids].copy(), t=self.t[img_ids].copy(),
            points=self.xyz[trk_ids].copy(),
            obs_image=obs_img, obs_point=obs_pt, obs_xy=self.elem_xy[obs],
            fixed_images=~free_images[img_ids],
            fixed_points=np.ones(len(trk_ids), bool) if config.fixed_points else None,
            refine_params=refine_params,
            fixed_scale_image=fixed_scale_image, fixed_scale_coord=fixed_scale_coord)
        return problem, img_ids, trk_ids, cam_ids

    # --- filtering ------------------------------------------------------------------------
    def filter_observations(self, tracks: np.ndarray) -> int:
        """Reject observations of the given tracks with a large reprojection error or behind
        the camera, then drop points left with < 2 views or too small an angle."""
        tr = self.graph.tracks
        tracks = np.asarray(tracks, np.int64)
        obs = self._observations_among(self.elems_of_tracks(tracks))
        err = self.reprojection_errors(obs)
        bad = ~(err <= self.point_filter.max_reproj_error)
        self.elem_valid[obs[bad]] = False
        obs = obs[~bad]
        counts = np.bincount(tr.elem_track[obs], minlength=tr.num_tracks)
        lost = np.asarray(tracks)[counts[tracks] < 2]
        self.triangulated[lost] = False
        keep = np.asarray(tracks)[counts[tracks] >= 2]
        angles = self._track_angles(keep) if len(keep) else np.zeros(0)
        self.triangulated[keep[angles < self.point_filter.min_tri_angle]] = False
        return int(bad.sum())

    def filter_points(self) -> int:
        """Filter the observations of every triangulated point (COLMAP's FilterPoints)."""
        return self.filter_observations(np.flatnonzero(self.triangulated))

    # --- merging -------------------------------------------------------------------------
    def merge_model(self, other: IncrementalMapper) -> bool:
        """Bring another model of the same graph into this one's frame and take its images
        and points: through the tracks both triangulated (a robust similarity on their 3D
        points), else through the images both registered (their poses). Returns False,
        changing nothing, when neither agrees."""
        aligned = self._align_through_points(other) or self._align_through_images(other)
        if aligned is None:
            return False
        s, R, t = aligned
        # X_self = s R X_other + t, so x_cam = s (R_o R^T) (X_self - t) / s + s t_o.
        new_images = other.registered & ~self.registered
        R_new = other.R[new_images] @ R.T
        self.R[new_images] = R_new
        self.t[new_images] = s * other.t[new_images] - R_new @ t
        self.registered |= new_images
        new_tracks = other.triangulated & ~self.triangulated
        self.xyz[new_tracks] = s * other.xyz[new_tracks] @ R.T + t
        self.triangulated |= new_tracks
        self.elem_valid &= other.elem_valid
        self.stats.merged_models += 1
        self.filter_points()
        self.adjust_global_bundle()
        self.retriangulate()
        return True

    def _align_through_points(self, other: IncrementalMapper
                              ) -> tuple[float, np.ndarray, np.ndarray] | None:
        """(s, R, t) with X_self = s R X_other + t from the tracks both models triangulated."""
        common = np.flatnonzero(self.triangulated & other.triangulated)
        if len(common) < MERGE_MIN_COMMON_POINTS:
            return None
        s, R, t, inliers = robust_align(other.xyz[common], self.xyz[common],
                                        seed=self.options.seed)
        if inliers.sum() < max(MERGE_MIN_COMMON_POINTS, MERGE_MIN_INLIER_RATIO * len(common)):
            return None
        return s, R, t

    def _align_through_images(self, other: IncrementalMapper
                              ) -> tuple[float, np.ndarray, np.ndarray] | None:
        """(s, R, t) with X_self = s R X_other + t from the images both models registered:
        each gives R = R_self^T R_other, the centres give s and t (COLMAP merges models
        through their common images)."""
        common = np.flatnonzero(self.registered & other.registered)
        if len(common) < 2:
            return None
        per_image = np.einsum("nji,njk->nik", self.R[common], other.R[common])
        U, _, Vt = np.linalg.svd(per_image.sum(axis=0))  # the chordal mean of the rotations
        R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        if max(rotation_angle_deg(Ri, R) for Ri in per_image) > MERGE_MAX_IMAGE_ROTATION_DEG:
            return None
        C_self, C_other = self.centers()[common], other.centers()[common]
        d_self = C_self - C_self.mean(axis=0)
        d_other = (C_other - C_other.mean(axis=0)) @ R.T
        spread = np.sqrt(np.mean(np.sum(d_self**2, axis=1)))
        s = float(np.sum(d_self * d_other) / max(np.sum(d_other**2), 1e-300))
        if not s > 0 or spread == 0:
            return None
        t = C_self.mean(axis=0) - s * R @ C_other.mean(axis=0)
        error = np.linalg.norm(C_self - (s * C_other @ R.T + t), axis=1)
        if error.max() > MERGE_MAX_IMAGE_CENTER_ERROR * spread:
            return None
        return s, R, t

    # --- models on disk -------------------------------------------------------------------
    def to_reconstruction(self) -> Reconstruction:
        tr = self.graph.tracks
        rec = Reconstruction()
        for i in np.flatnonzero(self.registered):
            cid = int(self.graph.image_camera[i])
            if cid not in rec.cameras:
                c = self.cameras[cid]
                rec.cameras[cid] = Camera(cid, c.model, c.width, c.height, c.params.copy())
            rec.images[self.graph.image_id(i)] = Image(
                self.graph.image_id(i), self.graph.names[i], cid, self.R[i], self.t[i],
                self.graph.keypoints[i])
        obs = self.observations()
        track_ids, obs_point = np.unique(tr.elem_track[obs], return_inverse=True)
        err = self.reprojection_errors(obs)
        n = len(track_ids)
        counts = np.bincount(obs_point, minlength=n)
        colors = np.zeros((len(obs), 3))
        for i, sel in index_groups(tr.elem_image[obs]).items():
            colors[sel] = self.graph.colors[i][tr.elem_kp[obs[sel]]]
        rgb = np.stack([np.bincount(obs_point, weights=colors[:, k], minlength=n)
                        for k in range(3)], axis=1) / np.maximum(counts, 1)[:, None]
        rec.add_points(self.xyz[track_ids], np.round(rgb).astype(np.uint8),
                       np.bincount(obs_point, weights=err, minlength=n) / np.maximum(counts, 1),
                       obs_point, tr.elem_image[obs] + 1, tr.elem_kp[obs])
        return rec

    def load_reconstruction(self, rec: Reconstruction) -> None:
        """Take poses, intrinsics and points from a model; points become the tracks their
        observations belong to, and the track's other registered views count as rejected."""
        tr = self.graph.tracks
        index = {name: i for i, name in enumerate(self.graph.names)}
        missing = [im.name for im in rec.images.values() if im.name not in index]
        if missing:
            from ..errors import SfmError
            raise SfmError(f"the model has images without features: {', '.join(missing[:5])}")
        id_to_index = {}
        for im in rec.images.values():
            i = index[im.name]
            id_to_index[im.image_id] = i
            self.R[i], self.t[i] = im.R, im.t
            self.registered[i] = True
            cid = int(self.graph.image_camera[i])
            if im.camera_id in rec.cameras:
                self.cameras[cid].params = rec.cameras[im.camera_id].params.copy()
        self._normalize_elements()
        if rec.num_observations:
            # (image index, keypoint) -> element, through a sorted key.
            key = tr.elem_image * (1 << 32) + tr.elem_kp
            order = np.argsort(key)
            obs_img = np.array([id_to_index[int(i)] for i in rec.obs_image], np.int64)
            obs_key = obs_img * (1 << 32) + rec.obs_keypoint
            pos = np.clip(np.searchsorted(key[order], obs_key), 0, len(key) - 1)
            found = key[order][pos] == obs_key
            elem = order[pos][found]
            point_row = rec.obs_point[found]
            # A point's track is the track of its first observation; disagreeing ones drop.
            track_of_point = np.full(rec.num_points, -1)
            track_of_point[point_row[::-1]] = tr.elem_track[elem[::-1]]
            agree = tr.elem_track[elem] == track_of_point[point_row]
            rows = np.flatnonzero(track_of_point >= 0)
            self.xyz[track_of_point[rows]] = rec.xyz[rows]
            self.triangulated[track_of_point[rows]] = True
            in_model = np.zeros(len(key), bool)
            in_model[elem[agree]] = True
            reg = self.registered[tr.elem_image] & self.triangulated[tr.elem_track]
            self.elem_valid[reg & ~in_model] = False
        if len(rec.images) >= 2:
            ids = sorted(id_to_index.values())
            self.gauge = (ids[0], ids[1])
        self.num_reg_at_last_global_ba = self.num_registered
