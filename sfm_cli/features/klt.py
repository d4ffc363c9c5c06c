"""The KLT tracker: Shi-Tomasi corners followed from frame to frame by pyramidal Lucas-Kanade,
and the keyframes of a sequence chosen by how far the tracked points moved.

    tracker = KltTracker(opts.track, camera)           # TrackOptions, the CameraPrior
    for gray in frames:                                # (H, W) uint8, in time order
        frame = tracker.add(gray)                      # a TrackedFrame
        frame.track_ids, frame.xy, frame.keyframe      # the tracks it sees, OpenCV pixels

Each new frame:

1. Lucas-Kanade from the previous frame (``cv2.calcOpticalFlowPyrLK``, ``flow_levels``
   pyramid levels), started where the track's last motion would put it (a new track: its
   grid cell's median motion), and back; a track survives when both directions converge,
   it lands in the image and it returns within ``max_fb_error`` px of where it started (the
   forward-backward check of Kalal et al., which catches the drift onto another corner that
   a one-way residual misses).
2. The survivors of the frame pair are verified by RANSAC (OpenCV's USAC, seeded by the
   frame's index): E on normalised coordinates when the camera's K is known, else F in
   pixels, threshold ``max_track_error`` px. Outliers end their track.
3. A keyframe when the median displacement of the last keyframe's surviving tracks since it
   reaches ``keyframe_parallax`` px (enough baseline to triangulate) or fewer than
   ``keyframe_tracked`` of its tracks survive (the view is changing: the next keyframe
   would share too few tracks with it). The first frame is a keyframe.
4. At a keyframe, each track is aligned to its patch in the keyframe it was anchored in
   (``align_affine``: inverse compositional Lucas-Kanade under an affine warp), which
   removes the chain's drift and follows the patches that forward motion enlarges and
   shears; see ``_align_to_anchors`` for when a track ends or is anchored anew.
5. New corners where tracks died: ``cv2.goodFeaturesToTrack`` on the whole image (its quality
   level relative to the frame's best corner, so a flat sky gets none), masked by discs of
   ``corner_distance`` around the surviving tracks, then spread over ``grid_cells`` x
   ``grid_cells`` cells: each cell is topped up to its share of ``max_corners``, strongest
   corners first. At a keyframe the new tracks are anchored there (their templates).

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
LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.001)
RENEW_MAX_SHIFT = 1.0  # px: a changed patch is anchored anew where chain and alignment agree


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
    lost_anchor: int = 0  # the affine alignment to the anchor keyframe failed
    renewed: int = 0  # anchored anew in a later keyframe (the patch had changed)
    ransac_pairs: dict[str, int] = field(default_factory=lambda: {"E": 0, "F": 0, "none": 0})


class KltTracker:
    """Tracks corners through a sequence of gray frames; see the module's docstring."""

    def __init__(self, opts: TrackOptions, camera: CameraPrior):
        self.opts, self.camera = opts, camera
        self.stats = TrackStats()
        self.ids = np.zeros(0, np.int64)  # the tracks alive, increasing ids
        self.xy = np.zeros((0, 2), np.float32)  # their positions in the last frame
        self.motion = np.zeros((0, 2), np.float32)  # since the frame before (NaN: new)
        self.affine = np.zeros((0, 2, 2), np.float32)  # the warp from their anchor
        # The templates of the anchored tracks, which come first in the arrays above: a track
        # is anchored at the first keyframe that sees it and new tracks are appended.
        self.templates = Templates.empty()
        self.next_id = 0
        self.previous: np.ndarray | None = None  # the last frame
        self.last_keyframe: TrackedFrame | None = None

    @property
    def anchoring(self) -> bool:
        return self.opts.anchor_max_shift > 0

    # --- the steps ----------------------------------------------------------------------
    def add(self, gray: np.ndarray) -> TrackedFrame:
        """Track into the next frame: the tracks it sees (with the corners new in it)."""
        frame = self.stats.frames
        self.stats.frames += 1
        if self.previous is not None and len(self.ids):
            self._follow(self.previous, gray, frame)
        self.previous = gray
        is_keyframe = self.last_keyframe is None or self._needs_keyframe()
        image = gray.astype(np.float32) if is_keyframe and self.anchoring else None
        if image is not None:
            self._align_to_anchors(image)
        self._spawn(gray)
        tracked = TrackedFrame(frame, self.ids.copy(), self.xy.astype(np.float64), is_keyframe)
        if is_keyframe:
            if image is not None:
                self._anchor_new(image)
            self.last_keyframe = tracked
        return tracked

    def _follow(self, before: np.ndarray, after: np.ndarray, frame: int) -> None:
        """Lucas-Kanade forward and back, then RANSAC: keep the tracks that pass both."""
        opts = self.opts
        window = (opts.flow_window, opts.flow_window)
        guess = self._predicted_motion()
        p1, ok1, _ = cv2.calcOpticalFlowPyrLK(
            before, after, self.xy.reshape(-1, 1, 2), (self.xy + guess).reshape(-1, 1, 2),
            winSize=window, maxLevel=opts.flow_levels, criteria=LK_CRITERIA,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        back, ok2, _ = cv2.calcOpticalFlowPyrLK(
            after, before, p1, p1 - guess.reshape(-1, 1, 2), winSize=window,
            maxLevel=opts.flow_levels, criteria=LK_CRITERIA, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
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
        motion = p1[keep] - self.xy[keep]
        self._keep(keep, p1[keep])
        self.motion = motion.astype(np.float32)

    def _predicted_motion(self) -> np.ndarray:
        """Each track's motion into the next frame if its last one repeats (constant image
        velocity: on a drive the points near the edges move tens of pixels a frame, more
        than the pyramid reaches from a guess of zero); a new track takes the median
        motion of the tracks of its grid cell."""
        motion = self.motion.copy()
        new = np.isnan(motion[:, 0])
        if new.any() and (~new).any() and self.previous is not None:
            h, w = self.previous.shape[:2]
            cell = self._cells(self.xy, w, h)
            medians = cell_medians(cell[~new], motion[~new], self.opts.grid_cells ** 2)
            motion[new] = medians[cell[new]]  # NaN (no guess) where the cell has none
        return np.nan_to_num(motion).astype(np.float32)

    def _keep(self, keep: np.ndarray, xy: np.ndarray) -> None:
        """Only the tracks ``keep`` (increasing indices), now at ``xy``."""
        self.ids, self.xy = self.ids[keep], xy.astype(np.float32)
        self.motion, self.affine = self.motion[keep], self.affine[keep]
        self.templates = self.templates.take(keep[keep < len(self.templates)])

    def _align_to_anchors(self, image: np.ndarray) -> None:
        """Each anchored track aligned to its patch in its anchor keyframe under an affine
        warp, from where the frame-to-frame chain put it (Shi and Tomasi's affine
        monitoring, used to correct): the chain's errors add up along a track, and a
        translation cannot follow a patch that the forward motion enlarges and shears.
        A track that lands more than ``anchor_max_shift`` px from the chain, or whose
        warp degenerates or leaves the image, ends; one whose patch no longer matches
        (ZNCC below ``anchor_min_zncc``) where chain and alignment agree goes on, anchored
        anew here."""
        n = len(self.templates)
        if not n:
            return
        chain = self.xy[:n]
        A, d, zncc = align_affine(image, self.templates, self.affine[:n], chain)
        h, w = image.shape[:2]
        corners = A @ (PATCH_RADIUS * np.array([[-1, 1, -1, 1], [-1, -1, 1, 1]],
                                               np.float32))[None] + d[:, :, None]
        det = np.linalg.det(A)
        shift = np.linalg.norm(d - chain, axis=1)
        valid = (shift <= self.opts.anchor_max_shift) & np.all(np.isfinite(d), axis=1) \
            & (det > 0.25) & (det < 4.0) & np.all(corners >= 0, axis=(1, 2)) \
            & np.all(corners[:, 0] <= w - 1, axis=1) & np.all(corners[:, 1] <= h - 1, axis=1)
        aligned = valid & (zncc >= self.opts.anchor_min_zncc)
        renew = valid & ~aligned & (shift <= RENEW_MAX_SHIFT)
        self.xy[:n][aligned] = d[aligned]
        self.affine[:n][aligned] = A[aligned]
        if renew.any():
            rows = np.flatnonzero(renew)
            self.affine[rows] = np.eye(2, dtype=np.float32)
            self.templates.replace(rows, make_templates(image, self.xy[rows]))
            self.stats.renewed += len(rows)
        good = np.ones(len(self.ids), bool)
        good[:n] = aligned | renew
        self.stats.lost_anchor += int((~good).sum())
        keep = np.flatnonzero(good)
        self._keep(keep, self.xy[keep])

    def _anchor_new(self, image: np.ndarray) -> None:
        """The tracks new since the last keyframe (the last rows) are anchored in this one."""
        n = len(self.templates)
        self.templates = self.templates.concat(make_templates(image, self.xy[n:]))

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
        # no new corner within corner_distance of a track: its pixel dilated by a disc
        radius = max(1, int(round(opts.corner_distance)))
        occupied = np.zeros((h, w), np.uint8)
        ix = np.clip(np.round(self.xy).astype(np.int64), 0, [w - 1, h - 1])
        occupied[ix[:, 1], ix[:, 0]] = 255
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        mask = cv2.bitwise_not(cv2.dilate(occupied, disc))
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
        self.motion = np.concatenate([self.motion, np.full((len(new), 2), np.nan, np.float32)])
        self.affine = np.concatenate([self.affine, np.tile(np.eye(2, dtype=np.float32),
                                                           (len(new), 1, 1))])

    def _cells(self, xy: np.ndarray, w: int, h: int) -> np.ndarray:
        cells = self.opts.grid_cells
        cx = np.clip((xy[:, 0] * cells / w).astype(np.int64), 0, cells - 1)
        cy = np.clip((xy[:, 1] * cells / h).astype(np.int64), 0, cells - 1)
        return cy * cells + cx


def cell_medians(cells: np.ndarray, values: np.ndarray, num_cells: int) -> np.ndarray:
    """Per cell, the median of the ``values`` (N, D) in it (as np.median: the mean of the two
    middle ones for an even count), NaN for a cell without any; ``cells`` (N,) in
    [0, num_cells)."""
    counts = np.bincount(cells, minlength=num_cells)
    start = np.cumsum(counts) - counts
    has = counts > 0
    lower, upper = (start + (counts - 1) // 2)[has], (start + counts // 2)[has]
    out = np.full((num_cells, values.shape[1]), np.nan, values.dtype)
    for d in range(values.shape[1]):
        ordered = values[np.lexsort((values[:, d], cells)), d]  # by cell, then value
        out[has, d] = (ordered[lower] + ordered[upper]) / 2
    return out


# --- affine alignment to the anchor keyframe (Shi and Tomasi's monitoring step) ---------------
PATCH_RADIUS = 6  # templates of 13 x 13 px
AFFINE_ITERATIONS = 8
_U = np.stack(np.meshgrid(np.arange(-PATCH_RADIUS, PATCH_RADIUS + 1),
                          np.arange(-PATCH_RADIUS, PATCH_RADIUS + 1)), -1
              ).reshape(-1, 2).astype(np.float32)  # (P, 2) template offsets (x, y)


@dataclass
class Templates:
    """Per track: its zero-mean patch in its anchor keyframe (N, P), the patch's standard
    deviation, the inverse compositional steepest-descent images (N, P, 6) and inverse
    Hessians (N, 6, 6)."""

    patch: np.ndarray
    std: np.ndarray
    sd: np.ndarray
    h_inv: np.ndarray

    @staticmethod
    def empty() -> Templates:
        p = len(_U)
        return Templates(np.zeros((0, p), np.float32), np.zeros(0, np.float32),
                         np.zeros((0, p, 6), np.float32), np.zeros((0, 6, 6), np.float32))

    def __len__(self) -> int:
        return len(self.std)

    def take(self, keep: np.ndarray) -> Templates:
        return Templates(self.patch[keep], self.std[keep], self.sd[keep], self.h_inv[keep])

    def replace(self, rows: np.ndarray, other: Templates) -> None:
        self.patch[rows], self.std[rows] = other.patch, other.std
        self.sd[rows], self.h_inv[rows] = other.sd, other.h_inv

    def concat(self, other: Templates) -> Templates:
        return Templates(*(np.concatenate([a, b]) for a, b in
                           ((self.patch, other.patch), (self.std, other.std),
                            (self.sd, other.sd), (self.h_inv, other.h_inv))))


def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float32 image at (N, P) OpenCV pixel coordinates."""
    return cv2.remap(img, x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def make_templates(img: np.ndarray, xy: np.ndarray) -> Templates:
    """The templates of corners at ``xy`` (N, 2) of a float32 frame."""
    if not len(xy):
        return Templates.empty()
    gx = cv2.Scharr(img, cv2.CV_32F, 1, 0, scale=1 / 32)
    gy = cv2.Scharr(img, cv2.CV_32F, 0, 1, scale=1 / 32)
    mx, my = xy[:, :1] + _U[None, :, 0], xy[:, 1:] + _U[None, :, 1]
    patch, tx, ty = _sample(img, mx, my), _sample(gx, mx, my), _sample(gy, mx, my)
    u, v = _U[None, :, 0], _U[None, :, 1]
    sd = np.stack([tx * u, tx * v, ty * u, ty * v, tx, ty], axis=2)
    sd -= sd.mean(axis=1, keepdims=True)  # the brightness offset is removed from each patch
    patch = patch - patch.mean(axis=1, keepdims=True)
    h = np.matmul(sd.transpose(0, 2, 1), sd) + 1e-3 * np.eye(6, dtype=np.float32)
    return Templates(patch, patch.std(axis=1), sd, np.linalg.inv(h).astype(np.float32))


def _inverse_2x2(m: np.ndarray) -> np.ndarray:
    """Inverses of (N, 2, 2) matrices; a singular one gives a huge warp, which the caller's
    checks reject (np.linalg.inv would raise for the whole batch)."""
    det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    det = np.where(np.abs(det) < 1e-9, 1e-9, det)
    inv = np.stack([m[:, 1, 1], -m[:, 0, 1], -m[:, 1, 0], m[:, 0, 0]], axis=1)
    return (inv / det[:, None]).reshape(-1, 2, 2).astype(m.dtype)


def align_affine(img: np.ndarray, templates: Templates, A: np.ndarray, d: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse compositional Lucas-Kanade of each template under an affine warp
    ``x = A u + d`` (brightness offset and gain normalised away): (A, d, zncc) after
    AFFINE_ITERATIONS steps from the given A (N, 2, 2) and d (N, 2)."""
    u = _U.T[None]  # (1, 2, P)
    eye = np.eye(2, dtype=np.float32)
    for step in range(AFFINE_ITERATIONS + 1):
        w = A @ u + d[:, :, None]  # (N, 2, P)
        warped = _sample(img, w[:, 0], w[:, 1])
        warped -= warped.mean(axis=1, keepdims=True)
        std = warped.std(axis=1)
        warped *= (templates.std / np.maximum(std, 1e-6))[:, None]
        err = warped - templates.patch
        if step == AFFINE_ITERATIONS:
            break
        # batched matrix products (BLAS), several times faster than einsum here
        b = np.matmul(err[:, None, :], templates.sd)  # (N, 1, 6)
        dp = np.matmul(templates.h_inv, b.transpose(0, 2, 1))[:, :, 0]
        A = A @ _inverse_2x2(eye + dp[:, :4].reshape(-1, 2, 2))
        d = d - (A @ dp[:, 4:, None])[:, :, 0]
    denom = np.maximum(templates.std, 1e-6) ** 2
    zncc = (warped * templates.patch).mean(axis=1) / denom
    return A, d, zncc


def align_points(image0: np.ndarray, xy0: np.ndarray, image1: np.ndarray, xy1: np.ndarray,
                 min_zncc: float) -> tuple[np.ndarray, np.ndarray]:
    """Where the image points xy0 (N, 2) of float32 ``image0`` are in ``image1``: each patch
    aligned (``align_affine``, from xy1 with the identity warp); (positions (N, 2), whether
    the alignment holds: ZNCC at least ``min_zncc``, a warp that keeps the patch's area to
    within half). OpenCV pixels. Two corners detected in different visits are the same
    corner only to a pixel or two: this finds the point itself."""
    start = np.asarray(xy1, np.float32).reshape(-1, 2)
    if not len(start):
        return start.copy(), np.zeros(0, bool)
    eye = np.tile(np.eye(2, dtype=np.float32), (len(start), 1, 1))
    A, d, zncc = align_affine(image1, make_templates(image0, np.asarray(xy0, np.float32)),
                              eye, start.copy())
    ok = np.all(np.isfinite(d), axis=1) & (zncc >= min_zncc) \
        & (np.abs(np.linalg.det(A) - 1) < 0.5)
    return d, ok
