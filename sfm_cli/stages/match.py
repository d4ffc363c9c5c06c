"""Stage `match`: descriptor matching and geometric verification of image pairs -> matches.h5.

    report = run(ws, None, opts)     # reads ws.features_path, writes ws.matches_path

Pairs: ``exhaustive`` (every pair), ``sequential`` (each image with the next ``overlap`` ones in
name order) or a text file of ``name0 name1`` lines ('#' comments; a name may contain spaces
when the split is unambiguous).

Matching (:func:`match_descriptors`): the RootSIFT descriptors are normalised to unit L2 and
compared with float32 matrix products (BLAS), in blocks of rows; the distance of unit vectors
is ``sqrt(2 - 2 dot)``. Per row the best and second best (the argmax, then the max once the
argmax is masked: the same result as an argpartition, without its cost) give Lowe's ratio
test, and the column maxima the mutual nearest neighbour check. No Python loop over keypoints.

Verification (:func:`verify_pair`), with OpenCV's USAC estimators (E: USAC_DEFAULT; F and H:
USAC_MAGSAC, see ``USAC_E``):

- keypoints are converted to normalised camera coordinates with the camera priors (pinhole
  part; distortion is removed with cv2.undistortPoints when the prior has any);
- both cameras ``known``: E (threshold ``max_error / focal``) is the model, config
  "calibrated"; otherwise F in pixels (threshold ``max_error``) is the model, config
  "uncalibrated", and E is estimated on the F inliers with the focal priors for a pose;
- H (threshold ``max_error`` pixels) on all putative matches: when H inliers exceed
  ``MAX_H_INLIER_RATIO`` (0.8, COLMAP's default) of the E/F inliers the config is
  "planar_or_panoramic" and the inliers are H's;
- fewer than ``min_inliers`` inliers: model "none", config "degenerate", no inliers (the pair is
  still written, so it is not recomputed);
- the relative pose comes from cv2.recoverPose on the E inliers and the median triangulation
  angle from the bearing rays of the inliers in front of both cameras (and closer than 1000
  baselines, as COLMAP's cheirality check; OpenCV's default of 50 would leave out the far
  points of small baselines and overestimate their angle). For a planar_or_panoramic pair the
  pose is the homography decomposition's instead when more inliers fit it (a plane allows two
  essential matrices; see :func:`sfm_cli.geometry.two_view.prefer_homography_pose`).

Every RANSAC is seeded from the pair's names (``cv2.setRNGSeed`` before each estimation;
OpenCV's USAC also starts from a fixed generator state, and its generator is per thread), so a
pair's result does not depend on the other pairs, the pair list or the number of jobs. Work is
spread over ``match.jobs`` threads, one pair per task, results in pair order. A pair already
in matches.h5 is re-used when its key (content hashes of both images, detection options, both
camera priors and the matching options) is unchanged. Pairs that the pair selection no longer
lists are dropped from the file.

Threads, not processes: the matrix products and OpenCV's estimators release the GIL, and a
thread costs nothing to start where a spawned process costs ~0.3 s of imports
(templeSparseRing, 120 pairs: `sfm match` 1.29-1.53 s in threads against 1.72 s in processes;
fountain-P11, 55 pairs of 8192 keypoints: 6.2-7.5 s against 6.4-9.1 s, alternating runs).
Report timings are disjoint wall-clock parts (read, pairs, matching, verification, reuse,
write); ``worker_seconds`` has the summed per-thread times.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import threading
import time
import zlib
from collections import OrderedDict
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import SfmError
from ..geometry.two_view import essential_from_pose, prefer_homography_pose
from ..io.features import CameraPrior, FeatureFile
from ..io.files import atomic_path
from ..io.matches import MatchFile, PairMatches, write_matches
from ..options import MatchOptions, Options
from ..workspace import Workspace
from .common import DEFAULT_CONTEXT, StageContext, Timer
from .detect import progress_task, resolve_jobs

log = logging.getLogger("sfm_cli")

STAGE = "match"
MAX_H_INLIER_RATIO = 0.8  # H inliers / E-or-F inliers above this: planar or panoramic
MAX_RANSAC_ITERATIONS = 10000
# OpenCV USAC presets, chosen on strecha-fountain-P11 (55 pairs, known K, ground truth poses):
# for E, USAC_DEFAULT (MSAC + SPRT + local optimisation) gives a median rotation error of
# 0.05 deg against 0.35 deg for USAC_MAGSAC, and is faster; for F and H, USAC_MAGSAC (MAGSAC++)
# is the faster and as accurate (median 0.06 deg of the pose from K^T F K).
USAC_E = cv2.USAC_DEFAULT
USAC_F = cv2.USAC_MAGSAC
USAC_H = cv2.USAC_MAGSAC
MAX_DEPTH_BASELINES = 1000.0  # cheirality: points farther than this (x baseline) are left out
BLOCK_ROWS = 512  # rows of the descriptor similarity matrix computed at once
MATCHER = "l2-ratio-mutual-v1"
PAIR_SEED = 0  # mixed with the pair's names into the seed of its RANSACs


# --- pairs --------------------------------------------------------------------------------
def select_pairs(names: list[str], mode: str, overlap: int = 10) -> list[tuple[str, str]]:
    """Image pairs (name0 < name1), sorted by the positions of the names in sorted order."""
    names = sorted(names)
    index = {n: i for i, n in enumerate(names)}
    if mode == "exhaustive":
        return [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    if mode == "sequential":
        return [(a, b) for i, a in enumerate(names) for b in names[i + 1:i + 1 + overlap]]
    path = Path(mode)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise SfmError(f"pairs file {path}: cannot read it: {err}") from err
    pairs: set[tuple[str, str]] = set()
    unknown: list[str] = []
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        pair = _split_pair_line(line, index)
        if pair is None:
            tokens = line.split()
            if len(tokens) < 2:
                raise SfmError(f"pairs file {path}, line {number}: expected 'name0 name1', "
                               f"got {line!r}")
            bad = [t for t in (tokens[0], " ".join(tokens[1:])) if t not in index]
            unknown.extend(bad or [line])  # no known split: ambiguous names with spaces
            continue
        a, b = pair
        if a == b:
            log.warning("pairs file %s, line %d: an image paired with itself, ignored", path,
                        number)
            continue
        pairs.add((a, b) if a < b else (b, a))
    if unknown:
        shown = sorted(set(unknown))
        more = f" and {len(shown) - 10} more" if len(shown) > 10 else ""
        raise SfmError(f"pairs file {path} names images that are not in features.h5: "
                       f"{', '.join(shown[:10])}{more}")
    return sorted(pairs, key=lambda p: (index[p[0]], index[p[1]]))


def _split_pair_line(line: str, index: dict[str, int]) -> tuple[str, str] | None:
    tokens = line.split()
    if len(tokens) == 2 and tokens[0] in index and tokens[1] in index:
        return tokens[0], tokens[1]
    found = [(line[:i], line[i + 1:]) for i, c in enumerate(line)
             if c == " " and line[:i] in index and line[i + 1:] in index]
    return found[0] if len(found) == 1 else None


# --- matching -----------------------------------------------------------------------------
def normalized_descriptors(desc: np.ndarray) -> np.ndarray:
    """uint8 (N, 128) -> float32 rows of unit L2 norm (zero rows stay zero)."""
    f = np.asarray(desc, dtype=np.float32).reshape(-1, 128)
    norm = np.linalg.norm(f, axis=1, keepdims=True)
    return f / np.maximum(norm, 1e-12)


def match_descriptors(f0: np.ndarray, f1: np.ndarray, ratio: float = 0.8, mutual: bool = True,
                      f1T: np.ndarray | None = None, block: int = BLOCK_ROWS,
                      buffer: np.ndarray | None = None) -> np.ndarray:
    """Putative matches (K, 2) int32 of unit-norm float32 descriptors ``f0`` (N0,128), ``f1``.

    Keeps row i's nearest neighbour j when ``d(i, j) < ratio * d(i, second nearest)`` and, with
    ``mutual``, i is also j's nearest neighbour. Rows sorted by i. ``f1T`` (f1.T contiguous)
    and ``buffer`` (>= block x N1 float32) can be passed to avoid recomputing/reallocating.
    """
    n0, n1 = len(f0), len(f1)
    if n0 == 0 or n1 < 2:
        return np.zeros((0, 2), np.int32)
    if f1T is None:
        f1T = np.ascontiguousarray(f1.T)
    block = max(1, min(block, n0))
    if buffer is None or buffer.size < block * n1:
        buffer = np.empty(block * n1, np.float32)
    flat = buffer.reshape(-1)
    best = np.empty(n0, np.int64)
    s1 = np.empty(n0, np.float32)
    s2 = np.empty(n0, np.float32)
    colmax = np.full(n1, -np.inf, np.float32)
    for start in range(0, n0, block):
        stop = min(start + block, n0)
        rows = np.arange(stop - start)
        sim = flat[:(stop - start) * n1].reshape(stop - start, n1)
        np.matmul(f0[start:stop], f1T, out=sim)
        j = sim.argmax(axis=1)
        best[start:stop] = j
        s1[start:stop] = sim[rows, j]
        if mutual:
            np.maximum(colmax, sim.max(axis=0), out=colmax)
        sim[rows, j] = -np.inf
        s2[start:stop] = sim.max(axis=1)
    d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
    d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
    keep = d1 < ratio * d2
    if mutual:
        keep &= s1 >= colmax[best]
    i = np.flatnonzero(keep)
    j = best[i]
    if mutual and len(j):  # ties of the column maximum: keep the first row of each column
        _, first = np.unique(j, return_index=True)
        first.sort()
        i, j = i[first], j[first]
    return np.stack([i, j], axis=1).astype(np.int32)


# --- verification -------------------------------------------------------------------------
@dataclasses.dataclass
class VerifyOptions:
    max_error: float = 4.0
    confidence: float = 0.9999
    min_inliers: int = 15
    max_h_ratio: float = MAX_H_INLIER_RATIO
    max_iterations: int = MAX_RANSAC_ITERATIONS


def ransac_iterations(num_matches: int, min_inliers: int, sample_size: int,
                      opts: VerifyOptions) -> int:
    """RANSAC iterations that find, with ``opts.confidence``, a model of ``min_inliers`` of
    ``num_matches`` if there is one: beyond them a pair with no such model is junk (few
    putative matches, most of them wrong), and OpenCV would otherwise run all
    ``max_iterations`` to learn that."""
    ratio = min(1.0, min_inliers / max(num_matches, 1))
    p_good = ratio**sample_size
    if p_good >= 1.0:
        return 1
    needed = math.log(1.0 - opts.confidence) / math.log1p(-p_good)
    return int(max(1, min(opts.max_iterations, math.ceil(needed))))


def normalized_points(points: np.ndarray, cam: CameraPrior) -> np.ndarray:
    """COLMAP pixels (N, 2) -> normalised camera coordinates (N, 2), distortion removed."""
    points = np.asarray(points, np.float64).reshape(-1, 2)
    dist = cam.distortion()
    if np.any(dist != 0) and len(points):
        return cv2.undistortPoints(points[:, None, :], cam.calibration_matrix(),
                                   dist)[:, 0, :].astype(np.float64)
    (fx, fy), (cx, cy) = cam.focal, cam.principal_point
    return np.column_stack([(points[:, 0] - cx) / fx, (points[:, 1] - cy) / fy])


def _mask(mask: np.ndarray | None, n: int) -> np.ndarray:
    if mask is None:
        return np.zeros(n, bool)
    return np.asarray(mask).reshape(-1).astype(bool)[:n]


def _estimate(fn: Callable[[], tuple[Any, Any]], n: int) -> tuple[np.ndarray | None, np.ndarray]:
    try:
        M, mask = fn()
    except cv2.error:
        return None, np.zeros(n, bool)
    if M is None or np.asarray(M).size < 9 or not np.all(np.isfinite(M)):
        return None, np.zeros(n, bool)
    return np.asarray(M, np.float64)[:3, :3], _mask(mask, n)


def triangulation_angles(y0: np.ndarray, y1: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Angles (deg) between the bearing rays of normalised points y0, y1 given rotation R."""
    b0 = np.column_stack([y0, np.ones(len(y0))])
    b1 = np.column_stack([y1, np.ones(len(y1))]) @ R  # rows R^T b1: the ray in camera 0
    cos = np.einsum("ij,ij->i", b0, b1) / (np.linalg.norm(b0, axis=1) * np.linalg.norm(b1, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def verify_pair(kp0: np.ndarray, kp1: np.ndarray, putative: np.ndarray, cam0: CameraPrior,
                cam1: CameraPrior, opts: VerifyOptions, seed: int, name0: str = "",
                name1: str = "") -> PairMatches:
    """Geometric verification of the putative matches (K, 2) of keypoints kp0, kp1 (N, >=2)."""
    pm = PairMatches(name0, name1, putative=putative)
    n = len(putative)
    if n < max(opts.min_inliers, 8):
        return pm
    cv2.setRNGSeed(seed)
    p0 = np.ascontiguousarray(kp0[putative[:, 0], :2], np.float64)
    p1 = np.ascontiguousarray(kp1[putative[:, 1], :2], np.float64)
    y0, y1 = normalized_points(p0, cam0), normalized_points(p1, cam1)
    focal = (sum(cam0.focal) + sum(cam1.focal)) / 4.0
    thr_norm = opts.max_error / focal
    eye = np.eye(3)
    known = cam0.known and cam1.known
    E_idx = np.zeros(0, np.int64)

    if known:
        E, mask_e = _estimate(lambda: cv2.findEssentialMat(
            y0, y1, eye, USAC_E, opts.confidence, thr_norm,
            ransac_iterations(n, opts.min_inliers, 5, opts)), n)
        main_model, main_config, main_mask = "E", "calibrated", mask_e
        if E is not None:
            pm.E = E
            K0i, K1i = np.linalg.inv(cam0.calibration_matrix()), \
                np.linalg.inv(cam1.calibration_matrix())
            F = K1i.T @ E @ K0i
            pm.F = F / (np.linalg.norm(F) or 1.0)
            E_idx = np.flatnonzero(mask_e)
        pm.num_e_inliers = int(mask_e.sum())
        main_matrix = E
    else:
        F, mask_f = _estimate(lambda: cv2.findFundamentalMat(
            p0, p1, USAC_F, opts.max_error, opts.confidence,
            ransac_iterations(n, opts.min_inliers, 7, opts)), n)
        main_model, main_config, main_mask, main_matrix = "F", "uncalibrated", mask_f, F
        pm.num_f_inliers = int(mask_f.sum())
        if F is not None:
            pm.F = F
            f_idx = np.flatnonzero(mask_f)
            if len(f_idx) >= max(opts.min_inliers, 6):  # E with the focal priors, for a pose
                cv2.setRNGSeed(seed + 1)
                E, mask_e = _estimate(lambda: cv2.findEssentialMat(
                    y0[f_idx], y1[f_idx], eye, USAC_E, opts.confidence, thr_norm,
                    ransac_iterations(len(f_idx), opts.min_inliers, 5, opts)), len(f_idx))
                if E is not None:
                    pm.E = E
                    E_idx = f_idx[mask_e]
                    pm.num_e_inliers = len(E_idx)

    n_main = int(main_mask.sum())
    cv2.setRNGSeed(seed + 2)
    H, mask_h = _estimate(lambda: cv2.findHomography(
        p0, p1, USAC_H, opts.max_error, maxIters=ransac_iterations(n, opts.min_inliers, 4, opts),
        confidence=opts.confidence), n)
    pm.num_h_inliers = int(mask_h.sum())
    if H is not None:
        pm.H = H

    if main_matrix is not None and n_main >= opts.min_inliers and (
            pm.num_h_inliers <= opts.max_h_ratio * n_main
            or pm.num_h_inliers < opts.min_inliers):
        pm.model, pm.config, pm.matrix = main_model, main_config, main_matrix
        pm.inliers = putative[main_mask]
    elif H is not None and pm.num_h_inliers >= opts.min_inliers:
        pm.model, pm.config, pm.matrix = "H", "planar_or_panoramic", H
        pm.inliers = putative[mask_h]
    else:
        return PairMatches(name0, name1, putative=putative, num_h_inliers=pm.num_h_inliers,
                           num_e_inliers=pm.num_e_inliers, num_f_inliers=pm.num_f_inliers,
                           E=pm.E, F=pm.F, H=pm.H)

    if len(E_idx) >= 5:
        try:
            _, R, t, mask_pose, _ = cv2.recoverPose(pm.E, y0[E_idx], y1[E_idx], eye,
                                                    distanceThresh=MAX_DEPTH_BASELINES)
        except cv2.error:
            R = None
        if R is not None:
            pm.R, pm.t = R, t.reshape(3) / (np.linalg.norm(t) or 1.0)
            in_front = _mask(mask_pose, len(E_idx))
            if pm.model == "H":
                # A plane allows two essential matrices and the five-point RANSAC may return
                # the wrong one, whose best candidate has only about half of the points in
                # front: take the pose from the homography's decompositions when more points
                # fit it (see prefer_homography_pose). A pure rotation keeps a near-zero
                # triangulation angle whichever pose is taken (the angle depends on R only).
                R_h, t_h, in_front_h = prefer_homography_pose(
                    pm.R, pm.t, in_front, y0[E_idx], y1[E_idx], thr_norm, seed + 3)
                if R_h is not pm.R:
                    pm.R, pm.t, in_front = R_h, t_h, in_front_h
                    pm.E = essential_from_pose(pm.R, pm.t)
                    if known:
                        F = K1i.T @ pm.E @ K0i
                        pm.F = F / (np.linalg.norm(F) or 1.0)
            front = E_idx[in_front]
            if len(front):
                angles = triangulation_angles(y0[front], y1[front], pm.R)
                pm.median_tri_angle_deg = float(np.median(angles))
    return pm


# --- one pair (in a worker thread) ---------------------------------------------------------
def pair_seed(name0: str, name1: str, seed: int) -> int:
    return zlib.crc32(f"{seed}\0{name0}\0{name1}".encode()) & 0x3FFFFFFF


class _PairWorker:
    """Matches and verifies pairs, reading features.h5 itself (an LRU cache of images)."""

    def __init__(self, features_path: str, cache_size: int = 16):
        self.features = FeatureFile(Path(features_path))
        self.cache: OrderedDict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
        self.cache_size = cache_size
        self.buffer = np.empty(0, np.float32)

    def image(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if name in self.cache:
            self.cache.move_to_end(name)
            return self.cache[name]
        im = self.features.image(name, descriptors=True)
        f = normalized_descriptors(im.descriptors)
        entry = (im.keypoints, f, np.ascontiguousarray(f.T))
        self.cache[name] = entry
        while len(self.cache) > self.cache_size:
            self.cache.popitem(last=False)
        return entry

    def run(self, task: dict[str, Any]) -> tuple[PairMatches, float, float]:
        t0 = time.perf_counter()
        kp0, f0, _ = self.image(task["name0"])
        kp1, f1, f1T = self.image(task["name1"])
        need = min(BLOCK_ROWS, max(len(f0), 1)) * len(f1)
        if self.buffer.size < need:
            self.buffer = np.empty(need, np.float32)
        putative = match_descriptors(f0, f1, task["ratio"], task["mutual"], f1T=f1T,
                                     buffer=self.buffer)
        t1 = time.perf_counter()
        pm = verify_pair(kp0, kp1, putative, task["cam0"], task["cam1"], task["verify"],
                         task["seed"], task["name0"], task["name1"])
        pm.key = task["key"]
        return pm, t1 - t0, time.perf_counter() - t1

    def close(self) -> None:
        self.features.close()


# --- the stage ----------------------------------------------------------------------------
def matching_options(opts: MatchOptions, seed: int) -> dict[str, Any]:
    """The options a pair's result depends on (not the pair selection, not jobs)."""
    return {"ratio": float(opts.ratio), "mutual": bool(opts.mutual),
            "max_error": float(opts.max_error), "confidence": float(opts.confidence),
            "min_inliers": int(opts.min_inliers), "max_h_ratio": MAX_H_INLIER_RATIO,
            "max_iterations": MAX_RANSAC_ITERATIONS, "seed": int(seed), "matcher": MATCHER,
            "usac": [int(USAC_E), int(USAC_F), int(USAC_H)],
            "opencv": cv2.__version__}


def _camera_key(cam: CameraPrior) -> list[Any]:
    return [cam.model, [float(p) for p in cam.params], bool(cam.known)]


# Part of every pair's key: a change of the verification's results invalidates re-use.
VERIFIER_VERSION = 2


def pair_key(name0: str, name1: str, hash0: str, hash1: str, cam0: CameraPrior,
             cam1: CameraPrior, detect_options: dict[str, Any],
             match_options: dict[str, Any]) -> str:
    data = [name0, name1, hash0, hash1, _camera_key(cam0), _camera_key(cam1), detect_options,
            match_options, VERIFIER_VERSION]
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def run(ws: Workspace, opts: Options, ctx: StageContext = DEFAULT_CONTEXT) -> dict[str, Any]:
    """Match the images of ``ws.features_path`` into ``ws.matches_path``."""
    timer = Timer()
    t_start = time.perf_counter()
    mopts, progress = opts.match, ctx.progress
    mopts.check()
    seed = PAIR_SEED
    ws.require(ws.features_path, "detect")
    match_opts = matching_options(mopts, seed)
    verify = VerifyOptions(max_error=mopts.max_error, confidence=mopts.confidence,
                           min_inliers=mopts.min_inliers)

    with timer("read"), FeatureFile(ws.features_path) as ff:
        names = ff.names()
        cameras = ff.cameras()
        images = {n: ff.image(n, descriptors=False) for n in names}
        detect_options, features_hash = ff.detect_options, ff.features_hash
    for im in images.values():
        if im.camera_id not in cameras:
            raise SfmError(f"{ws.features_path} is corrupted (image {im.name} has camera "
                           f"{im.camera_id}, not in cameras/): run `sfm detect`")
    if len(names) < 2:
        raise SfmError(f"{ws.features_path} has {len(names)} image(s): matching needs two")

    with timer("pairs"):
        pairs = select_pairs(names, mopts.pairs, mopts.overlap)
    if not pairs:
        raise SfmError(f"no image pairs to match ({mopts.pairs})")

    old: MatchFile | None = None
    if ws.matches_path.exists():
        try:
            old = MatchFile(ws.matches_path)
        except SfmError as err:
            log.info("recomputing all pairs: %s", err)

    tasks: list[dict[str, Any]] = []
    reused: dict[tuple[str, str], PairMatches] = {}
    read_seconds = 0.0
    for a, b in pairs:
        cam0, cam1 = cameras[images[a].camera_id], cameras[images[b].camera_id]
        key = pair_key(a, b, images[a].content_hash, images[b].content_hash, cam0, cam1,
                       detect_options, match_opts)
        if old is not None and old.pair_key(a, b) == key:
            try:  # read now: a damaged pair is computed again rather than failing later
                t0 = time.perf_counter()
                reused[a, b] = old.pair(a, b)
                read_seconds += time.perf_counter() - t0
                continue
            except SfmError as err:
                log.warning("recomputing pair %s %s: %s", a, b, err)
        tasks.append({"name0": a, "name1": b, "cam0": cam0, "cam1": cam1, "key": key,
                      "ratio": mopts.ratio, "mutual": mopts.mutual, "verify": verify,
                      "seed": pair_seed(a, b, seed)})

    jobs = resolve_jobs(mopts.jobs, len(tasks))
    num_reused = len(reused)
    stats = {"matching": 0.0, "verification": 0.0, "wait": 0.0, "reuse": read_seconds}
    configs = {c: 0 for c in ("calibrated", "uncalibrated", "planar_or_panoramic", "degenerate")}
    totals = {"putative": 0, "inliers": 0, "verified": 0, "with_pose": 0}
    bar = progress_task(progress, "match", len(pairs))

    def computed() -> Iterator[tuple[PairMatches, float, float]]:
        if not tasks:
            return
        local, workers = threading.local(), []  # each thread's own _PairWorker (HDF5 handle)

        def run_task(task: dict[str, Any]) -> tuple[PairMatches, float, float]:
            if not hasattr(local, "worker"):
                local.worker = _PairWorker(str(ws.features_path))
                workers.append(local.worker)
            return local.worker.run(task)

        pool = ThreadPoolExecutor(max_workers=jobs)
        try:
            yield from pool.map(run_task, tasks)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
            for worker in workers:
                worker.close()

    def results() -> Iterator[PairMatches]:
        it = computed()
        for a, b in pairs:
            t0 = time.perf_counter()
            if (a, b) in reused:
                pm = reused.pop((a, b))
                stats["reuse"] += time.perf_counter() - t0
            else:
                pm, t_match, t_verify = next(it)
                stats["matching"] += t_match
                stats["verification"] += t_verify
                stats["wait"] += time.perf_counter() - t0
            configs[pm.config] += 1
            totals["putative"] += pm.num_putative
            totals["inliers"] += pm.num_inliers
            totals["verified"] += int(pm.verified)
            totals["with_pose"] += int(pm.verified and pm.has_pose)
            bar.advance()
            yield pm

    try:
        with timer("match_and_verify"), atomic_path(ws.matches_path) as tmp:
            written = write_matches(tmp, results(), match_opts, features_hash,
                                    attrs={"pairs_mode": mopts.pairs})
            if old is not None:  # before the new file replaces it
                old.close()
                old = None
    finally:
        if old is not None:
            old.close()

    # Disjoint wall-clock parts (they add up to the stage's time): the wait for the workers'
    # results is split into matching and verification in proportion of the workers' times.
    wall = timer.seconds.pop("match_and_verify")
    worker = stats["matching"] + stats["verification"]
    share = stats["matching"] / worker if worker > 0 else 1.0
    timings = dict(timer.seconds)
    timings["matching"] = stats["wait"] * share
    timings["verification"] = stats["wait"] * (1.0 - share)
    timings["reuse"] = stats["reuse"]
    timings["write"] = max(0.0, wall - stats["wait"] - (stats["reuse"] - read_seconds))
    report = {
        "matches_path": str(ws.matches_path),
        "features_hash": features_hash,
        "jobs": jobs,
        "options": opts.as_dict(("match",)),
        "verification": {"E": "USAC_DEFAULT", "F": "USAC_MAGSAC", "H": "USAC_MAGSAC",
                         "max_h_inlier_ratio": MAX_H_INLIER_RATIO,
                         "max_ransac_iterations": MAX_RANSAC_ITERATIONS,
                         "max_depth_baselines": MAX_DEPTH_BASELINES},
        "counts": {
            "images": len(names),
            "pairs": written,
            "pairs_computed": len(tasks),
            "pairs_reused": num_reused,
            "verified_pairs": totals["verified"],
            "pairs_with_pose": totals["with_pose"],
            "putative_total": totals["putative"],
            "inliers_total": totals["inliers"],
            "inliers_mean_verified": (totals["inliers"] / totals["verified"]
                                      if totals["verified"] else 0.0),
            **configs,  # pairs per config: calibrated (E), uncalibrated (F), planar (H), ...
        },
        "timings": timings,
        "seconds_total": time.perf_counter() - t_start,
        "worker_seconds": {"matching": stats["matching"],
                           "verification": stats["verification"]},
    }
    ws.write_report(STAGE, report)
    return report
