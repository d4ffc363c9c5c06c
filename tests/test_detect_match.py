"""Stages detect and match on small synthetic images made here (no data set needed)."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from conftest import detect_images

from sfm_cli import WORKSPACE_FORMAT_VERSION
from sfm_cli.errors import SfmError
from sfm_cli.features.matching import match_descriptors, normalized_descriptors
from sfm_cli.features.pairs import select_pairs
from sfm_cli.features.verification import VerifyOptions, verify_pair
from sfm_cli.io.features import (
    CameraPrior,
    ImageSize,
    assign_cameras,
    check_features_file,
    read_features,
    read_intrinsics_file,
)
from sfm_cli.io.images import ExifInfo, jpeg_reduction, list_images, read_exif, read_image
from sfm_cli.io.matches import check_matches_file, read_matches
from sfm_cli.options import CameraOptions, MatchOptions, Options
from sfm_cli.stages import detect, match
from sfm_cli.stages.common import StageContext, Timer
from sfm_cli.workspace import Workspace

W, H = 320, 240
# The homography that maps texture.png onto warped.png (OpenCV pixel convention).
H_TRUE = np.array([[0.93, -0.17, 30.0], [0.15, 0.95, -12.0], [2e-4, -1e-4, 1.0]])
BAD_FILES = {"fake.jpg", "truncated.jpg", "empty.png"}


def texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.random((H, W, 3)).astype(np.float32)
    smooth = cv2.GaussianBlur(noise, (0, 0), 2.0)
    smooth = (smooth - smooth.min()) / (smooth.max() - smooth.min())
    return (smooth * 255).astype(np.uint8)


def write_rgb(path: Path, rgb: np.ndarray, params: list[int] | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(path.suffix, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params or [])
    assert ok
    buf.tofile(str(path))


def make_images(folder: Path) -> None:
    tex = texture()
    warped = cv2.warpPerspective(tex, H_TRUE, (W, H), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REFLECT)
    write_rgb(folder / "texture.png", tex)
    write_rgb(folder / "warped.png", warped)
    gray = cv2.cvtColor(tex, cv2.COLOR_RGB2GRAY)
    cv2.imwrite(str(folder / "gray.png"), gray)
    cv2.imwrite(str(folder / "g16.PNG"), gray.astype(np.uint16) * 257)  # 16 bits, upper case
    rgba = np.dstack([cv2.cvtColor(warped, cv2.COLOR_RGB2BGR), np.full((H, W), 128, np.uint8)])
    cv2.imwrite(str(folder / "rgba.png"), rgba)
    write_rgb(folder / "sub" / "with space é.jpg", tex, [cv2.IMWRITE_JPEG_QUALITY, 95])
    cv2.imwrite(str(folder / "tiny.png"), np.full((8, 8), 77, np.uint8))
    jpeg = cv2.imencode(".jpg", tex)[1].tobytes()
    (folder / "truncated.jpg").write_bytes(jpeg[: len(jpeg) // 2])
    (folder / "empty.png").write_bytes(b"")
    (folder / "fake.jpg").write_text("this is not an image\n")
    (folder / "notes.txt").write_text("not listed\n")


def opts_with(**detect_and_match) -> dict:
    opts = Options()
    for key, value in detect_and_match.items():
        section, name = key.split("__")
        setattr(opts.section(section), name, value)
    return opts


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    images = root / "images"
    make_images(images)
    ws = Workspace(root / "ws")
    opts = opts_with(detect__jobs=1, match__jobs=1)
    det = detect_images(ws, images, opts)
    mat = match.run(ws, opts)
    return {"root": root, "images": images, "ws": ws, "opts": opts, "detect": det, "match": mat}


# --- images -------------------------------------------------------------------------------
def test_list_images(scene, tmp_path):
    names = list_images(scene["images"])
    assert names == sorted(names)
    assert "sub/with space é.jpg" in names and "g16.PNG" in names
    assert "notes.txt" not in names
    with pytest.raises(SfmError, match="nowhere"):
        list_images(tmp_path / "nowhere")
    (tmp_path / "file.png").write_bytes(b"x")
    with pytest.raises(SfmError, match="not a folder"):
        list_images(tmp_path / "file.png")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SfmError, match="no images"):
        list_images(tmp_path / "empty")


def test_read_image_kinds(scene, tmp_path):
    folder = scene["images"]
    tex = read_image(folder / "texture.png")
    assert tex.shape == (H, W, 3) and tex.dtype == np.uint8
    assert np.array_equal(tex, texture())  # RGB order, pixels as stored
    gray = read_image(folder / "gray.png")
    assert gray.shape == (H, W)
    assert np.array_equal(read_image(folder / "g16.PNG"), gray)  # 16 bits scaled to 8
    rgba = read_image(folder / "rgba.png")
    assert rgba.shape == (H, W, 3)
    assert np.array_equal(rgba, read_image(folder / "warped.png"))  # alpha dropped
    from PIL import Image

    Image.fromarray(tex).convert("P").save(tmp_path / "palette.png")
    pal = read_image(tmp_path / "palette.png")
    expected = np.asarray(Image.open(tmp_path / "palette.png").convert("RGB"))
    assert pal.shape == (H, W, 3) and np.array_equal(pal, expected)
    for bad in BAD_FILES:
        with pytest.raises(SfmError, match=bad):
            read_image(folder / bad)


# --- detect -------------------------------------------------------------------------------
def test_detect_skips_bad_files_and_writes_features(scene):
    report = scene["detect"]
    skipped = {s["file"]: s["reason"] for s in report["skipped_files"]}
    assert set(skipped) == BAD_FILES
    assert all(skipped.values())
    good = set(list_images(scene["images"])) - BAD_FILES
    fs = read_features(scene["ws"].features_path)
    assert set(fs.images) == good
    assert report["counts"]["images"] == len(good) and report["counts"]["new"] == len(good)
    assert report["counts"]["skipped"] == 3
    assert report["counts"]["images_without_keypoints"] == 1
    assert fs.images["tiny.png"].num_keypoints == 0
    assert report["counts"]["keypoints_total"] == sum(im.num_keypoints for im in
                                                      fs.images.values())
    assert set(report["timings"]) == {"list", "hash", "reuse", "resume", "detect", "checkpoint",
                                      "cameras", "write"}
    assert report["counts"]["resumed"] == 0 and report["exif_orientation"] == {}
    assert not scene["ws"].detect_checkpoint_dir.exists()  # removed once features.h5 is
    assert scene["ws"].report_path("detect").exists()
    with h5py.File(scene["ws"].features_path, "r") as f:
        assert f.attrs["format_version"] == WORKSPACE_FORMAT_VERSION
        assert f.attrs["kind"] == "features"
        assert "with%20space%20%C3%A9.jpg" in [k.split("%2F")[-1] for k in f["images"]]
    for name in ("texture.png", "warped.png", "sub/with space é.jpg"):
        im = fs.images[name]
        assert im.num_keypoints > 300, name
        assert im.keypoints.dtype == np.float32 and im.keypoints.shape[1] == 4
        assert im.descriptors.dtype == np.uint8 and im.descriptors.shape == (im.num_keypoints,
                                                                             128)
        x, y = im.keypoints[:, 0], im.keypoints[:, 1]
        assert x.min() >= 0 and x.max() <= W and y.min() >= 0 and y.max() <= H
        # RootSIFT as COLMAP stores it: sqrt of an L1-normalised vector, times 512
        d = im.descriptors.astype(np.float64) / 512.0
        assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=0.02)
        assert np.allclose((d ** 2).sum(axis=1), 1.0, atol=0.04)
        rgb = read_image(scene["images"] / name)
        ix, iy = np.floor(x).astype(int), np.floor(y).astype(int)
        assert np.array_equal(im.colors, rgb[iy, ix])
    # identical pixels give identical features, whatever the file's bit depth or alpha
    for a, b in (("gray.png", "g16.PNG"), ("warped.png", "rgba.png")):
        assert np.array_equal(fs.images[a].keypoints, fs.images[b].keypoints)
        assert np.array_equal(fs.images[a].descriptors, fs.images[b].descriptors)
    # same size, no EXIF: one shared camera with the default focal prior
    assert len(fs.cameras) == 2  # tiny.png has another size
    cam = fs.camera_of("texture.png")
    assert cam.prior_source == "default" and not cam.known and cam.model == "SIMPLE_RADIAL"
    assert np.allclose(cam.params, [1.2 * W, W / 2, H / 2, 0])
    check_features_file(scene["ws"].features_path)


def test_detect_reuses_and_redetects_changed(scene, tmp_path):
    images = tmp_path / "images"
    shutil.copytree(scene["images"], images)
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(scene["ws"].root, ws.root)
    before = read_features(ws.features_path)
    again = detect_images(ws, images, scene["opts"])
    assert again["counts"]["new"] == 0
    assert again["counts"]["reused"] == scene["detect"]["counts"]["images"]
    after = read_features(ws.features_path)
    for name, im in before.images.items():
        assert np.array_equal(im.keypoints, after.images[name].keypoints)
        assert np.array_equal(im.descriptors, after.images[name].descriptors)
    assert after.features_hash == before.features_hash
    write_rgb(images / "texture.png", texture(seed=5))  # changed content
    calls = []

    class Task:
        def advance(self, n=1):
            calls.append(n)

    changed = detect_images(ws, images, scene["opts"],
                         progress=lambda desc, total: calls.append((desc, total)) or Task())
    assert calls == [("detect", 4), 1, 1, 1, 1]  # the changed file and the 3 unreadable ones
    assert changed["counts"]["new"] == 1 and changed["counts"]["reused"] == len(before.images) - 1
    redone = read_features(ws.features_path)
    assert not np.array_equal(redone.images["texture.png"].keypoints[:10],
                              before.images["texture.png"].keypoints[:10])
    assert redone.features_hash != before.features_hash
    # other detection options: everything is detected again
    opts = opts_with(detect__jobs=1, detect__max_num_features=100)
    fewer = detect_images(ws, images, opts)
    assert fewer["counts"]["reused"] == 0
    assert max(im.num_keypoints for im in read_features(ws.features_path).images.values()) <= 100


def test_detect_needs_two_usable_images(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    write_rgb(images / "one.png", texture())
    (images / "broken.jpg").write_bytes(b"\xff\xd8\xff")
    with pytest.raises(SfmError, match="at least two"):
        detect_images(Workspace(tmp_path / "ws"), images, opts_with(detect__jobs=1))
    assert not (tmp_path / "ws" / "features.h5").exists()


def blob_image() -> tuple[np.ndarray, list[tuple[int, int]]]:
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    img = np.full((H, W), 200.0)
    centres = [(60, 50, 4.0), (200, 80, 6.0), (120, 170, 5.0), (260, 180, 4.0)]
    for cx, cy, s in centres:
        img -= 150 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
    return np.clip(img, 0, 255).astype(np.uint8), [(cx, cy) for cx, cy, _ in centres]


def test_keypoints_in_colmap_convention_at_full_resolution(tmp_path):
    img, centres = blob_image()
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "blobs.png"), img)
    write_rgb(images / "texture.png", texture())
    found = {}
    for max_size in (3200, 160):  # 160: detected at half resolution, mapped back
        ws = Workspace(tmp_path / f"ws{max_size}")
        detect_images(ws, images, opts_with(detect__jobs=1, detect__max_image_size=max_size))
        kp = read_features(ws.features_path).images["blobs.png"].keypoints
        assert kp[:, 0].min() >= 0 and kp[:, 0].max() <= W
        assert kp[:, 1].min() >= 0 and kp[:, 1].max() <= H
        found[max_size] = []
        for cx, cy in centres:
            # the centre of pixel (cx, cy) is (cx + 0.5, cy + 0.5) in COLMAP's convention
            d = np.hypot(kp[:, 0] - (cx + 0.5), kp[:, 1] - (cy + 0.5))
            i = int(d.argmin())
            found[max_size].append((d[i], kp[i, 2]))
    for (d_full, s_full), (d_half, s_half) in zip(found[3200], found[160], strict=True):
        assert d_full < 0.05
        assert d_half < 0.3
        assert 0.8 < s_half / s_full < 1.25  # the scale is in full-resolution pixels too


def test_jpeg_reduction_choice():
    # the largest of 2, 4, 8 keeping the larger side >= max_image_size, only from 2x larger
    assert jpeg_reduction(12000, 9000, 3200) == 2
    assert jpeg_reduction(12000, 9000, 1600) == 4
    assert jpeg_reduction(9000, 12000, 1000) == 8
    assert jpeg_reduction(12000, 9000, 1500) == 8  # exactly 1500 after reduction
    assert jpeg_reduction(12001, 9000, 1501) == 8  # ceil(12001 / 8) = 1501
    assert jpeg_reduction(6399, 4000, 3200) == 1  # less than twice as large
    assert jpeg_reduction(640, 480, 3200) == 1


def test_reduced_jpeg_decoding_keeps_the_keypoint_convention(tmp_path):
    """A JPEG decoded at 1/r (libjpeg's DCT scaling) maps pixel centres as x_full = x_r * r.

    The size is not a multiple of 8, so w / ceil(w / r) would be off by up to 0.9 px at the
    right edge, and leaving out the +0.5 by 0.5 * (r - 1) px.
    """
    w, h = 2403, 1801
    centres = [(400, 300), (1203, 901), (1900, 500), (700, 1500), (2100, 1400)]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.full((h, w), 200.0, np.float32)
    for cx, cy in centres:
        img -= 150 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 16.0 ** 2))
    img = np.clip(img, 0, 255).astype(np.uint8)
    images = tmp_path / "images"
    images.mkdir()
    write_rgb(images / "blobs.jpg", np.dstack([img] * 3), [cv2.IMWRITE_JPEG_QUALITY, 95])
    cv2.imwrite(str(images / "gray.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    cv2.imwrite(str(images / "full.png"), img)  # decoded at full resolution, the reference
    # 601: reduced by 4 to exactly 601 x 451; 450: by 4, then resized; 301: by 8
    for max_size, r in ((601, 4), (450, 4), (301, 8)):
        ws = Workspace(tmp_path / f"ws{max_size}")
        report = detect_images(ws, images, opts_with(detect__jobs=1,
                                                  detect__max_image_size=max_size))
        assert report["reduced_decoding"] == {"blobs.jpg": r, "gray.jpg": r}
        fs = read_features(ws.features_path)
        ref = fs.images["full.png"].keypoints
        for name in ("blobs.jpg", "gray.jpg"):
            im = fs.images[name]
            assert (im.width, im.height) == (w, h)
            for cx, cy in centres:
                d = np.hypot(im.keypoints[:, 0] - (cx + 0.5), im.keypoints[:, 1] - (cy + 0.5))
                i = int(d.argmin())
                assert d[i] < 0.3, (name, max_size, cx, cy, d[i])
                j = int(np.hypot(ref[:, 0] - (cx + 0.5), ref[:, 1] - (cy + 0.5)).argmin())
                assert 0.9 < im.keypoints[i, 2] / ref[j, 2] < 1.1  # full-resolution scale
                assert im.colors[i].max() < 128  # sampled on the blob in the reduced image


# --- match --------------------------------------------------------------------------------
def h_colmap() -> np.ndarray:
    T = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    return T @ H_TRUE @ np.linalg.inv(T)


def test_match_verifies_the_homography_pair(scene):
    ws = scene["ws"]
    report = scene["match"]
    pairs = read_matches(ws.matches_path)
    n = scene["detect"]["counts"]["images"]
    assert len(pairs) == n * (n - 1) // 2 == report["counts"]["pairs"]
    pm = pairs["texture.png", "warped.png"]
    assert pm.model == "H" and pm.config == "planar_or_panoramic"
    assert pm.num_inliers > 200 and pm.num_putative >= pm.num_inliers
    assert pm.num_h_inliers == pm.num_inliers
    fs = read_features(ws.features_path, descriptors=False)
    k0 = fs.images["texture.png"].keypoints[pm.inliers[:, 0], :2].astype(np.float64)
    k1 = fs.images["warped.png"].keypoints[pm.inliers[:, 1], :2].astype(np.float64)
    proj = cv2.perspectiveTransform(k0[:, None], h_colmap())[:, 0]
    # 0.06 px here; the same keypoints read in OpenCV's convention would be off by 0.15 px
    assert np.median(np.linalg.norm(proj - k1, axis=1)) < 0.11
    Hn = pm.matrix / pm.matrix[2, 2]
    assert np.allclose(Hn, h_colmap(), atol=0.05 * np.abs(h_colmap()).max())
    assert pm.inliers.dtype == np.int32 and pm.putative.dtype == np.int32
    # the tiny image has no keypoints: its pairs are stored, unverified
    tiny = [p for k, p in pairs.items() if "tiny.png" in k]
    assert tiny and all(p.model == "none" and p.num_inliers == 0 for p in tiny)
    assert report["counts"]["planar_or_panoramic"] >= 1
    assert report["counts"]["verified_pairs"] >= 1
    assert report["counts"]["inliers_total"] == sum(p.num_inliers for p in pairs.values())
    check_matches_file(ws.matches_path)
    with h5py.File(ws.matches_path, "r") as f:
        assert f.attrs["kind"] == "matches"
        assert f.attrs["features_hash"] == fs.features_hash
        names = set(zip(f["pairs/name0"].asstr()[()], f["pairs/name1"].asstr()[()]))
        assert ("sub/with space é.jpg", "texture.png") in names and len(names) == len(pairs)
        usac = json.loads(f.attrs["match_options"])["usac"]
    # the report names the OpenCV methods whose flags the verification passed
    assert [getattr(cv2, report["verification"][m]) for m in ("E", "F", "H")] == usac
    assert sum(report["timings"].values()) == pytest.approx(report["seconds_total"], abs=0.05)


def test_timer_parts_nest_and_stay_disjoint():
    timer = Timer()
    start = time.perf_counter()
    with timer("detect"):
        time.sleep(0.02)
        for _ in range(2):
            with timer("write"):
                time.sleep(0.01)
    wall = time.perf_counter() - start
    with timer("write"):
        time.sleep(0.01)
    assert set(timer.seconds) == {"detect", "write"} and set(timer.nested) == {"detect/write"}
    # detect's own time leaves its writes out: together they are the block's wall time
    assert timer.seconds["detect"] >= 0.02 and timer.nested["detect/write"] >= 0.02
    assert timer.seconds["detect"] + timer.nested["detect/write"] == pytest.approx(wall,
                                                                                  abs=0.005)
    assert timer.seconds["write"] - timer.nested["detect/write"] >= 0.01


def test_match_rerun_reuses_pairs(scene, tmp_path):
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(scene["ws"].root, ws.root)
    from rich.progress import Progress

    with Progress(disable=True) as progress:
        again = match.run(ws, scene["opts"], StageContext(progress=progress))
        assert progress.tasks[0].completed == again["counts"]["pairs"]
    assert again["counts"]["pairs_computed"] == 0
    assert again["counts"]["pairs_reused"] == scene["match"]["counts"]["pairs"]
    seq = match.run(ws, opts_with(match__jobs=1, match__pairs="sequential",
                                        match__overlap=1))
    assert seq["counts"]["pairs"] == scene["detect"]["counts"]["images"] - 1
    assert seq["counts"]["pairs_computed"] == 0
    other = match.run(ws, opts_with(match__jobs=1, match__pairs="sequential",
                                          match__overlap=1, match__ratio=0.7))
    assert other["counts"]["pairs_computed"] == other["counts"]["pairs"]


def test_preemptive_matching_skips_the_pairs_whose_largest_features_disagree(tmp_path):
    images = tmp_path / "images"
    tex = texture()
    write_rgb(images / "a.png", tex)
    write_rgb(images / "b.png", cv2.warpPerspective(tex, H_TRUE, (W, H),
                                                    borderMode=cv2.BORDER_REFLECT))
    write_rgb(images / "c.png", texture(seed=7))  # shares nothing with a and b
    ws = Workspace(tmp_path / "ws")
    plain = opts_with(detect__jobs=1, match__jobs=1, match__preemptive_features=0)
    detect_images(ws, images, plain)
    full = match.run(ws, plain)
    before = read_matches(ws.matches_path)
    preemptive = opts_with(match__jobs=1, match__preemptive_features=150,
                           match__preemptive_matches=8)
    report = match.run(ws, preemptive)
    # the full result of a-b is kept (it passes the test), the two others are skipped
    assert report["counts"]["pairs_reused"] == 1 and report["counts"]["pairs_computed"] == 2
    assert report["counts"]["pairs_preempted"] == 2 and full["counts"]["pairs_preempted"] == 0
    after = read_matches(ws.matches_path)
    assert before[("a.png", "b.png")].num_inliers > 100
    assert np.array_equal(after[("a.png", "b.png")].inliers, before[("a.png", "b.png")].inliers)
    for pair in (("a.png", "c.png"), ("b.png", "c.png")):
        assert before[pair].num_putative > 0 and after[pair].num_putative == 0
        assert not after[pair].verified
    assert match.run(ws, preemptive)["counts"]["pairs_reused"] == 3
    # The full results are shared: without the test, only the two skipped pairs are redone;
    # with it again, a full result is kept where the pair passes, as a fresh run would.
    again = match.run(ws, plain)
    assert again["counts"]["pairs_computed"] == 2 and again["counts"]["pairs_reused"] == 1
    assert match.run(ws, preemptive)["counts"]["pairs_preempted"] == 2
    assert read_matches(ws.matches_path)[("a.png", "c.png")].num_putative == 0


def test_preemptive_test_applies_only_where_it_costs_a_fraction_of_the_full_matching():
    applies = match._preemptive_test_applies
    assert applies(4800, 4800, 1200) and applies(8192, 1300, 1200)
    assert not applies(1600, 1800, 1200)  # kermit's images: the test is half the full cost
    assert not applies(1000, 8192, 1200)  # fewer features than the test takes
    assert not applies(8192, 8192, 0)  # no test
    # the bound: twice the test's features in geometric mean
    assert applies(300, 300, 150) and not applies(299, 301, 150) and applies(200, 450, 150)


@pytest.mark.parametrize("workers", ["threads", "processes"])
def test_parallel_runs_are_identical(scene, tmp_path, monkeypatch, workers):
    # The scene's images are small: detected in threads, unless the limit says otherwise.
    if workers == "processes":
        monkeypatch.setattr(detect, "THREADS_MAX_PIXELS", 0)
    ws = Workspace(tmp_path / "ws")
    opts = opts_with(detect__jobs=2, match__jobs=2)
    assert detect_images(ws, scene["images"], opts)["workers"] == workers
    a, b = read_features(scene["ws"].features_path), read_features(ws.features_path)
    for name, im in a.images.items():
        assert np.array_equal(im.keypoints, b.images[name].keypoints)
        assert np.array_equal(im.descriptors, b.images[name].descriptors)
    match.run(ws, opts)
    ma, mb = read_matches(scene["ws"].matches_path), read_matches(ws.matches_path)
    assert ma.keys() == mb.keys()
    for key, pm in ma.items():
        assert np.array_equal(pm.putative, mb[key].putative)
        assert np.array_equal(pm.inliers, mb[key].inliers)
        assert pm.config == mb[key].config


def test_wrong_format_version_is_refused(scene, tmp_path):
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(scene["ws"].root, ws.root)
    with h5py.File(ws.features_path, "a") as f:
        f.attrs["format_version"] = 99
    for call in (lambda: read_features(ws.features_path),
                 lambda: check_features_file(ws.features_path),
                 lambda: match.run(ws, scene["opts"])):
        with pytest.raises(SfmError) as err:
            call()
        assert str(ws.features_path) in str(err.value)
        assert "layout version 99" in str(err.value) and "sfm detect" in str(err.value)
    with h5py.File(ws.matches_path, "a") as f:
        f.attrs["format_version"] = 99
    with pytest.raises(SfmError, match="sfm match"):
        read_matches(ws.matches_path)


def test_corrupted_features_file_is_refused(scene, tmp_path):
    ws = Workspace(tmp_path / "ws")
    ws.root.mkdir()
    ws.features_path.write_bytes(np.random.default_rng(1).bytes(4096))
    for call in (lambda: check_features_file(ws.features_path),
                 lambda: match.run(ws, scene["opts"])):
        with pytest.raises(SfmError) as err:
            call()
        assert str(ws.features_path) in str(err.value) and "sfm detect" in str(err.value)
    with h5py.File(ws.features_path, "w") as f:  # HDF5, but without the groups
        f.attrs["format_version"] = WORKSPACE_FORMAT_VERSION
        f.attrs["kind"] = "features"
    with pytest.raises(SfmError, match="images/.*sfm detect"):
        check_features_file(ws.features_path)
    # detect replaces a corrupted file instead of failing on it
    ws.features_path.write_bytes(b"garbage")
    report = detect_images(ws, scene["images"], scene["opts"])
    assert report["counts"]["reused"] == 0
    check_features_file(ws.features_path)
    missing = Workspace(tmp_path / "nothing")
    with pytest.raises(SfmError, match="sfm detect"):
        match.run(missing, scene["opts"])


def test_pairs_selection(tmp_path):
    names = ["a.jpg", "b.jpg", "c d.jpg", "e.jpg"]
    assert len(select_pairs(names, MatchOptions(pairs="exhaustive"))) == 6
    assert select_pairs(names, MatchOptions()) == select_pairs(  # auto: exhaustive when few
        names, MatchOptions(pairs="exhaustive"))
    assert select_pairs(names, MatchOptions(pairs="sequential", overlap=1)) == [
        ("a.jpg", "b.jpg"), ("b.jpg", "c d.jpg"), ("c d.jpg", "e.jpg")]
    f = tmp_path / "pairs.txt"
    f.write_text("# comment\ne.jpg a.jpg\nc d.jpg b.jpg\n\na.jpg e.jpg\n")
    assert select_pairs(names, MatchOptions(pairs=str(f))) == [("a.jpg", "e.jpg"),
                                                                ("b.jpg", "c d.jpg")]
    f.write_text("a.jpg x.jpg\ny.jpg b.jpg\n")
    with pytest.raises(SfmError, match="x.jpg, y.jpg"):
        select_pairs(names, MatchOptions(pairs=str(f)))


# --- matching and verification on synthetic data ----------------------------------------
def test_match_descriptors_ratio_and_mutual():
    rng = np.random.default_rng(3)
    d0 = rng.random((500, 128)).astype(np.float32)
    perm = rng.permutation(500)
    d1 = d0[perm] + rng.normal(0, 0.01, (500, 128)).astype(np.float32)
    d1[10] = d1[11]  # two identical candidates: the ratio test rejects their row
    m = match_descriptors(normalized_descriptors(d0), normalized_descriptors(d1))
    assert m.dtype == np.int32 and m.shape[1] == 2
    inverse = np.argsort(perm)
    assert np.array_equal(m[:, 1], inverse[m[:, 0]])  # every kept match is the right one
    assert len(m) == 498 and perm[10] not in m[:, 0] and perm[11] not in m[:, 0]
    assert len(np.unique(m[:, 1])) == len(m)


def test_match_descriptors_equals_the_brute_force_definition():
    """Blocks of rows, ties of the best and of the column maxima, rows of zeros: the same
    matches as the definition over the whole similarity matrix (descriptors of entries
    0 and 1/8, so that every product is exact in float32)."""
    rng = np.random.default_rng(5)

    def unit_rows(n: int) -> np.ndarray:
        d = np.zeros((n, 128), np.float32)
        for row in d:
            row[rng.choice(128, 64, replace=False)] = 0.125
        return d

    d0, d1 = unit_rows(300), unit_rows(280)
    d1[:100] = d0[rng.permutation(300)[:100]]
    d1[:100, :8] = d1[:100, 8:16]  # near, not equal: a ratio to pass
    d1[100:110] = d1[90:100]  # ties of the best
    d0[5] = 0.0
    for ratio, mutual in ((0.8, True), (0.95, False)):
        got = match_descriptors(d0, d1, ratio, mutual, block=37)
        sim = d0 @ d1.T
        best = sim.argmax(axis=1)
        s1 = sim[np.arange(len(sim)), best]
        masked = sim.copy()
        masked[np.arange(len(sim)), best] = -np.inf
        s2 = masked.max(axis=1)
        dist = lambda s: np.sqrt(np.maximum(2 - 2 * s, 0))  # noqa: E731
        keep = dist(s1) < ratio * dist(s2)
        if mutual:
            keep &= s1 >= sim.max(axis=0)[best]
        i = np.flatnonzero(keep)
        j = best[i]
        if mutual:
            _, first = np.unique(j, return_index=True)
            i, j = i[np.sort(first)], j[np.sort(first)]
        assert len(i) > 20
        np.testing.assert_array_equal(got, np.stack([i, j], axis=1))


def synthetic_pair(t: np.ndarray, n: int = 400, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 8, n)])
    a = np.radians(8)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])

    def project(P):
        x = P @ K.T
        return x[:, :2] / x[:, 2:]

    k0 = project(X) + rng.normal(0, 0.3, (n, 2))
    k1 = project(X @ R.T + t) + rng.normal(0, 0.3, (n, 2))
    outliers = rng.choice(n, n // 5, replace=False)
    k1[outliers] = rng.uniform([0, 0], [W, H], (len(outliers), 2))
    return k0, k1, R, K, X


def test_verify_pair_calibrated_and_uncalibrated():
    t = np.array([-1.0, 0.1, 0.2])
    k0, k1, R, K, X = synthetic_pair(t)
    putative = np.column_stack([np.arange(len(k0))] * 2).astype(np.int32)
    opts = VerifyOptions(max_error=2.0)
    known = CameraPrior(1, "PINHOLE", W, H, [300.0, 300.0, 160, 120], "intrinsics_file", True)
    C1 = -R.T @ t
    rays0 = X / np.linalg.norm(X, axis=1, keepdims=True)
    rays1 = (X - C1) / np.linalg.norm(X - C1, axis=1, keepdims=True)
    true_angle = np.median(np.degrees(np.arccos(np.sum(rays0 * rays1, axis=1))))
    for cam, model, config in ((known, "E", "calibrated"),
                               (CameraPrior(1, "SIMPLE_RADIAL", W, H, [300.0, 160, 120, 0],
                                            "exif", False), "F", "uncalibrated")):
        pm = verify_pair(k0, k1, putative, cam, cam, opts, seed=7, name0="a", name1="b")
        assert pm.model == model and pm.config == config
        assert 0.75 * len(k0) < pm.num_inliers <= 0.85 * len(k0)
        rot_err = np.degrees(np.arccos(np.clip((np.trace(R.T @ pm.R) - 1) / 2, -1, 1)))
        assert rot_err < 1.0
        assert np.degrees(np.arccos(pm.t @ (t / np.linalg.norm(t)))) < 3.0
        assert abs(pm.median_tri_angle_deg - true_angle) < 1.0
        again = verify_pair(k0, k1, putative, cam, cam, opts, seed=7, name0="a", name1="b")
        assert np.array_equal(again.inliers, pm.inliers)  # deterministic


def test_verify_pair_pure_rotation_and_too_few():
    k0, k1, R, K, X = synthetic_pair(np.zeros(3))
    putative = np.column_stack([np.arange(len(k0))] * 2).astype(np.int32)
    cam = CameraPrior(1, "PINHOLE", W, H, [300.0, 300.0, 160, 120], "intrinsics_file", True)
    pm = verify_pair(k0, k1, putative, cam, cam, VerifyOptions(max_error=2.0), seed=1)
    assert pm.config == "planar_or_panoramic" and pm.model == "H"
    few = verify_pair(k0, k1, putative[:10], cam, cam, VerifyOptions(), seed=1)
    assert few.model == "none" and few.config == "degenerate" and few.num_inliers == 0
    assert few.num_putative == 10


# --- cameras ------------------------------------------------------------------------------
def test_png_exif_is_read_without_decoding_the_pixels(tmp_path, monkeypatch):
    from PIL import Image, PngImagePlugin

    img = Image.new("RGB", (64, 48), (120, 80, 40))
    plain, tagged = tmp_path / "plain.png", tmp_path / "tagged.png"
    img.save(plain)
    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = "Canon", "PowerShot"  # Make, Model
    exif.get_ifd(0x8769)[0xA405] = 50  # FocalLengthIn35mmFilm
    img.save(tagged, exif=exif)
    decoded = []
    original_load = PngImagePlugin.PngImageFile.load
    monkeypatch.setattr(PngImagePlugin.PngImageFile, "load",
                        lambda self: decoded.append(self.filename) or original_load(self))
    assert read_exif(plain, 64, 48) == ExifInfo(None, "", "")
    info = read_exif(tagged, 64, 48)
    assert info.make_model == "Canon PowerShot" and info.focal_px == pytest.approx(50 / 36 * 64)
    assert decoded == []


def test_intrinsics_files(tmp_path):
    k = tmp_path / "K.txt"
    k.write_text("2759.48 0 1520.69\n0; 2764.16; 1006.81\n0,0,1\n")
    intr = read_intrinsics_file(k)
    assert intr.model == "PINHOLE"
    assert np.allclose(intr.params, [2759.48, 2764.16, 1520.69, 1006.81])
    simple = read_intrinsics_file(k, "SIMPLE_PINHOLE")
    assert np.allclose(simple.params, [(2759.48 + 2764.16) / 2, 1520.69, 1006.81])
    assert read_intrinsics_file(k, "OPENCV").params.shape == (8,)
    cams = tmp_path / "cameras.txt"
    cams.write_text("# Camera list\n1 SIMPLE_RADIAL 640 480 500 320 240 0.01\n"
                    "2 PINHOLE 640 480 1 1 1 1\n")
    intr = read_intrinsics_file(cams)
    assert intr.model == "SIMPLE_RADIAL" and np.allclose(intr.params, [500, 320, 240, 0.01])
    for text in ("1 0 2\n0 1 2\n", "-5 0 1\n0 5 1\n0 0 1\n", "a b c\n1 2 3\n0 0 1\n"):
        k.write_text(text)
        with pytest.raises(SfmError, match=str(k)):
            read_intrinsics_file(k)
    with pytest.raises(SfmError, match="missing.txt"):
        read_intrinsics_file(tmp_path / "missing.txt")


def test_assign_cameras(tmp_path):
    same = [ImageSize("a", 640, 480, 500.0, "Canon X"), ImageSize("b", 640, 480, 500.0,
                                                                    "Canon X")]
    camera_of, cams = assign_cameras(same, CameraOptions())
    assert set(camera_of.values()) == {1} and cams[1].prior_source == "exif"
    assert np.allclose(cams[1].params, [500, 320, 240, 0])
    mixed = same + [ImageSize("c", 640, 480, 800.0, "Canon X")]
    camera_of, cams = assign_cameras(mixed, CameraOptions())
    assert camera_of == {"a": 1, "b": 1, "c": 2} and np.allclose(cams[2].params[0], 800)
    camera_of, cams = assign_cameras(mixed, CameraOptions(single_camera=True))
    assert len(cams) == 1
    camera_of, cams = assign_cameras(same, CameraOptions(single_camera=False))
    assert camera_of == {"a": 1, "b": 2}
    nothing = [ImageSize("a", 640, 480), ImageSize("b", 640, 480)]
    _, cams = assign_cameras(nothing, CameraOptions(camera_model="PINHOLE"))
    assert cams[1].prior_source == "default" and np.allclose(cams[1].params,
                                                             [768, 768, 320, 240])
    _, cams = assign_cameras(nothing, CameraOptions(camera_params="600,320,240,0.1"))
    assert cams[1].known and cams[1].prior_source == "camera_params"
    k = tmp_path / "K.txt"
    k.write_text("600 0 320\n0 610 240\n0 0 1\n")
    _, cams = assign_cameras(nothing, CameraOptions(intrinsics=str(k)))
    assert cams[1].known and cams[1].model == "PINHOLE" and cams[1].prior_source == \
        "intrinsics_file"


def weak_texture_image(seed: int = 0) -> np.ndarray:
    """A dark, smooth object: faint blobs on a flat grey, as the dino's images."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(0, 1, (480, 640)), (0, 0), 6)
    return np.clip(60 + 12 * noise / noise.std(), 0, 255).astype(np.uint8)


def test_weakly_textured_image_is_detected_again_down_to_the_floor():
    """Below min_num_features the image is detected again at a lower threshold: it gets more
    keypoints, up to the floor (as many as a tenth of the threshold finds), and the first
    pass's keypoints are among them (a lower threshold only adds weaker extrema)."""
    from sfm_cli.features.sift import detection_options, extract
    from sfm_cli.options import DetectOptions

    img = weak_texture_image()
    once = extract(img, detection_options(DetectOptions(min_num_features=0)))[0]
    floor = 1024
    again = extract(img, detection_options(DetectOptions(min_num_features=floor)))[0]
    assert 20 < len(once) < floor  # the weak image the floor is about
    assert 1.3 * len(once) < len(again) <= floor
    first = {tuple(np.round(k[:2], 2)) for k in once}
    second = {tuple(np.round(k[:2], 2)) for k in again}
    assert len(first & second) >= 0.95 * len(first)
    # A textured image is above the floor: detected once, unchanged.
    textured = np.random.default_rng(1).integers(0, 255, (480, 640)).astype(np.uint8)
    textured = cv2.GaussianBlur(textured, (0, 0), 1.5)
    a = extract(textured, detection_options(DetectOptions(min_num_features=0)))[0]
    b = extract(textured, detection_options(DetectOptions(min_num_features=floor)))[0]
    assert len(a) > floor and np.array_equal(a, b)


@pytest.mark.parametrize("max_num_features", [8192, 300])
def test_one_detection_pass_gives_the_features_of_two(monkeypatch, max_num_features):
    """Small images are detected and described in one pass, large ones described after the
    choice of the largest scales: the same keypoints and descriptors either way, with and
    without more keypoints than the cap."""
    from sfm_cli.features import sift
    from sfm_cli.options import DetectOptions

    textured = np.random.default_rng(2).integers(0, 255, (480, 640)).astype(np.uint8)
    textured = cv2.GaussianBlur(textured, (0, 0), 2.5)  # 2,343 keypoints
    params = sift.detection_options(DetectOptions(max_num_features=max_num_features,
                                                  min_num_features=0))
    one = sift.extract(textured, params)
    monkeypatch.setattr(sift, "ONE_PASS_MAX_PIXELS_PER_FEATURE", 0)
    two = sift.extract(textured, params)
    # the cap of 300 chooses among more; 8192 keeps them all
    assert len(one[0]) == 300 if max_num_features == 300 else 300 < len(one[0]) < 8192
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a, b)


def test_largest_scales_of_a_large_image_come_from_the_halved_image(monkeypatch):
    """An image with many more keypoints than the cap keeps its largest scales from the
    octaves at and above its own resolution, detected on the image halved and described on
    the image: they are the full detection's choice up to the pyramid's rounding (most
    within a quarter pixel, with the same size and descriptor)."""
    from scipy.spatial import cKDTree

    from sfm_cli.features import sift
    from sfm_cli.options import DetectOptions

    textured = np.random.default_rng(3).integers(0, 255, (600, 800)).astype(np.uint8)
    textured = cv2.GaussianBlur(textured, (0, 0), 2.0)
    params = sift.detection_options(DetectOptions(max_num_features=500, min_num_features=0))
    coarse, coarse_desc = sift.opencv_sift(textured, params)
    monkeypatch.setattr(sift, "_coarse_keypoints", lambda *args: None)
    full, full_desc = sift.opencv_sift(textured, params)
    assert len(coarse) == len(full) == 500
    distance, nearest = cKDTree(full[:, :2]).query(coarse[:, :2])
    close = distance < 0.25
    assert close.mean() > 0.7
    size_change = np.abs(coarse[close, 2] / full[nearest[close], 2] - 1)
    assert np.median(size_change) < 0.01 and size_change.max() < 0.1
    same = np.linalg.norm(coarse_desc[close] - full_desc[nearest[close]], axis=1)
    other = np.linalg.norm(coarse_desc[close] - full_desc[nearest[close]][::-1], axis=1)
    assert np.median(same) < 0.1 * np.median(other)
    # the halved image's keypoints are in the image's pixels: the smallest kept scale is the
    # full choice's
    assert coarse[:, 2].min() == pytest.approx(full[:, 2].min(), rel=0.05)
