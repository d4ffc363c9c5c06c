"""Video input (`sfm frames`, `sfm run VIDEO`), the KLT tracker (`sfm track`, `--tracker klt`)
and the trajectory error of `sfm evaluate`, on small synthetic sequences rendered in the test
(``synthetic_video``: 320x240, a few px of motion per frame)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import detect_images, sfm
from synthetic_video import (
    circle_poses,
    poses,
    render_loop,
    render_sequence,
    texture,
    write_frames,
    write_k,
    write_video,
)

from sfm_cli.commands import doctor, export
from sfm_cli.errors import SfmError
from sfm_cli.evaluation.metrics import evaluate_poses, trajectory_error
from sfm_cli.features.frames import blur_scores, frame_indices
from sfm_cli.features.klt import KltTracker, TrackedFrame, align_points, cell_medians
from sfm_cli.geometry.rotation import rotation_angle_deg
from sfm_cli.io.colmap_model import read_model
from sfm_cli.io.features import read_features
from sfm_cli.io.matches import read_matches
from sfm_cli.io.trajectory import TIMES_FILE, read_tum
from sfm_cli.options import Options, TrackOptions
from sfm_cli.scene.camera_prior import CameraPrior
from sfm_cli.stages import frames, pipeline, track
from sfm_cli.stages.common import StageContext
from sfm_cli.stages.registry import BY_NAME
from sfm_cli.workspace import Workspace


@pytest.fixture(scope="module")
def sequence():
    """20 frames and their poses, rendered once for the module."""
    return render_sequence(20)


def klt_options(k_file: Path, **track) -> Options:
    opts = Options()
    opts.pipeline.tracker = "klt"
    opts.camera.intrinsics = str(k_file)
    opts.track = dataclasses.replace(opts.track, **{"keyframe_parallax": 8.0, **track})
    return opts


def relative_rotation_errors(model: Path, n: int, truth=poses) -> list[float]:
    """Rotation error (deg) of each image relative to the first one of the model."""
    gt = {f"{k:06d}.png": p for k, p in enumerate(truth(n))}
    images = sorted(read_model(model).images.values(), key=lambda im: im.name)
    first = images[0]
    return [rotation_angle_deg(im.R @ first.R.T, gt[im.name][0] @ gt[first.name][0].T)
            for im in images[1:]]


# --- frames -----------------------------------------------------------------------------------
def test_frame_indices_are_chosen_by_index():
    assert frame_indices(10, 30.0) == list(range(10))
    assert frame_indices(10, 30.0, num_frames=4) == [0, 3, 6, 9]
    assert frame_indices(90, 30.0, fps=10.0) == list(range(0, 90, 3))
    assert frame_indices(10, 30.0, fps=60.0) == list(range(10))  # not more than the video has


def test_blur_is_measured_against_the_neighbours():
    scores = blur_scores(np.array([100.0, 110.0, 30.0, 105.0, 95.0]))
    assert scores[2] > 0.6 and np.all(scores[[0, 1, 3, 4]] < 0.3)


def test_frames_of_an_mp4_are_reproducible_and_blurred_ones_dropped(tmp_path, sequence):
    images = [f.copy() for f in sequence[0][:10]]
    images[4] = cv2.GaussianBlur(images[4], (0, 0), 4.0)
    video = write_video(tmp_path / "clip.mp4", images)
    opts = Options().frames
    report = frames.run(video, tmp_path / "a", opts)
    names = sorted(p.name for p in (tmp_path / "a").glob("*.png"))
    assert names == report["frames"] and "000004.png" not in names and len(names) == 9
    assert report["counts"]["blurred_dropped"] == 1
    # beside them, the presentation time of each (10 frames a second)
    times = json.loads((tmp_path / "a" / TIMES_FILE).read_text())["times"]
    assert sorted(times) == names
    np.testing.assert_allclose([times[n] for n in names], [int(n[:6]) / 10 for n in names])
    frames.run(video, tmp_path / "b", opts)
    for name in names:  # the same frames, pixel for pixel, on a second run
        assert np.array_equal(cv2.imread(str(tmp_path / "a" / name)),
                              cv2.imread(str(tmp_path / "b" / name)))
    every = frames.run(video, tmp_path / "c", dataclasses.replace(opts, max_blur=1.0,
                                                                   num_frames=5))
    assert every["frames"] == ["000000.png", "000002.png", "000004.png", "000007.png",
                               "000009.png"]


def test_a_file_that_is_not_a_video_is_a_clear_error(tmp_path):
    fake = tmp_path / "notes.mp4"
    fake.write_text("not a video\n")
    proc = sfm("frames", fake, "-o", tmp_path / "out", code=1)
    assert "notes.mp4" in proc.stderr and "not a video" in proc.stderr
    with pytest.raises(SfmError, match="holds other files"):
        (tmp_path / "busy").mkdir()
        (tmp_path / "busy" / "keep.txt").write_text("mine")
        frames.run(fake, tmp_path / "busy", Options().frames)


# --- the tracker ------------------------------------------------------------------------------
def _camera() -> CameraPrior:
    from synthetic_video import FOCAL, HEIGHT, WIDTH

    return CameraPrior(1, "PINHOLE", WIDTH, HEIGHT, [FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2],
                       "intrinsics_file", True)


def test_tracks_return_to_where_they_started(sequence):
    """Drift: tracked forward through 8 frames and back, corners end within a fraction of
    a pixel of where they started."""
    gray = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in sequence[0][:8]]
    tracker = KltTracker(TrackOptions(keyframe_parallax=0.0), _camera())
    first = tracker.add(gray[0])
    for g in gray[1:] + gray[-2::-1]:
        last = tracker.add(g)
    assert last is not None  # parallax 0: every frame is a keyframe
    common, i0, i1 = np.intersect1d(first.track_ids, last.track_ids, return_indices=True)
    assert len(common) > 100
    drift = np.linalg.norm(first.xy[i0] - last.xy[i1], axis=1)
    assert np.median(drift) < 0.1 and np.percentile(drift, 90) < 0.5


def test_tracks_under_zoom_stay_on_their_corner_through_the_affine_alignment():
    """Forward motion enlarges the patches: 5 % per frame over 11 frames (1.7 x). The frame-
    to-frame translation chain slides off the corners (1.3 px median in this test when
    written); aligned to their anchor patch under an affine warp, the tracks stay within
    0.05 px."""
    from synthetic_video import texture

    img = cv2.cvtColor(texture(400, 300, np.random.default_rng(3)), cv2.COLOR_BGR2GRAY)
    centre = np.array([230.0, 140.0])

    def warp(k: int) -> np.ndarray:  # zoom about the centre, and a drift of 1.6 px a frame
        s = 1.05 ** k
        return np.array([[s, 0, (1 - s) * centre[0] + 1.5 * k],
                         [0, s, (1 - s) * centre[1] + 0.7 * k]])

    frames = [cv2.warpAffine(img, warp(k), (400, 300), flags=cv2.INTER_CUBIC)
              for k in range(12)]
    camera = CameraPrior(1, "PINHOLE", 400, 300, [300.0, 300.0, 200.0, 150.0], "x", False)
    errors = {}
    for shift in (3.0, 0.0):  # aligned to the anchors, and not
        tracker = KltTracker(TrackOptions(keyframe_parallax=0.0, anchor_max_shift=shift),
                             camera)
        first = tracker.add(frames[0])
        for f in frames[1:]:
            last = tracker.add(f)
        _, i0, i1 = np.intersect1d(first.track_ids, last.track_ids, return_indices=True)
        assert len(i0) > 100
        truth = first.xy[i0] @ warp(11)[:, :2].T + warp(11)[:, 2]
        errors[shift] = np.median(np.linalg.norm(last.xy[i1] - truth, axis=1))
    assert errors[3.0] < 0.05 and errors[0.0] > 0.5


def test_cell_medians_are_numpys_medians_per_cell():
    """The median motion of each grid cell (a new track's first guess) as np.median of the
    cell's values, odd and even counts, float32 kept, NaN for an empty cell."""
    rng = np.random.default_rng(3)
    cells = rng.integers(0, 6, 41)
    cells[cells == 4] = 5  # cell 4 empty
    values = rng.normal(0, 5, (41, 2)).astype(np.float32)
    medians = cell_medians(cells, values, 7)
    assert medians.dtype == np.float32 and medians.shape == (7, 2)
    for c in range(7):
        if (cells == c).any():
            assert np.array_equal(medians[c], np.median(values[cells == c], axis=0))
        else:
            assert np.isnan(medians[c]).all()
    assert {int((cells == c).sum()) % 2 for c in range(7) if (cells == c).any()} == {0, 1}


def test_forward_backward_check_ends_tracks_on_an_unrelated_frame(sequence):
    gray = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in sequence[0][:2]]
    tracker = KltTracker(TrackOptions(), _camera())
    tracker.add(gray[0])
    alive = len(tracker.ids)
    noise = np.random.default_rng(0).integers(0, 256, gray[0].shape).astype(np.uint8)
    tracker.add(noise)
    stats = tracker.stats
    assert stats.lost_forward_backward + stats.lost_flow + stats.lost_ransac > 0.9 * alive
    assert stats.lost_forward_backward > 0


def test_run_with_the_klt_tracker_reconstructs_the_keyframes(tmp_path, sequence):
    write_frames(tmp_path / "frames", sequence[0])
    opts = klt_options(write_k(tmp_path / "K.txt"))
    ws = Workspace(tmp_path / "ws")
    report = pipeline.run(ws, opts, StageContext(images=tmp_path / "frames"))
    assert "track" in report["ran"] and "detect" not in report["ran"]
    keyframes = ws.read_report("track")["keyframes"]
    assert keyframes[0] == "000000.png" and 3 <= len(keyframes) < 20
    fs = read_features(ws.features_path)
    # every frame, keyframe or not, with the track of each keypoint; pairs of keyframes only
    assert len(fs.images) == 20 and fs.detect_options["tracker"] == "klt"
    assert sorted(n for n, im in fs.images.items() if im.keyframe) == keyframes
    im = fs.images[keyframes[1]]
    assert im.descriptors.shape == (im.num_keypoints, 128)
    assert im.track_ids.shape == (im.num_keypoints,) and np.all(np.diff(im.track_ids) > 0)
    pairs = read_matches(ws.matches_path)
    assert pairs and all(pm.verified and pm.has_pose for pm in pairs.values())
    assert {n for pair in pairs for n in pair} <= set(keyframes)
    # the mapper registers the keyframes, bundle-adjust localizes the frames between them
    assert ws.read_report("register")["counts"]["registered"] == len(keyframes)
    assert report["counts"]["registered"] == 20 and report["counts"]["unregistered"] == 0
    assert sorted(ws.read_report("bundle_adjust")["localized"]) == sorted(
        set(fs.images) - set(keyframes))
    assert max(relative_rotation_errors(ws.sparse_dir(0), 20)) < 0.2
    # sfm doctor: consistent, without the notes of a SIFT workspace (detect's and match's
    # reports missing), and track is the stage it names when features.h5 is gone
    checked = doctor.run(ws)
    assert checked["consistent"], checked["findings"]
    assert not [f for f in checked["findings"] if f["status"] != "ok"]
    assert pipeline.run(ws, opts, StageContext(images=tmp_path / "frames"))["ran"] == []
    ws.features_path.rename(tmp_path / "features.h5")
    broken = doctor.run(ws)
    assert broken["rerun"] == "track" and "--tracker klt" in broken["command"]
    assert "detect" not in " ".join(f["message"] for f in broken["findings"])
    (tmp_path / "features.h5").rename(ws.features_path)
    # up to date: nothing runs again; once detect rewrote features.h5 (`--tracker sift`),
    # track is not up to date any more, and detect not once track ran again
    inputs = [tmp_path / "frames"]
    assert pipeline.is_up_to_date(ws, BY_NAME["track"], inputs, opts)
    detect_images(ws, tmp_path / "frames", opts)
    assert not pipeline.is_up_to_date(ws, BY_NAME["track"], inputs, opts)
    assert pipeline.is_up_to_date(ws, BY_NAME["detect"], inputs, opts)
    track.run(ws, opts, StageContext(images=tmp_path / "frames"))
    assert not pipeline.is_up_to_date(ws, BY_NAME["detect"], inputs, opts)


def test_linked_keyframes_are_the_range_of_the_tracks_they_share():
    frames = [TrackedFrame(k, np.array(ids, np.int64), np.zeros((len(ids), 2)))
              for k, ids in enumerate([[0, 1], [1, 2], [2, 3], [], [4], [3, 5]])]
    assert track.linked_keyframes(frames) == [(0, 2), (0, 3), (1, 6), (3, 4), (4, 5), (2, 6)]


def test_loop_closure_joins_the_end_of_a_circle_to_its_start(tmp_path):
    # 90 frames round a room: no track lives from the first frames to the last ones, which
    # see the same wall. Retrieval over the keyframes' RootSIFT must find those pairs, and
    # only those (the others share no view), and the closed loop must be more accurate.
    n = 90
    write_frames(tmp_path / "frames", render_loop(n)[0])
    k_file = write_k(tmp_path / "K.txt")
    errors, spans = {}, {}
    for closed in (False, True):
        opts = klt_options(k_file, keyframe_parallax=20.0, loop_closure=closed)
        ws = Workspace(tmp_path / f"ws-{closed}")
        report = pipeline.run(ws, opts, StageContext(images=tmp_path / "frames"))
        assert report["counts"]["registered"] == n
        counts = ws.read_report("track")["counts"]
        verified = [pm for pm in read_matches(ws.matches_path).values() if pm.verified]
        # the frames that no track links (more than 45 deg apart round the circle)
        spans[closed] = [(int(pm.name0[:6]), int(pm.name1[:6])) for pm in verified
                         if abs(int(pm.name1[:6]) - int(pm.name0[:6])) > n // 8]
        errors[closed] = max(relative_rotation_errors(ws.sparse_dir(0), n, circle_poses))
    assert counts["loop_closure_pairs"] > counts["loop_closure_verified"] == len(spans[True])
    assert not spans[False] and len(spans[True]) >= 3
    # each across the closure (frames 0 and 89 are 4 deg apart), none between unrelated walls
    assert all(a + n - b <= n // 8 for a, b in spans[True])
    # the largest rotation error relative to the first frame: 0.22 deg open, 0.13 closed
    assert errors[True] < 0.7 * errors[False]


def test_align_points_finds_the_image_point_beside_a_corner():
    rng = np.random.default_rng(5)
    image = cv2.cvtColor(texture(320, 240, rng), cv2.COLOR_BGR2GRAY).astype(np.float32)
    moved = cv2.warpAffine(image, np.float32([[1, 0, 2.25], [0, 1, -1.5]]), (320, 240),
                           flags=cv2.INTER_CUBIC)
    xy0 = rng.uniform(30, 200, (200, 2)).astype(np.float32)
    xy1 = xy0 + np.float32([2.25, -1.5])  # the same image points, in the moved image
    # started from a detection 1.2 px beside each point, the alignment finds the point
    found, ok = align_points(image, xy0, moved, xy1 + np.float32([1.2, 0.0]), 0.8)
    assert ok.mean() > 0.95
    assert np.median(np.linalg.norm(found[ok] - xy1[ok], axis=1)) < 0.05
    # a patch of another texture does not align
    other = cv2.cvtColor(texture(320, 240, rng), cv2.COLOR_BGR2GRAY).astype(np.float32)
    assert align_points(image, xy0, other, xy1, 0.8)[1].mean() < 0.1
    assert align_points(image, xy0[:0], moved, xy1[:0], 0.8)[1].shape == (0,)


def test_loop_matches_are_made_matches_of_one_image_point(tmp_path, monkeypatch):
    """Twice round a room: the second lap's loop pairs match corners detected anew, the same
    corner only to a pixel or two (1.6 px median). As they are, the tracks of both laps
    carry that offset; made matches of one image point (those farther apart moved to a
    keypoint added where the first keypoint's patch aligns) the model is more accurate
    (100 frames: AUC@3 97.3 against 90.4, median rotation error 0.018 against 0.120 deg)."""
    n = 100
    frames, cams = render_loop(n, laps=2, drift=0.2)
    write_frames(tmp_path / "frames", frames)
    k_file = write_k(tmp_path / "K.txt")
    gt = {f"{k:06d}.png": pose for k, pose in enumerate(cams)}
    results = {}
    for placed in (True, False):
        if not placed:  # the verified matches as they are
            monkeypatch.setattr(track, "place_loop_matches", lambda *args: {})
        ws = Workspace(tmp_path / f"ws-{placed}")
        opts = klt_options(k_file, keyframe_parallax=20.0, loop_closure=True)
        assert pipeline.run(ws, opts, StageContext(images=tmp_path / "frames")
                            )["counts"]["registered"] == n
        rec = read_model(ws.sparse_dir(0))
        results[placed] = ws.read_report("track")["counts"], evaluate_poses(
            {im.name: (im.R, im.t) for im in rec.images.values()}, gt)
    (counts, placed), (_, as_they_are) = results[True], results[False]
    assert counts["loop_closure_verified"] > 20
    assert counts["loop_closure_matches_moved"] > counts["loop_closure_matches_kept"] > 0
    # the keypoints added (the tracking is the same in both runs), at most one per move
    added = np.subtract(*(sum(im.num_keypoints for im in read_features(
        Workspace(tmp_path / f"ws-{run}").features_path, descriptors=False).images.values())
        for run in (True, False)))
    assert 0 < added <= counts["loop_closure_matches_moved"]
    checked = doctor.run(Workspace(tmp_path / "ws-True"))  # the moved matches are putative
    assert checked["consistent"], checked["findings"]
    assert placed["auc"][3] > as_they_are["auc"][3] + 2.0
    assert placed["rotation_error_deg"]["median"] < 0.6 * as_they_are["rotation_error_deg"][
        "median"]


def test_run_on_a_video_writes_its_frames_first(tmp_path, sequence):
    video = write_video(tmp_path / "walk.mp4", sequence[0][:12])
    opts = klt_options(write_k(tmp_path / "K.txt"))
    ws = Workspace(tmp_path / "ws")
    report = pipeline.run(ws, opts, StageContext(images=video))
    assert sorted(p.name for p in ws.frames_dir.glob("*.png")) == [f"{k:06d}.png"
                                                                   for k in range(12)]
    assert len(ws.read_report("track")["keyframes"]) >= 2
    assert report["counts"]["registered"] == 12
    assert pipeline.run(ws, opts, StageContext(images=video))["ran"] == []
    # the trajectory's times are the frames' presentation times in the video (10 a second),
    # or their numbers over a rate given
    export.run(ws, None, "tum", tmp_path / "traj.txt")
    np.testing.assert_allclose(read_tum(tmp_path / "traj.txt")[0], np.arange(12) / 10.0)
    export.run(ws, None, "tum", tmp_path / "traj.txt", fps=4.0)
    np.testing.assert_allclose(read_tum(tmp_path / "traj.txt")[0], np.arange(12) / 4.0)
    # a variable frame rate: the recorded times, not the index over the nominal rate
    recorded = json.loads((ws.frames_dir / TIMES_FILE).read_text())
    irregular = np.cumsum(np.r_[0.0, np.tile([0.05, 0.15], 6)[:11]])
    recorded["times"] = {f"{k:06d}.png": float(v) for k, v in enumerate(irregular)}
    (ws.frames_dir / TIMES_FILE).write_text(json.dumps(recorded))
    export.run(ws, None, "tum", tmp_path / "traj.txt")
    np.testing.assert_allclose(read_tum(tmp_path / "traj.txt")[0], irregular)
    # frames written before frames.json was: the index over the video's rate
    (ws.frames_dir / TIMES_FILE).unlink()
    export.run(ws, None, "tum", tmp_path / "traj.txt")
    np.testing.assert_allclose(read_tum(tmp_path / "traj.txt")[0], np.arange(12) / 10.0)


def test_a_lossless_video_gives_the_model_of_its_frames(tmp_path, sequence):
    """The same frames as PNG files and as a lossless .mp4 (FFV1): the same model, to the
    bit; what differs with a lossy codec (mp4v) is the compression, not the pipeline."""
    write_frames(tmp_path / "frames", sequence[0][:10])
    video = write_video(tmp_path / "walk.mp4", sequence[0][:10], codec="FFV1")
    opts = klt_options(write_k(tmp_path / "K.txt"))
    models = []
    for source, name in ((tmp_path / "frames", "a"), (video, "b")):
        ws = Workspace(tmp_path / name)
        pipeline.run(ws, opts, StageContext(images=source))
        models.append({im.name: im for im in read_model(ws.sparse_dir(0)).images.values()})
    assert sorted(models[0]) == sorted(models[1]) and len(models[0]) == 10
    for name, im in models[0].items():
        assert np.array_equal(im.R, models[1][name].R) and np.array_equal(im.t, models[1][name].t)


# --- evaluation -------------------------------------------------------------------------------
def test_trajectory_error_is_relative_to_the_path_length():
    gt = {f"{k}": (np.eye(3), -np.array([2.0 * k, 0.0, 0.0])) for k in range(4)}  # 6 m path
    err = trajectory_error(np.array([0.3, 0.3, 0.3, 0.3]), gt)
    assert err["path_length"] == pytest.approx(6.0)
    assert err["rmse"] == pytest.approx(0.3)
    assert err["relative_to_path_length"] == pytest.approx(0.05)


def test_frames_between_keyframes_are_no_unregistered_images_to_warn_about(tmp_path):
    from sfm_cli.stages.register import unregistered_message

    report = {"counts": {"images": 5}, "unregistered_images": ["b.png", "d.png"],
              "between_keyframes": ["b.png", "c.png"]}
    message = unregistered_message(report, tmp_path / "register.json")
    assert message.startswith("1 of 3 images were not registered") and "b.png" not in message
    report["unregistered_images"] = ["b.png"]
    assert unregistered_message(report, tmp_path / "register.json") is None


def test_a_black_frame_in_a_sequence_has_no_keypoints_and_no_pose(tmp_path, sequence):
    frames_ = [f.copy() for f in sequence[0][:12]]
    frames_[11] = np.zeros_like(frames_[11])  # the last frame black: every track ends there
    write_frames(tmp_path / "frames", frames_)
    opts = klt_options(write_k(tmp_path / "K.txt"))
    ws = Workspace(tmp_path / "ws")
    report = pipeline.run(ws, opts, StageContext(images=tmp_path / "frames"))
    assert read_features(ws.features_path).images["000011.png"].num_keypoints == 0
    assert report["unregistered_images"] == ["000011.png"]
    assert report["counts"]["registered"] == 11
    assert "000011.png" in ws.read_report("bundle_adjust")["not_localized"]
