"""Stage `match`: descriptor matching and geometric verification of image pairs -> matches.h5.

    report = run(ws, opts)     # reads ws.features_path, writes ws.matches_path

The phases, in order (each a part of the report's ``timings``):

- read: the images and cameras of features.h5.
- pairs: the pairs to match (:func:`sfm_cli.features.pairs.select_pairs`), written to
  WS/pairs.txt. Retrieval (``retrieval``, ``auto`` above ``exhaustive_max_images`` images,
  ``sequential`` with ``loop_closure``) needs the images' global descriptors: read from
  WS/retrieval.h5 when its key (the features' hash and the retrieval's constants) is unchanged,
  made from features.h5 otherwise (the part ``retrieval``). ``spatial``: each image with its
  ``num_neighbors`` nearest by EXIF GPS (:mod:`sfm_cli.features.spatial_pairs`).
- reuse: a pair already in matches.h5 is re-used when its key (content hashes of both images,
  detection options, both camera priors and the matching options) is unchanged; pairs that
  the pair selection no longer lists are dropped from the file.
- resume: the pairs an interrupted run finished are in ``ws.match_checkpoint_dir``, in
  batches (each a small file of matches.h5's format, written atomically, with its checksums);
  a pair whose key is there is taken from it (``counts.pairs_resumed``) as a re-used pair is,
  so matches.h5 has the content of an uninterrupted run. A damaged batch is ignored (its
  pairs are matched again); the folder is removed once matches.h5 is in place.
- matching, verification: the other pairs, over ``match.jobs`` threads, one pair per task:
  :func:`sfm_cli.features.matching.match_descriptors`, then
  :func:`sfm_cli.features.verification.verify_pair`. The wait for the workers' results is
  split between the two in proportion of the workers' times (``worker_seconds``). Exhaustive
  pairs first pass the preemptive test (``preemptive_features``, see :func:`_plan` for their
  keys): a pair whose images' largest features do not match is written without matches
  (``counts.pairs_preempted``).
- write, checkpoint: the pairs, in pair order, written to matches.h5 as they come (bounded
  memory); each computed pair is also kept for the next batch of checkpoints, saved at least
  every CHECKPOINT_SECONDS, at most 5% of the time so far and CHECKPOINT_PAIRS pairs apart.
- transitive rounds (retrieval only, ``transitive_rounds``): once the selected pairs are
  verified, the pairs of images with a verified partner in common, the most shared first
  (:func:`sfm_cli.features.pairs.transitive_pairs`), are matched the same way, appended to
  matches.h5 and WS/pairs.txt, and so on for each round. They depend only on the verified
  pairs before them, so a rerun or a resumed run chooses the same ones and re-uses them.

Every RANSAC of a pair is seeded from the pair's names (:func:`pair_seed`), so a pair's
result does not depend on the other pairs, the pair list or the number of jobs.

Threads, not processes: the matrix products and OpenCV's estimators release the GIL, and a
thread costs nothing to start where a spawned process costs a fraction of a second of imports.
With ``--executor dask`` (``ctx.executor``) the pairs go to the Dask workers in chunks, each
worker reading features.h5 from the shared workspace; the results come back in pair order to
this process, which writes matches.h5 as above.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import logging
import threading
import time
import zlib
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np

from ..errors import SfmError
from ..features.matching import (
    BLOCK_ROWS,
    MATCHER,
    largest_scale,
    match_descriptors,
    normalized_descriptors,
)
from ..features.pairs import (
    Pair,
    pair_mode,
    select_pairs,
    transitive_pairs,
    write_pairs_file,
)
from ..features.retrieval import GlobalIndex, build_index, index_constants
from ..features.spatial_pairs import spatial_pairs
from ..features.verification import (
    ESTIMATORS,
    MAX_DEPTH_BASELINES,
    MAX_H_INLIER_RATIO,
    MAX_RANSAC_ITERATIONS,
    USAC_E,
    USAC_F,
    USAC_H,
    VerifyOptions,
    verify_pair,
)
from ..geometry.geodesy import geodetic_to_enu
from ..io.features import FeatureFile, ImageFeatures
from ..io.files import atomic_path
from ..io.matches import MatchFile, PairMatches, write_matches
from ..io.retrieval import StoredIndex, index_key, read_index, write_index
from ..options import MatchOptions, Options
from ..scene.camera_prior import CameraPrior
from ..workspace import Workspace
from .common import (
    DEFAULT_CONTEXT,
    StageContext,
    Timer,
    progress_task,
    remove_checkpoints,
    resolve_jobs,
    worker_pool,
)

log = logging.getLogger("sfm_cli")

STAGE = "match"
TIMINGS = ("read", "pairs", "retrieval", "matching", "verification", "reuse", "write",
           "checkpoint")
CONFIGS = ("calibrated", "uncalibrated", "planar_or_panoramic", "degenerate")
PAIR_SEED = 0  # mixed with the pair's names into the seed of its RANSACs
# Part of every pair's key: a change of the verification's results invalidates re-use.
VERIFIER_VERSION = 2
# Finished pairs are saved in a batch of checkpoints when CHECKPOINT_PAIRS wait, or when
# CHECKPOINT_SECONDS and CHECKPOINT_SHARE of the stage's time so far have passed since the
# last batch: an interrupt loses at most that much work, a long run writes ~20 + 20 ln(T /
# 20 s) files (a few hundred over days). On sample_data (45 pairs, 7 s) the batches cost 2%
# of the stage (~20 ms each, mostly HDF5's per-file cost), less on longer runs.
CHECKPOINT_PAIRS = 2000
CHECKPOINT_SECONDS = 1.0
CHECKPOINT_SHARE = 0.05
PREEMPTIVE_MAX_COST = 0.25  # of a pair's full matching (see _preemptive_test_applies)


# --- what a pair's result depends on --------------------------------------------------------
def pair_seed(name0: str, name1: str, seed: int) -> int:
    """The seed of a pair's RANSACs, from its names only."""
    return zlib.crc32(f"{seed}\0{name0}\0{name1}".encode()) & 0x3FFFFFFF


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


def pair_key(name0: str, name1: str, hash0: str, hash1: str, cam0: CameraPrior,
             cam1: CameraPrior, detect_options: dict[str, Any],
             match_options: dict[str, Any]) -> str:
    """The key under which a pair's result is re-used (sha256 of all it depends on)."""
    data = [name0, name1, hash0, hash1, _camera_key(cam0), _camera_key(cam1), detect_options,
            match_options, VERIFIER_VERSION]
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


# --- read -----------------------------------------------------------------------------------
@dataclass
class _Features:
    """What matching needs of features.h5 besides the keypoints and descriptors."""

    names: list[str]
    cameras: dict[int, CameraPrior]
    images: dict[str, ImageFeatures]  # without descriptors
    detect_options: dict[str, Any]
    features_hash: str

    def camera(self, name: str) -> CameraPrior:
        return self.cameras[self.images[name].camera_id]


def _read_features(path: Path) -> _Features:
    with FeatureFile(path) as ff:
        names = ff.names()
        features = _Features(names, ff.cameras(),
                             {n: ff.image(n, descriptors=False) for n in names},
                             ff.detect_options, ff.features_hash)
    for im in features.images.values():
        if im.camera_id not in features.cameras:
            raise SfmError(f"{path} is corrupted (image {im.name} has camera "
                           f"{im.camera_id}, not in cameras/): run `sfm detect`")
    if len(names) < 2:
        raise SfmError(f"{path} has {len(names)} image(s): matching needs two")
    return features


# --- pairs ----------------------------------------------------------------------------------
def _gps_pairs(features: _Features, mopts: MatchOptions) -> list[Pair]:
    """``spatial`` pairs: each image with its nearest by EXIF GPS positions (ENU metres)."""
    lla = np.array([features.images[n].gps or (np.nan,) * 3 for n in features.names])
    missing = [n for n, row in zip(features.names, lla) if np.isnan(row[:2]).any()]
    if len(missing) > len(lla) - 2:
        raise SfmError(f"--pairs spatial: {len(lla) - len(missing)} image(s) have an EXIF GPS "
                       "position, at least 2 are needed")
    if missing:
        log.warning("--pairs spatial: %d image(s) have no GPS position and get no pairs: %s",
                    len(missing), ", ".join(missing[:10]) + (" ..." if len(missing) > 10 else ""))
    known = ~np.isnan(lla[:, :2]).any(axis=1)
    no_alt = known & np.isnan(lla[:, 2])
    lla[no_alt, 2] = np.nanmean(lla[known, 2]) if (known & ~no_alt).any() else 0.0
    enu = np.full_like(lla, np.nan)
    enu[known] = geodetic_to_enu(lla[known], lla[known].mean(axis=0))
    return spatial_pairs(features.names, enu, mopts.num_neighbors)


def _global_index(ws: Workspace, features: _Features, timer: Timer, info: dict[str, Any]
                  ) -> GlobalIndex:
    """The global descriptors of the sorted images: WS/retrieval.h5's when its key matches,
    else made from features.h5 and stored there."""
    names = sorted(features.names)
    key = index_key(features.features_hash, index_constants())
    with timer("retrieval"):
        stored = read_index(ws.retrieval_path, key)
        if stored is not None and stored.names == names:
            info["index"] = "reused"
            return GlobalIndex(stored.names, stored.vocabulary, stored.vectors)
        with FeatureFile(ws.features_path) as ff:
            index = build_index(names, lambda name: ff.image(name).descriptors)
        with atomic_path(ws.retrieval_path) as tmp:
            write_index(tmp, StoredIndex(index.names, index.vocabulary, index.vectors), key)
        info["index"] = "built"
        return index


def _pairs(ws: Workspace, features: _Features, mopts: MatchOptions, timer: Timer
           ) -> tuple[list[Pair], dict[str, Any]]:
    """The pairs to match, written to WS/pairs.txt, and what the report says of them."""
    n = len(features.names)
    info: dict[str, Any] = {"mode": pair_mode(n, mopts), "index": None}
    if info["mode"] == "spatial":
        pairs = _gps_pairs(features, mopts)
    else:
        pairs = select_pairs(features.names, mopts,
                             index=lambda: _global_index(ws, features, timer, info))
    if not pairs:
        raise SfmError(f"no image pairs to match ({mopts.pairs})")
    with atomic_path(ws.pairs_path) as tmp:
        write_pairs_file(tmp, pairs)
    info["fraction_of_all"] = len(pairs) / (n * (n - 1) // 2)
    log.info("pairs: %s, %d of the %d pairs of %d images (%.1f%%)", info["mode"], len(pairs),
             n * (n - 1) // 2, n, 100 * info["fraction_of_all"])
    return pairs, info


# --- reuse ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class _PairTask:
    """One pair to match and verify, with all its result depends on."""

    name0: str
    name1: str
    cam0: CameraPrior
    cam1: CameraPrior
    key: str
    ratio: float
    mutual: bool
    verify: VerifyOptions
    seed: int
    preemptive_features: int = 0  # 0: matched fully
    preemptive_matches: int = 0
    skipped_key: str = ""  # the key of the pair when the preemptive test skips it
    stored: PairMatches | None = None  # its full result, kept if it passes the test
    stored_from: str = ""  # "reused" (matches.h5) or "resumed" (the checkpoints)


@dataclass
class _Plan:
    """What the reuse phase decided: the pairs to compute and those already computed."""

    tasks: list[_PairTask]                      # the pairs to compute, in pair order
    reused: dict[Pair, PairMatches]             # the pairs read from the existing matches.h5
                                                # or from the checkpoints
    resumed: int = 0                            # how many of them from the checkpoints


def _preemptive_test_applies(num_features0: int, num_features1: int, test_features: int
                             ) -> bool:
    """Whether a pair of images with these many features goes through the preemptive test
    of ``test_features``: both have more, and the test costs at most PREEMPTIVE_MAX_COST of
    their full matching. Below, a pair the test keeps (all, on images of 1,200-1,900
    features: kermit, the temple) pays for both: templeSparseRing's matching 0.67 -> 0.92 s."""
    return min(num_features0, num_features1) > test_features > 0 and \
        test_features**2 <= PREEMPTIVE_MAX_COST * num_features0 * num_features1


def _plan(ws: Workspace, features: _Features, pairs: list[Pair], mopts: MatchOptions,
          match_opts: dict[str, Any]) -> _Plan:
    """Which pairs the existing matches.h5 or the checkpoints hold with an unchanged key (read
    now: a damaged pair is computed again rather than failing later), and the tasks of the
    others.

    A pair's key is that of its full matching, whatever the pair mode. A pair the preemptive
    test can skip (see :func:`_preemptive_test_applies`) has a second key, of the
    test's options, under which a skipped pair is stored. A stored full result of such a pair
    goes to a task that runs the test again and keeps it only if the pair passes: the pairs
    then are those a fresh run gives, and the full results are shared between modes."""
    verify = VerifyOptions(max_error=mopts.max_error, confidence=mopts.confidence,
                           min_inliers=mopts.min_inliers)
    preemptive_opts = {**match_opts, "preemptive": [mopts.preemptive_features,
                                                    mopts.preemptive_matches]}
    plan = _Plan([], {})
    keys: dict[Pair, str] = {}
    skipped_keys: dict[Pair, str] = {}  # the key of a skipped pair, where the test applies
    for a, b in pairs:
        names = (a, b, features.images[a].source_hash, features.images[b].source_hash,
                 features.camera(a), features.camera(b), features.detect_options)
        keys[a, b] = pair_key(*names, match_opts)
        if _preemptive_test_applies(features.images[a].num_keypoints,
                                    features.images[b].num_keypoints, mopts.preemptive_features):
            skipped_keys[a, b] = pair_key(*names, preemptive_opts)
    stored: dict[Pair, PairMatches] = {}
    with contextlib.ExitStack() as stack:
        old = _old_matches(ws, stack)
        for pair, key in keys.items():
            if old is not None and old.pair_key(*pair) in (key, skipped_keys.get(pair)):
                try:
                    stored[pair] = old.pair(*pair)
                except SfmError as err:
                    log.warning("recomputing pair %s %s: %s", *pair, err)
    left = {key: pair for pair, key in [*keys.items(), *skipped_keys.items()]
            if pair not in stored}
    resumed = _resume(ws.match_checkpoint_dir, left)
    for key, pm in resumed.items():
        stored[left[key]] = pm
    for pair in pairs:
        pm = stored.get(pair)
        if pm is not None and (pair not in skipped_keys or pm.key == skipped_keys[pair]):
            plan.reused[pair] = pm  # a full result the test cannot touch, or a skipped pair
            plan.resumed += int(pm.key in resumed)
            continue
        a, b = pair
        origin = "" if pm is None else "resumed" if pm.key in resumed else "reused"
        plan.tasks.append(_PairTask(a, b, features.camera(a), features.camera(b), keys[pair],
                                    mopts.ratio, mopts.mutual, verify,
                                    pair_seed(a, b, PAIR_SEED),
                                    mopts.preemptive_features if pair in skipped_keys else 0,
                                    mopts.preemptive_matches, skipped_keys.get(pair, ""), pm,
                                    origin))
    return plan


def _resume(folder: Path, wanted: dict[str, Pair]) -> dict[str, PairMatches]:
    """The pairs of ``wanted`` (key -> pair) that the checkpoints of an interrupted run hold,
    by key; a damaged batch or pair is skipped with a warning (matched again)."""
    found: dict[str, PairMatches] = {}
    if not wanted or not folder.is_dir():
        return found
    for path in sorted(folder.glob("*.h5")):
        try:
            mf = MatchFile(path)
        except SfmError as err:
            log.warning("ignoring the damaged checkpoint %s (%s): its pairs are matched again",
                        path, err)
            continue
        with mf:
            for a, b in mf.keys():
                key = mf.pair_key(a, b)
                if wanted.get(key) != (a, b) or key in found:
                    continue
                try:
                    found[key] = mf.pair(a, b)
                except SfmError as err:  # a damaged chunk: only its pairs are matched again
                    log.warning("matching %s %s again: %s", a, b, err)
    if found:
        log.info("resuming an interrupted match: %d pair(s) from %s", len(found), folder)
    return found


def _old_matches(ws: Workspace, stack: contextlib.ExitStack) -> MatchFile | None:
    """The existing matches.h5, open until ``stack`` closes; None if there is none usable."""
    if not ws.matches_path.exists():
        return None
    try:
        return stack.enter_context(MatchFile(ws.matches_path))
    except SfmError as err:
        log.info("recomputing all pairs: %s", err)
        return None


# --- match and verify (in worker threads) ---------------------------------------------------
@dataclass
class _CachedImage:
    keypoints: np.ndarray
    descriptors: np.ndarray  # unit rows (N, 128)
    descriptors_T: np.ndarray  # their transpose, contiguous
    largest: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    def largest_features(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """The descriptors of the ``count`` largest-scale keypoints, and their transpose."""
        if count not in self.largest:
            f = self.descriptors[largest_scale(self.keypoints, count)]
            self.largest[count] = (f, np.ascontiguousarray(f.T))
        return self.largest[count]


class _PairResult(NamedTuple):
    matches: PairMatches
    matching_s: float
    verification_s: float
    preempted: bool  # skipped by the preemptive test: no matches, no verification
    kept: str = ""  # the task's stored full result kept after the test: where it was from


class _PairWorker:
    """Matches and verifies pairs, reading features.h5 itself (an LRU cache of images)."""

    def __init__(self, features_path: Path, cache_size: int = 16):
        self.features = FeatureFile(features_path)
        self.cache: OrderedDict[str, _CachedImage] = OrderedDict()
        self.cache_size = cache_size
        self.buffer = np.empty(0, np.float32)

    def image(self, name: str) -> _CachedImage:
        if name in self.cache:
            self.cache.move_to_end(name)
            return self.cache[name]
        im = self.features.image(name, descriptors=True)
        f = normalized_descriptors(im.descriptors)
        entry = _CachedImage(im.keypoints, f, np.ascontiguousarray(f.T))
        self.cache[name] = entry
        while len(self.cache) > self.cache_size:
            self.cache.popitem(last=False)
        return entry

    def preempted(self, task: _PairTask, im0: _CachedImage, im1: _CachedImage) -> bool:
        """VisualSFM's preemptive test: the ``preemptive_features`` largest-scale features
        of each image give fewer than ``preemptive_matches`` putative matches (0: no test)."""
        count = task.preemptive_features
        if not count:
            return False
        f0, _ = im0.largest_features(count)
        f1, f1T = im1.largest_features(count)
        found = match_descriptors(f0, f1, task.ratio, task.mutual, f1T=f1T)
        return len(found) < task.preemptive_matches

    def run(self, task: _PairTask) -> _PairResult:
        """The pair's verified matches, the seconds of matching and of verification."""
        t0 = time.perf_counter()
        im0, im1 = self.image(task.name0), self.image(task.name1)
        if self.preempted(task, im0, im1):
            pm = PairMatches(task.name0, task.name1, key=task.skipped_key)
            return _PairResult(pm, time.perf_counter() - t0, 0.0, True)
        if task.stored is not None:
            return _PairResult(task.stored, time.perf_counter() - t0, 0.0, False,
                               task.stored_from)
        need = min(BLOCK_ROWS, max(len(im0.descriptors), 1)) * len(im1.descriptors)
        if self.buffer.size < need:
            self.buffer = np.empty(need, np.float32)
        putative = match_descriptors(im0.descriptors, im1.descriptors, task.ratio, task.mutual,
                                     f1T=im1.descriptors_T, buffer=self.buffer)
        t1 = time.perf_counter()
        pm = verify_pair(im0.keypoints, im1.keypoints, putative, task.cam0, task.cam1,
                         task.verify, task.seed, task.name0, task.name1)
        pm.key = task.key
        return _PairResult(pm, t1 - t0, time.perf_counter() - t1, False)

    def close(self) -> None:
        self.features.close()


class _ThreadWorkers:
    """One :class:`_PairWorker` per thread (each its own HDF5 handle), made on first use."""

    def __init__(self, features_path: Path):
        self.features_path = features_path
        self.local = threading.local()
        self.workers: list[_PairWorker] = []

    def __call__(self, task: _PairTask) -> _PairResult:
        if not hasattr(self.local, "worker"):
            self.local.worker = _PairWorker(self.features_path)
            self.workers.append(self.local.worker)
        return self.local.worker.run(task)

    def close(self) -> None:
        for worker in self.workers:
            worker.close()


def _match_chunk(features_path: str, tasks: list[_PairTask]
                 ) -> list[_PairResult]:
    """The results of a chunk of pairs, on a Dask worker (one feature cache per chunk)."""
    worker = _PairWorker(Path(features_path))
    try:
        return [worker.run(task) for task in tasks]
    finally:
        worker.close()


def _computed(features_path: Path, tasks: list[_PairTask], jobs: int, executor: Any = None
              ) -> Iterator[_PairResult]:
    """The results of ``tasks`` in their order, computed by ``jobs`` threads or by the
    workers of ``executor``; closing the iterator early cancels the queued tasks."""
    if not tasks:
        return
    if executor is not None:
        chunk = functools.partial(_match_chunk, str(features_path.resolve()))
        yield from executor.map_chunks(chunk, tasks)
        return
    workers = _ThreadWorkers(features_path)
    pool = worker_pool(jobs, threads=True)
    try:
        yield from pool.map(workers, tasks)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        workers.close()


# --- write ----------------------------------------------------------------------------------
@dataclass
class _Tally:
    """Counts of the pairs written, and the workers' summed times."""

    configs: dict[str, int] = field(default_factory=lambda: dict.fromkeys(CONFIGS, 0))
    totals: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ("putative", "inliers", "verified", "with_pose"), 0))
    worker_seconds: dict[str, float] = field(default_factory=lambda: {"matching": 0.0,
                                                                       "verification": 0.0})
    preempted: int = 0  # pairs the preemptive test skipped
    # stored full results kept after the preemptive test: re-used, or resumed
    kept: dict[str, int] = field(default_factory=lambda: {"reused": 0, "resumed": 0})

    def add(self, pm: PairMatches) -> None:
        self.configs[pm.config] += 1
        self.totals["putative"] += pm.num_putative
        self.totals["inliers"] += pm.num_inliers
        self.totals["verified"] += int(pm.verified)
        self.totals["with_pose"] += int(pm.verified and pm.has_pose)


class _Checkpoints:
    """Computed pairs, saved in batches to the checkpoint folder (see CHECKPOINT_PAIRS): each
    batch one file of matches.h5's format, named by the sha256 of its pairs' keys."""

    def __init__(self, folder: Path, match_opts: dict[str, Any], features_hash: str):
        self.folder, self.match_opts, self.features_hash = folder, match_opts, features_hash
        self.pending: list[PairMatches] = []
        self.started = self.last = time.perf_counter()

    def add(self, pm: PairMatches) -> None:
        self.pending.append(pm)
        now = time.perf_counter()
        every = max(CHECKPOINT_SECONDS, CHECKPOINT_SHARE * (now - self.started))
        if len(self.pending) >= CHECKPOINT_PAIRS or now - self.last >= every:
            self.save()

    def save(self) -> None:
        if not self.pending:
            return
        name = hashlib.sha256("\n".join(pm.key for pm in self.pending).encode()).hexdigest()
        self.folder.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.folder / f"{name}.h5") as tmp:
            write_matches(tmp, self.pending, self.match_opts, self.features_hash,
                          attrs={"checkpoint": True})
        self.pending = []
        self.last = time.perf_counter()


def _in_pair_order(pairs: list[Pair], plan: _Plan,
                   computed: Iterator[_PairResult], tally: _Tally,
                   timer: Timer, bar: Any, checkpoints: _Checkpoints) -> Iterator[PairMatches]:
    """Every pair's result in pair order: re-used ones from ``plan``, the others as the
    workers deliver them (the time waited for them is the timer's ``wait``), each of those
    also to the checkpoints."""
    for pair in pairs:
        if pair in plan.reused:
            with timer("reuse"):
                pm = plan.reused.pop(pair)
        else:
            with timer("wait"):
                pm, t_match, t_verify, preempted, kept = next(computed)
            tally.worker_seconds["matching"] += t_match
            tally.worker_seconds["verification"] += t_verify
            tally.preempted += int(preempted)
            if kept:
                tally.kept[kept] += 1
            with timer("checkpoint"):
                checkpoints.add(pm)
        tally.add(pm)
        bar.advance()
        yield pm


def _timings(timer: Timer, tally: _Tally) -> dict[str, float]:
    """Disjoint wall-clock parts (they add up to the stage's time): the wait for the workers'
    results split into matching and verification in proportion of the workers' times."""
    seconds = dict(timer.seconds)
    wait = seconds.pop("wait", 0.0)
    worker = tally.worker_seconds["matching"] + tally.worker_seconds["verification"]
    share = tally.worker_seconds["matching"] / worker if worker > 0 else 1.0
    seconds["matching"], seconds["verification"] = wait * share, wait * (1.0 - share)
    return {part: seconds.get(part, 0.0) for part in TIMINGS}


# --- the stage ----------------------------------------------------------------------------
@dataclass
class _Rounds:
    """The pairs of every round (the selected ones, then each transitive round's) and what
    was computed, re-used and resumed of them."""

    pairs: list[Pair] = field(default_factory=list)
    verified: list[Pair] = field(default_factory=list)
    per_round: list[int] = field(default_factory=list)
    computed: int = 0
    reused: int = 0
    resumed: int = 0
    jobs: int = 1


def _transitive(features: _Features, rounds: _Rounds, mopts: MatchOptions) -> list[Pair]:
    """The next round's pairs: those the verified pairs so far suggest
    (:func:`sfm_cli.features.pairs.transitive_pairs`), in the order of the sorted names."""
    names = sorted(features.names)
    index = {name: i for i, name in enumerate(names)}
    found = transitive_pairs(len(names), [(index[a], index[b]) for a, b in rounds.verified],
                             [(index[a], index[b]) for a, b in rounds.pairs],
                             mopts.transitive_per_image)
    return [(names[i], names[j]) for i, j in found]


def _all_rounds(ws: Workspace, features: _Features, pairs: list[Pair], num_rounds: int,
                mopts: MatchOptions, match_opts: dict[str, Any], ctx: StageContext,
                timer: Timer, tally: _Tally, rounds: _Rounds) -> Iterator[PairMatches]:
    """Every pair's result: the selected ``pairs``, then up to ``num_rounds`` rounds of
    transitive pairs, each chosen once the previous round is verified; each round re-uses
    the pairs of matches.h5 and of the checkpoints whose key is unchanged."""
    checkpoints = _Checkpoints(ws.match_checkpoint_dir, match_opts, features.features_hash)
    for number in range(num_rounds + 1):
        if number:
            with timer("pairs"):
                pairs = _transitive(features, rounds, mopts)
            if not pairs:
                break
            log.info("pairs: transitive round %d, %d more", number, len(pairs))
        rounds.pairs += pairs
        rounds.per_round.append(len(pairs))
        with timer("reuse"):
            plan = _plan(ws, features, pairs, mopts, match_opts)
        rounds.computed += len(plan.tasks)
        rounds.resumed += plan.resumed
        rounds.reused += len(plan.reused) - plan.resumed
        jobs = resolve_jobs(mopts.jobs, len(plan.tasks)) if ctx.executor is None else \
            ctx.executor.workers
        rounds.jobs = max(rounds.jobs, jobs)
        label = "match" if number == 0 else f"match (transitive {number})"
        bar = progress_task(ctx.progress, label, len(pairs))
        with contextlib.closing(_computed(ws.features_path, plan.tasks, jobs, ctx.executor)
                                ) as computed:
            for pm in _in_pair_order(pairs, plan, computed, tally, timer, bar, checkpoints):
                if pm.verified:
                    rounds.verified.append((pm.name0, pm.name1))
                yield pm


def run(ws: Workspace, opts: Options, ctx: StageContext = DEFAULT_CONTEXT) -> dict[str, Any]:
    """Match the images of ``ws.features_path`` into ``ws.matches_path``: read, pairs, reuse,
    match and verify (then the transitive rounds, for retrieval), write."""
    timer, t_start = Timer(), time.perf_counter()
    mopts = opts.match
    mopts.check()
    ws.require(ws.features_path, "detect")
    with timer("read"):
        features = _read_features(ws.features_path)
    with timer("pairs"):
        pairs, pairs_info = _pairs(ws, features, mopts, timer)
    if pairs_info["mode"] != "exhaustive":  # chosen pairs are worth matching in full
        mopts = dataclasses.replace(mopts, preemptive_features=0)
    pairs_info["preemptive_features"] = mopts.preemptive_features
    match_opts = matching_options(mopts, PAIR_SEED)
    num_rounds = mopts.transitive_rounds if pairs_info["mode"] == "retrieval" else 0
    tally, rounds = _Tally(), _Rounds()
    with timer("write"), atomic_path(ws.matches_path) as tmp:
        ordered = _all_rounds(ws, features, pairs, num_rounds, mopts, match_opts, ctx, timer,
                              tally, rounds)
        written = write_matches(tmp, ordered, match_opts, features.features_hash,
                                attrs={"pairs_mode": mopts.pairs})
    with timer("write"):  # every pair matched: WS/pairs.txt lists them all
        if len(rounds.per_round) > 1:
            with atomic_path(ws.pairs_path) as tmp:
                write_pairs_file(tmp, rounds.pairs)
        # matches.h5 is in place: the checkpoints are not needed any more
        remove_checkpoints(ws.match_checkpoint_dir)
    n = len(features.names)
    pairs_info["per_round"] = rounds.per_round
    pairs_info["fraction_of_all"] = len(rounds.pairs) / (n * (n - 1) // 2)
    report = {
        "matches_path": str(ws.matches_path),
        "features_hash": features.features_hash,
        "jobs": rounds.jobs,
        "executor": "local" if ctx.executor is None else "dask",
        "pairs": pairs_info,
        "options": opts.as_dict(("match",)),
        "verification": {**ESTIMATORS, "max_h_inlier_ratio": MAX_H_INLIER_RATIO,
                         "max_ransac_iterations": MAX_RANSAC_ITERATIONS,
                         "max_depth_baselines": MAX_DEPTH_BASELINES},
        "counts": _counts(n, written, rounds.computed, rounds.reused, rounds.resumed, tally),
        "timings": _timings(timer, tally),
        "timings_nested": timer.nested,
        "seconds_total": time.perf_counter() - t_start,
        "worker_seconds": tally.worker_seconds,
    }
    ws.write_report(STAGE, report)
    return report


def _counts(images: int, written: int, computed: int, reused: int, resumed: int,
            tally: _Tally) -> dict[str, Any]:
    totals = tally.totals
    return {
        "images": images,
        "pairs": written,
        # a stored full result kept after the preemptive test counts where it came from
        "pairs_computed": computed - sum(tally.kept.values()),
        "pairs_reused": reused + tally.kept["reused"],
        "pairs_resumed": resumed + tally.kept["resumed"],
        "pairs_preempted": tally.preempted,
        "verified_pairs": totals["verified"],
        "pairs_with_pose": totals["with_pose"],
        "putative_total": totals["putative"],
        "inliers_total": totals["inliers"],
        "inliers_mean_verified": (totals["inliers"] / totals["verified"]
                                  if totals["verified"] else 0.0),
        **tally.configs,  # pairs per config: calibrated (E), uncalibrated (F), planar (H), ...
    }
