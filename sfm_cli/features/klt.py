"""The KLT tracker: Shi-Tomasi corners followed from frame to frame by pyramidal Lucas-Kanade,
and the keyframes of a sequence chosen by how far the tracked points moved.

    tracker = KltTracker(opts.track, camera)           # TrackOptions, the CameraPrior
    for gray in frames:                                # (H, W) uint8, in time order
        frame = tracker.add(gray)                      # a TrackedFrame
        frame.track_ids, frame.xy, frame.keyframe      # the tracks it sees, OpenCV pixels

Each new frame:

1. Lucas-Kanade from the previous frame (``cv2.calcOpticalFlowPyrLK``, ``flow_levels``
   pyramid levels) and back; a track survives when both directions converge, it lands in the image
   and it returns within ``max_fb_error`` px of where it started (the forward-backward check
   of Kalal et al., which catches the drift onto another corner that a one-way residual
   misses).
2. The survivors of the frame pair are verified by RANSAC (OpenCV's USAC, seeded by the
   frame's index): E on normalised coordinates when the camera's K is known, else F in
   pixels, threshold ``max_track_error`` px. Outliers end their track.
3. A keyframe when the median displacement of the last keyframe's surviving tracks since it
   reaches ``keyframe_parallax`` px (enough baseline to triangulate) or fewer than
   ``keyframe_tracked`` of its tracks survive (the view is changing: the next keyframe
   would share too few tracks with it). The first frame is a keyframe.
4. New corners where tracks died: ``cv2.goodFeaturesToTrack`` on the whole image (its quality
   level relative to the frame's best corner, so a flat sky gets none), masked by discs of
   ``corner_distance`` around the surviving tracks, then spread over ``grid_cells`` x
   ``grid_cells`` cells: each cell is topped up to its share of ``max_corners``, strongest
   corners first.

Positions are OpenCV's pixel coordinates (centre of the top-left pixel at (0, 0)); the stage
adds 0.5 for COLMAP's convention.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..options import TrackOptions
from ..scene.camera_prior import CameraPrior
from .verification import USAC_E, USAC_F, normalized_points

MIN_RANSAC_POINTS = 8  # fewer survivors of a frame pair are kept unverified
RANSAC_CONFIDENCE = 0.999
RANSAC_ITERATIONS = 1000  # frame pairs have few outliers: USAC stops far earlier
LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
ANCHOR_LEVELS = 1  # the chain's position is close: a small pyramid suffices


@dataclass
class TrackedFrame:
    """A frame: its index, the tracks it sees with their positions, whether a keyframe."""

    frame: int
    track_ids: np.ndarray  # (N,) int64, increasing
    xy: np.ndarray  # (N, 2) float64, OpenCV pixels
    keyframe: bool = True


@dataclass
class TrackStats:
    """What the tracker did, for the stage's report."""

    frames: int = 0
    tracks_started: int = 0
    lost_flow: int = 0  # no convergence, or out of the image
    lost_forward_backward: int = 0
    lost_ransac: int = 0
    lost_anchor: int = 0  # too far from where Lucas-Kanade from the first keyframe puts it
    ransac_pairs: dict[str, int] = field(default_factory=lambda: {"E": 0, "F": 0, "none": 0})


class KltTracker:
    """Tracks corners through a sequence of gray frames; see the module's docstring."""

    def __init__(self, opts: TrackOptions, camera: CameraPrior):
        self.opts, self.camera = opts, camera
        self.stats = TrackStats()
        self.ids = np.zeros(0, np.int64)  # the tracks alive, increasing ids
        self.xy = np.zeros((0, 2), np.float32)  # their positions in the last frame
        self.anchor = np.zeros(0, np.int64)  # the first keyframe of each (-1: none yet)
        self.anchor_xy = np.zeros((0, 2), np.float32)  # its position there
        self.anchor_images: dict[int, np.ndarray] = {}  # keyframe -> its frame
        self.next_id = 0
        self.previous: np.ndarray | None = None  # the last frame
        self.last_keyframe: TrackedFrame | None = None

    # --- the steps ----------------------------------------------------------------------
    def add(self, gray: np.ndarray) -> TrackedFrame:
        """Track into the next frame: the tracks it sees (with the corners new in it)."""
        frame = self.stats.frames
        self.stats.frames += 1
        if self.previous is not None and len(self.ids):
            self._follow(self.previous, gray, frame)
        self.previous = gray
        is_keyframe = self.last_keyframe is None or self._needs_keyframe()
        if is_keyframe and self.opts.anchor_max_shift > 0:
            self._refine_at_anchors(gray)
        self._spawn(gray)
        tracked = TrackedFrame(frame, self.ids.copy(), self.xy.astype(np.float64), is_keyframe)
        if is_keyframe:
            self._set_anchors(gray, frame)
            self.last_keyframe = tracked
        return tracked

    def _follow(self, before: np.ndarray, after: np.ndarray, frame: int) -> None:
        """Lucas-Kanade forward and back, then RANSAC: keep the tracks that pass both."""
        opts = self.opts
        window = (opts.flow_window, opts.flow_window)
        p0 = self.xy.reshape(-1, 1, 2)
        p1, ok1, _ = cv2.calcOpticalFlowPyrLK(before, after, p0, None, winSize=window,
                                              maxLevel=opts.flow_levels, criteria=LK_CRITERIA)
        back, ok2, _ = cv2.calcOpticalFlowPyrLK(after, before, p1, None, winSize=window,
                                                maxLevel=opts.flow_levels,
                                                criteria=LK_CRITERIA)
        p1 = p1.reshape(-1, 2)
        h, w = after.shape[:2]
        flowed = (ok1.reshape(-1) == 1) & (ok2.reshape(-1) == 1) \
            & np.all(np.isfinite(p1), axis=1) & (p1[:, 0] >= 0) & (p1[:, 1] >= 0) \
            & (p1[:, 0] <= w - 1) & (p1[:, 1] <= h - 1)
        fb = np.linalg.norm(back.reshape(-1, 2) - self.xy, axis=1)
        consistent = flowed & (fb <= opts.max_fb_error)
        self.stats.lost_flow += int((~flowed).sum())
        self.stats.lost_forward_backward += int((flowed & ~consistent).sum())
        keep = np.flatnonzero(consistent)
        inliers = self._verify(self.xy[keep], p1[keep], frame)
        self.stats.lost_ransac += int((~inliers).sum())
        keep = keep[inliers]
        self._keep(keep, p1[keep])

    def _keep(self, keep: np.ndarray, xy: np.ndarray) -> None:
        """Only the tracks ``keep``, now at ``xy``."""
        self.ids, self.xy = self.ids[keep], xy.astype(np.float32)
        self.anchor, self.anchor_xy = self.anchor[keep], self.anchor_xy[keep]

    def _refine_at_anchors(self, gray: np.ndarray) -> None:
        """Lucas-Kanade again from each track's first keyframe, started where the frame-to-
        frame chain put it: the chain's errors add up along a track (on a drive the
        reprojection error grew from 0.36 px at one keyframe of age to 0.65 px at 20), the
        direct step from the first keyframe does not. Where the two disagree by more than
        ``anchor_max_shift`` px the view has changed too much (or the chain slipped): the
        track ends."""
        opts = self.opts
        window = (opts.flow_window, opts.flow_window)
        refined = self.xy.copy()
        good = np.ones(len(self.ids), bool)
        for key in np.unique(self.anchor[self.anchor >= 0]):
            sel = np.flatnonzero(self.anchor == key)
            p1, ok, _ = cv2.calcOpticalFlowPyrLK(
                self.anchor_images[int(key)], gray, self.anchor_xy[sel].reshape(-1, 1, 2),
                self.xy[sel].reshape(-1, 1, 2).copy(), winSize=window,
                maxLevel=ANCHOR_LEVELS, criteria=LK_CRITERIA,
                flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
            p1 = p1.reshape(-1, 2)
            shift = np.linalg.norm(p1 - self.xy[sel], axis=1)
            ok = (ok.reshape(-1) == 1) & (shift <= opts.anchor_max_shift)
            refined[sel] = np.where(ok[:, None], p1, self.xy[sel])
            good[sel] = ok
        self.stats.lost_anchor += int((~good).sum())
        keep = np.flatnonzero(good)
        self._keep(keep, refined[keep])

    def _set_anchors(self, gray: np.ndarray, frame: int) -> None:
        """The tracks without a keyframe yet take this one; frames no track needs go."""
        new = self.anchor < 0
        self.anchor[new] = frame
        self.anchor_xy[new] = self.xy[new]
        if self.opts.anchor_max_shift > 0:
            self.anchor_images[frame] = gray
        alive = set(np.unique(self.anchor).tolist())
        for key in [k for k in self.anchor_images if k not in alive]:
            del self.anchor_images[key]

    def _verify(self, x0: np.ndarray, x1: np.ndarray, frame: int) -> np.ndarray:
        """The inlier mask of a frame pair's tracks under E (known K) or F."""
        n = len(x0)
        if n < MIN_RANSAC_POINTS:
            self.stats.ransac_pairs["none"] += 1
            return np.ones(n, bool)
        cv2.setRNGSeed(frame)
        a, b = x0.astype(np.float64) + 0.5, x1.astype(np.float64) + 0.5  # COLMAP pixels
        try:
            if self.camera.known:
                focal = sum(self.camera.focal) / 2.0
                _, mask = cv2.findEssentialMat(
                    normalized_points(a, self.camera), normalized_points(b, self.camera),
                    np.eye(3), USAC_E, RANSAC_CONFIDENCE, self.opts.max_track_error / focal,
                    RANSAC_ITERATIONS)
                model = "E"
            else:
                _, mask = cv2.findFundamentalMat(a, b, USAC_F, self.opts.max_track_error,
                                                 RANSAC_CONFIDENCE, RANSAC_ITERATIONS)
                model = "F"
        except cv2.error:
            mask = None
        if mask is None or len(mask) != n:  # no model (all points still, say): keep them all
            self.stats.ransac_pairs["none"] += 1
            return np.ones(n, bool)
        self.stats.ransac_pairs[model] += 1
        return mask.reshape(-1).astype(bool)

    def _needs_keyframe(self) -> bool:
        """Enough parallax since the last keyframe, or too few of its tracks left."""
        last = self.last_keyframe
        assert last is not None
        if not len(last.track_ids):
            return True
        common, i_last, i_now = np.intersect1d(last.track_ids, self.ids, assume_unique=True,
                                               return_indices=True)
        if len(common) < self.opts.keyframe_tracked * len(last.track_ids):
            return True
        moved = np.linalg.norm(self.xy[i_now] - last.xy[i_last], axis=1)
        return bool(np.median(moved) >= self.opts.keyframe_parallax)

    def _spawn(self, gray: np.ndarray) -> None:
        """New corners where tracks died, at most each grid cell's share of max_corners."""
        opts = self.opts
        if len(self.ids) >= opts.max_corners:
            return
        h, w = gray.shape[:2]
        cells = opts.grid_cells
        per_cell = int(np.ceil(opts.max_corners / (cells * cells)))
        mask = np.full((h, w), 255, np.uint8)
        radius = max(1, int(round(opts.corner_distance)))
        for x, y in self.xy:
            cv2.circle(mask, (int(round(x)), int(round(y))), radius, 0, -1)
        found = cv2.goodFeaturesToTrack(gray, maxCorners=4 * (opts.max_corners - len(self.ids)),
                                        qualityLevel=opts.corner_quality,
                                        minDistance=opts.corner_distance, mask=mask,
                                        blockSize=3, useHarrisDetector=False)
        if found is None:
            return
        corners = found.reshape(-1, 2).astype(np.float32)  # strongest first
        cell_of = self._cells(corners, w, h)
        room = per_cell - np.bincount(self._cells(self.xy, w, h), minlength=cells * cells)
        # the k-th corner of its cell (strongest first) is taken while the cell has room
        order = np.argsort(cell_of, kind="stable")
        first = np.searchsorted(cell_of[order], cell_of[order])
        rank = np.empty(len(corners), np.int64)
        rank[order] = np.arange(len(corners)) - first
        new = corners[rank < room[cell_of]][: opts.max_corners - len(self.ids)]
        ids = np.arange(self.next_id, self.next_id + len(new), dtype=np.int64)
        self.next_id += len(new)
        self.stats.tracks_started += len(new)
        self.ids = np.concatenate([self.ids, ids])
        self.xy = np.concatenate([self.xy, new]).astype(np.float32)
        self.anchor = np.concatenate([self.anchor, np.full(len(new), -1, np.int64)])
        self.anchor_xy = np.concatenate([self.anchor_xy, new]).astype(np.float32)

    def _cells(self, xy: np.ndarray, w: int, h: int) -> np.ndarray:
        cells = self.opts.grid_cells
        cx = np.clip((xy[:, 0] * cells / w).astype(np.int64), 0, cells - 1)
        cy = np.clip((xy[:, 1] * cells / h).astype(np.int64), 0, cells - 1)
        return cy * cells + cx
