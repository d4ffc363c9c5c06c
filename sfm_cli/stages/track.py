"""Stage `track`: the KLT tracker over a sequence -> features.h5 and matches.h5, in place of
detect and match (`sfm run --tracker klt`).

    report = run(ws, opts, StageContext(images=Path("frames")))   # or a video file

The phases (each a part of the report's ``timings``):

- frames: a video given as the images is written to ``WS/frames/`` first
  (:func:`sfm_cli.stages.frames.images_folder`); a folder is read as it is, its images in
  name order being the sequence.
- hash, decode: content hashes of the frames (features.h5 records them, as detect does) and
  their decoding (the next frame in a background thread while the tracker works).
- track: :class:`sfm_cli.features.klt.KltTracker`, frame by frame.
- descriptors: RootSIFT at each frame's tracked positions, in a background thread while the
  tracker goes on (the phase's time is the wait for it) (``cv2.SIFT.compute`` on
  keypoints of size ``descriptor_size``, upright: orientation 0; on the frame halved), so
  that a later retrieval or loop closure can match frames that no track links.
- verification: each pair of keyframes at most ``keyframe_window`` keyframes apart whose
  shared tracks number at least the match stage's ``min_inliers`` is verified as `sfm match`
  verifies a pair (:func:`sfm_cli.features.verification.verify_pair`, the match stage's
  default thresholds): its putative matches are the shared tracks, its inliers those E/F/H
  keeps, with the relative pose and triangulation angle bootstrap reads. Each new
  keyframe's pairs are verified in threads while the tracker goes on.
- loop_closure (with ``loop_closure``): where the camera comes back to a place, no track
  links the keyframes there to those of its first visit. Every ``loop_closure_period``-th
  keyframe is queried for its ``num_neighbors`` most similar keyframes (VLAD of the RootSIFT
  descriptors, :mod:`sfm_cli.features.retrieval`) among those it shares no track with; each
  such pair is matched by its descriptors as `sfm match` matches and verified as above;
  then each inlier is made a match of one image point (:func:`place_loop_matches`): corners
  detected in two visits are the same corner only to a pixel or two, an offset the tracks
  of both visits would carry once the mapper joins them, so where the two keypoints are not
  one point the match goes to a keypoint added where the first one's patch aligns.
- write: features.h5 (every frame; keypoints in track order, then those loop matches added,
  with their ``track_ids`` and whether the frame is a keyframe) and matches.h5 (keyframe
  pairs only), in the layouts of detect and match, renamed into place together, so
  bootstrap, triangulate and register read them unchanged and map the keyframes (the frames
  between them have no pairs); bundle-adjust then localizes the other frames through their
  tracks (:mod:`sfm_cli.sfm.localization`). ``detect_options`` of features.h5 are the
  tracker's options (with ``"tracker": "klt"``), so its features_hash differs from any SIFT
  run's.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import SfmError
from ..features.klt import (
    RANSAC_CONFIDENCE,
    RANSAC_ITERATIONS,
    KltTracker,
    TrackedFrame,
    align_points,
)
from ..features.matching import match_descriptors, normalized_descriptors
from ..features.pairs import loop_closure_pairs
from ..features.retrieval import build_index
from ..features.sift import root_sift
from ..features.verification import VerifyOptions, verify_pair
from ..io.features import (
    FeatureWriter,
    ImageFeatures,
    ImageSize,
    assign_cameras,
    features_fingerprint,
)
from ..io.files import atomic_path
from ..io.images import file_hash, list_images, read_image
from ..io.matches import PairMatches, write_matches
from ..options import MatchOptions, Options, TrackOptions
from ..workspace import Workspace
from .common import DEFAULT_CONTEXT, StageContext, Timer, progress_task, resolve_jobs
from .frames import images_folder
from .match import PAIR_SEED, pair_seed

log = logging.getLogger("sfm_cli")

STAGE = "track"
TIMINGS = ("frames", "list", "hash", "decode", "track", "descriptors", "loop_closure",
           "verification", "write")
TRACKER = f"klt opencv {cv2.__version__}"
DESCRIPTOR_SCALE = 0.5  # descriptors are computed on the frame resized by this
# px: a loop-closure match whose keypoints are one image point to this stays as it is; one
# farther apart goes to the image point (place_loop_matches)
LOOP_MATCH_SAME_POINT = 0.3


def klt_options(opts: TrackOptions) -> dict[str, Any]:
    """The options the keypoints depend on (features.h5's ``detect_options``)."""
    return {"tracker": "klt", **dataclasses.asdict(opts),
            "ransac": [RANSAC_CONFIDENCE, RANSAC_ITERATIONS],
            "descriptor_scale": DESCRIPTOR_SCALE, "detector": TRACKER}


def _images_dir(ws: Workspace, opts: Options, ctx: StageContext) -> Path:
    """The image folder (or the frames of the video) given, or the one of the previous run."""
    if ctx.images is not None:
        return images_folder(ws, Path(ctx.images), opts)
    with contextlib.suppress(OSError, ValueError):
        report = ws.read_report(STAGE)
        if report and report.get("images_dir"):
            return Path(report["images_dir"])
    raise SfmError("no image folder or video given (and no previous `sfm track` run to take "
                   "it from)")


def _gray(img: np.ndarray) -> np.ndarray:
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def frame_features(tracked: TrackedFrame, img: np.ndarray, size: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A frame's keypoints (N, 4) in COLMAP's convention, RootSIFT (N, 128) at them and
    the colours (N, 3) under them."""
    # On the frame halved, where the keypoint's size is halved too: the same descriptor up
    # to the resampling (as SIFT computes a keypoint of octave 1), at a quarter of the cost
    # (a descriptor's cost grows with its window, ~ size^2).
    if not len(tracked.xy):  # a frame without a track (black, say): no keypoints
        return (np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8),
                np.zeros((0, 3), np.uint8))
    gray = cv2.resize(_gray(img), None, fx=DESCRIPTOR_SCALE, fy=DESCRIPTOR_SCALE,
                      interpolation=cv2.INTER_AREA)
    scaled = (tracked.xy + 0.5) * DESCRIPTOR_SCALE - 0.5
    cv_points = [cv2.KeyPoint(float(x), float(y), size * DESCRIPTOR_SCALE, 0.0)
                 for x, y in scaled]
    kept, desc = cv2.SIFT_create().compute(gray, cv_points)
    if desc is None or len(kept) != len(cv_points):
        raise SfmError(f"SIFT dropped {len(cv_points) - len(kept or ())} tracked keypoints of "
                       f"frame {tracked.frame}")
    kp = np.zeros((len(cv_points), 4), np.float32)
    kp[:, :2] = tracked.xy + 0.5
    kp[:, 2] = size / 2.0  # OpenCV's size is the diameter, features.h5 holds sigma
    ix = np.clip(np.floor(kp[:, 0]).astype(np.int64), 0, img.shape[1] - 1)
    iy = np.clip(np.floor(kp[:, 1]).astype(np.int64), 0, img.shape[0] - 1)
    colors = img[iy, ix]
    if colors.ndim == 1:
        colors = np.repeat(colors[:, None], 3, axis=1)
    return kp, root_sift(desc), np.ascontiguousarray(colors, np.uint8)


def shared_tracks(a: TrackedFrame, b: TrackedFrame) -> np.ndarray:
    """The putative matches (L, 2) of two keyframes: the keypoint indices of the tracks both
    see."""
    _, ia, ib = np.intersect1d(a.track_ids, b.track_ids, assume_unique=True,
                               return_indices=True)
    return np.column_stack([ia, ib]).astype(np.int32)


def linked_keyframes(keyframes: list[TrackedFrame]) -> list[tuple[int, int]]:
    """Per keyframe k, the keyframes ``[start, stop)`` that share a track with it: a track
    spans consecutive keyframes, so these are a range around k."""
    counts = [len(k.track_ids) for k in keyframes]
    if not sum(counts):
        return [(k, k + 1) for k in range(len(keyframes))]
    ids = np.concatenate([k.track_ids for k in keyframes])
    owner = np.repeat(np.arange(len(keyframes)), counts)
    _, track = np.unique(ids, return_inverse=True)
    first = np.full(track.max() + 1, len(keyframes))
    last = np.zeros(track.max() + 1, np.int64)
    np.minimum.at(first, track, owner)
    np.maximum.at(last, track, owner)
    start = np.r_[0, np.cumsum(counts)[:-1]]
    return [(int(first[track[s:s + c]].min()), int(last[track[s:s + c]].max()) + 1) if c
            else (k, k + 1) for k, (s, c) in enumerate(zip(start, counts))]


def loop_closure_candidates(keyframes: list[TrackedFrame], names: list[str],
                            descriptors: list[np.ndarray], opts: TrackOptions
                            ) -> list[tuple[int, int]]:
    """Pairs (a, b) of keyframes that no track links, where one is among the
    ``num_neighbors`` most similar keyframes (VLAD of their RootSIFT) of the other, a
    query every ``loop_closure_period`` keyframes: where the camera comes back to a place."""
    index = build_index(names, dict(zip(names, descriptors)).__getitem__)
    return loop_closure_pairs(index, opts.num_neighbors, opts.loop_closure_period,
                              opts.keyframe_window, linked_keyframes(keyframes))


def place_loop_matches(pairs: list[PairMatches], images_dir: Path,
                       features: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
                       track_ids: dict[str, np.ndarray], opts: TrackOptions
                       ) -> dict[str, int]:
    """Each inlier (i, j) of the loop-closure ``pairs`` made a match of one image point, in
    place: keypoint i of the first keyframe (track t) is found in the second by aligning
    its patch from keypoint j (``align_points``). Within ``LOOP_MATCH_SAME_POINT`` px of j
    the match stays; farther (up to ``anchor_max_shift``), it goes to the second keyframe's
    keypoint of track t, appended there (``features`` and ``track_ids`` grow: kp, RootSIFT
    and colour copied from i's) unless the track has one already; an alignment that fails
    drops the match. Counts of the matches kept, moved and dropped."""
    counts = {"kept": 0, "moved": 0, "dropped": 0}
    images: dict[str, np.ndarray] = {}

    def gray(name: str) -> np.ndarray:
        if name not in images:
            if len(images) > 8:  # the pairs come in keyframe order: keep the recent ones
                images.pop(next(iter(images)))
            images[name] = _gray(read_image(images_dir / name)).astype(np.float32)
        return images[name]

    for pm in pairs:
        if not len(pm.inliers):
            continue
        (kp0, desc0, col0), i, j = features[pm.name0], pm.inliers[:, 0], pm.inliers[:, 1]
        kp1 = features[pm.name1][0]
        found, ok = align_points(gray(pm.name0), kp0[i, :2] - 0.5, gray(pm.name1),
                                 kp1[j, :2] - 0.5, opts.anchor_min_zncc)  # OpenCV pixels
        shift = np.linalg.norm(found + 0.5 - kp1[j, :2], axis=1)
        ok &= shift <= opts.anchor_max_shift
        same = ok & (shift <= LOOP_MATCH_SAME_POINT)
        moved = ok & ~same
        ids1 = track_ids[pm.name1]
        slot = {int(t): k for k, t in enumerate(ids1)}
        tracks = track_ids[pm.name0][i]
        new_j = j.copy()
        append = [k for k in np.flatnonzero(moved) if int(tracks[k]) not in slot]
        for n, k in enumerate(append):
            slot[int(tracks[k])] = len(ids1) + n
        new_j[moved] = [slot[int(t)] for t in tracks[moved]]
        if append:
            kp_new = np.column_stack([found[append] + 0.5, kp0[i[append], 2:]])
            kp1, desc1, col1 = features[pm.name1]
            features[pm.name1] = (np.concatenate([kp1, kp_new.astype(kp1.dtype)]),
                                  np.concatenate([desc1, desc0[i[append]]]),
                                  np.concatenate([col1, col0[i[append]]]))
            track_ids[pm.name1] = np.concatenate([ids1, tracks[append]])
        pm.inliers = np.unique(np.column_stack([i, new_j])[ok], axis=0).astype(np.int32)
        # a moved match is a putative one too (the inliers are putative matches)
        pm.putative = np.unique(np.concatenate([pm.putative, pm.inliers]), axis=0
                                ).astype(np.int32)
        counts["kept"] += int(same.sum())
        counts["moved"] += int(moved.sum())
        counts["dropped"] += int((~ok).sum())
    return counts


def _pair_key(features_hash: str, name0: str, name1: str) -> str:
    return hashlib.sha256(json.dumps([features_hash, name0, name1, STAGE]).encode()).hexdigest()


def run(ws: Workspace, opts: Options, ctx: StageContext = DEFAULT_CONTEXT) -> dict[str, Any]:
    """Track the frames of ``ctx.images`` (a folder or a video) into ``ws.features_path`` and
    ``ws.matches_path``."""
    timer, t_start = Timer(), time.perf_counter()
    opts.track.check()
    opts.camera.check()
    params = klt_options(opts.track)
    with timer("frames"):
        images_dir = _images_dir(ws, opts, ctx)
    with timer("list"):
        names = list_images(images_dir)
    if len(names) < 2:
        raise SfmError(f"{images_dir}: tracking needs at least two frames, found {len(names)}")
    with timer("hash"):
        hashes = {n: file_hash(images_dir / n) for n in names}
    with timer("decode"):
        first = read_image(images_dir / names[0])
    h, w = first.shape[:2]
    # every frame has the first one's size (checked below as they are decoded)
    camera_of, cameras = assign_cameras([ImageSize(n, w, h) for n in names], opts.camera)
    tracker = KltTracker(opts.track, cameras[camera_of[names[0]]])
    match = MatchOptions()  # the match stage's default thresholds
    verify = VerifyOptions(min_inliers=match.min_inliers)
    keyframes: list[TrackedFrame] = []
    tracked_frames: list[TrackedFrame] = []
    pending: list[Future] = []  # the descriptors of each frame, computed in the background
    key_names: list[str] = []
    key_pending: list[Future] = []  # the descriptors of the keyframes
    verifying: list[tuple[int, int, Future]] = []  # (keyframe a, keyframe b, its PairMatches)

    def verified(a: int, b: int, putative: np.ndarray | None = None) -> PairMatches:
        """The pair's matches verified; without ``putative``, its descriptors matched."""
        n0, n1 = key_names[a], key_names[b]
        (kp0, desc0, _), (kp1, desc1, _) = key_pending[a].result(), key_pending[b].result()
        if putative is None:
            putative = match_descriptors(normalized_descriptors(desc0),
                                         normalized_descriptors(desc1), match.ratio,
                                         match.mutual)
        return verify_pair(kp0, kp1, putative, cameras[camera_of[n0]], cameras[camera_of[n1]],
                           verify, pair_seed(n0, n1, PAIR_SEED), n0, n1)

    bar = progress_task(ctx.progress, "track", len(names))
    # One thread computes the descriptors of a frame while the tracker goes on to the next
    # (OpenCV releases the GIL); at most two frames wait, so the frames are not all held.
    # Each new keyframe's pairs with the keyframe_window keyframes before it are verified in
    # threads meanwhile too, each seeded by its names (the result does not depend on when).
    with ThreadPoolExecutor(max_workers=1) as background, \
            ThreadPoolExecutor(max_workers=1) as reader, \
            ThreadPoolExecutor(resolve_jobs(opts.match.jobs, len(names))) as verifier:
        # the next frame is decoded while this one is tracked
        upcoming = reader.submit(read_image, images_dir / names[1])
        for k, name in enumerate(names):
            with timer("decode"):  # the wait for the reader only
                img = first if k == 0 else upcoming.result()
            if 0 < k < len(names) - 1:
                upcoming = reader.submit(read_image, images_dir / names[k + 1])
            if img.shape[:2] != (h, w):
                raise SfmError(f"{images_dir / name}: {img.shape[1]}x{img.shape[0]}, the "
                               f"frames before it are {w}x{h}: a sequence has one frame size")
            with timer("track"):
                tracked = tracker.add(_gray(img))
            tracked_frames.append(tracked)
            if len(pending) >= 2:
                with timer("descriptors"):  # the wait for the background thread only
                    pending[-2].result()
            pending.append(background.submit(frame_features, tracked, img,
                                              opts.track.descriptor_size))
            if tracked.keyframe:
                keyframes.append(tracked)
                key_names.append(name)
                key_pending.append(pending[-1])
                b = len(keyframes) - 1
                for a in range(max(0, b - opts.track.keyframe_window), b):
                    putative = shared_tracks(keyframes[a], tracked)
                    if len(putative) >= verify.min_inliers:
                        verifying.append((a, b, verifier.submit(verified, a, b, putative)))
            bar.advance()
        with timer("descriptors"):
            computed = [f.result() for f in pending]
        loop_pairs: list[tuple[int, int]] = []
        if opts.track.loop_closure and len(keyframes) > 1:
            with timer("loop_closure"):
                loop_pairs = loop_closure_candidates(
                    keyframes, key_names, [f.result()[1] for f in key_pending], opts.track)
            verifying += [(a, b, verifier.submit(verified, a, b)) for a, b in loop_pairs]
        with timer("verification"):  # the wait for the verifying threads only
            verifying.sort(key=lambda job: job[:2])  # the pairs in (a, b) order
            pairs = [job.result() for _, _, job in verifying]
    loop_names = {(key_names[a], key_names[b]) for a, b in loop_pairs}
    with timer("loop_closure"):
        at = {name: k for k, name in enumerate(names)}
        frame_features_of = {n: computed[at[n]] for n in key_names}
        frame_tracks = {n: tracked_frames[at[n]].track_ids for n in key_names}
        loop_matches = place_loop_matches(
            [p for p in pairs if (p.name0, p.name1) in loop_names], images_dir,
            frame_features_of, frame_tracks, opts.track)
        for n in key_names:  # the keyframes that loop matches gave keypoints to
            computed[at[n]] = frame_features_of[n]
            tracked_frames[at[n]] = dataclasses.replace(tracked_frames[at[n]],
                                                        track_ids=frame_tracks[n])
    if len(keyframes) < 2:
        raise SfmError(f"{images_dir}: only {len(keyframes)} keyframe(s) in {len(names)} "
                       f"frames (the camera hardly moves?): lower --keyframe-parallax")
    features = [ImageFeatures(name, w, h, hashes[name], 0, float("nan"), kp, desc, colors,
                              track_ids=t.track_ids, keyframe=t.keyframe)
                for name, t, (kp, desc, colors) in zip(names, tracked_frames, computed)]
    key_features = [f for f in features if f.keyframe]
    features_hash = _features_hash(features, params)
    for pm in pairs:
        pm.key = _pair_key(features_hash, pm.name0, pm.name1)
    with timer("write"):
        # Both files renamed into place one right after the other: a kill leaves either the
        # old pair of files or the new one, save for the instant between the two renames.
        with atomic_path(ws.features_path) as f_tmp, atomic_path(ws.matches_path) as m_tmp:
            with FeatureWriter(f_tmp, params) as writer:
                for im in features:
                    writer.add(im)
                written_hash = writer.finish(cameras, camera_of)
            write_matches(m_tmp, pairs, params, written_hash, attrs={"pairs_mode": "klt"})
    report = _report(ws, opts, images_dir, names, keyframes, features, key_features, pairs,
                     tracker, written_hash, cameras)
    report["counts"]["loop_closure_pairs"] = len(loop_pairs)
    report["counts"]["loop_closure_verified"] = sum(
        p.verified for p in pairs if (p.name0, p.name1) in loop_names)
    report["counts"].update({f"loop_closure_matches_{k}": v for k, v in loop_matches.items()})
    report["timings"] = {part: timer.seconds.get(part, 0.0) for part in TIMINGS}
    report["seconds_total"] = time.perf_counter() - t_start
    ws.write_report(STAGE, report)
    return report


def _features_hash(features: list[ImageFeatures], params: dict[str, Any]) -> str:
    return features_fingerprint([(f.name, f.content_hash) for f in features], params)


def _report(ws: Workspace, opts: Options, images_dir: Path, names: list[str],
            keyframes: list[TrackedFrame], features: list[ImageFeatures],
            key_features: list[ImageFeatures], pairs: list[PairMatches],
            tracker: KltTracker, features_hash: str,
            cameras: dict) -> dict[str, Any]:
    """The stage's report but its times."""
    ids = np.concatenate([k.track_ids for k in keyframes])
    per_track = np.bincount(np.unique(ids, return_inverse=True)[1]) if len(ids) else ids
    seen_twice = per_track[per_track >= 2]
    verified = [p for p in pairs if p.verified]
    num_kp = {f.name: f.num_keypoints for f in features}
    stats = tracker.stats
    return {
        "images_dir": str(images_dir.resolve()),
        "features_path": str(ws.features_path),
        "matches_path": str(ws.matches_path),
        "features_hash": features_hash,
        "options": opts.as_dict(("camera", "track")),
        "detector": TRACKER,
        "counts": {
            "frames": len(names),
            "images": len(features),  # every frame: the images of features.h5
            "keyframes": len(key_features),
            "tracks_started": stats.tracks_started,
            "tracks_in_two_keyframes": int(len(seen_twice)),
            "track_length_mean_keyframes": float(seen_twice.mean()) if len(seen_twice) else 0.0,
            "keypoints_total": int(sum(num_kp.values())),
            "keypoints_mean": float(np.mean(list(num_kp.values()))),
            "lost_flow": stats.lost_flow,
            "lost_forward_backward": stats.lost_forward_backward,
            "lost_ransac": stats.lost_ransac,
            "lost_anchor": stats.lost_anchor,
            "cameras": len(cameras),
            "pairs": len(pairs),
            "verified_pairs": len(verified),
            "putative_total": int(sum(p.num_putative for p in pairs)),
            "inliers_total": int(sum(p.num_inliers for p in pairs)),
        },
        "frame_pair_models": stats.ransac_pairs,
        "frames": names,
        "keyframes": [f.name for f in key_features],
        "keypoints_per_image": num_kp,
    }
