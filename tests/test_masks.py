"""Masks at detection (COLMAP's convention: MASKS/<image name>.png, black = no keypoints)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import SAMPLE, detect_images, sfm
from PIL import Image

from sfm_cli.errors import SfmError
from sfm_cli.io.features import read_features
from sfm_cli.options import Options
from sfm_cli.workspace import Workspace

W, H = 640, 480  # the sample images' size


def _images(tmp_path: Path) -> Path:
    """Three sample images, one of them in a sub-folder (its mask is in the same sub-folder)."""
    images = tmp_path / "images"
    (images / "sub").mkdir(parents=True)
    for name in ("view00.jpg", "view01.jpg"):
        shutil.copy(SAMPLE / "images" / name, images / name)
    shutil.copy(SAMPLE / "images" / "view02.jpg", images / "sub" / "view02.jpg")
    return images


def _mask(path: Path, black: tuple[slice, slice], size: tuple[int, int] = (W, H)) -> None:
    """A white mask with the ``black`` region (rows, columns), as an 8-bit gray PNG."""
    pixels = np.full((size[1], size[0]), 255, np.uint8)
    pixels[black] = 0
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(pixels).save(path)


def _options(masks: Path | None) -> Options:
    opts = Options()
    opts.detect.jobs = 1
    opts.detect.mask_path = str(masks) if masks else ""
    return opts


def test_keypoints_on_black_pixels_are_dropped_and_counted(tmp_path: Path) -> None:
    images = _images(tmp_path)
    plain = detect_images(Workspace(tmp_path / "plain"), images, _options(None))
    unmasked = read_features(tmp_path / "plain" / "features.h5").images

    masks = tmp_path / "masks"
    left_half = (slice(None), slice(0, W // 2))
    _mask(masks / "view00.jpg.png", left_half)
    _mask(masks / "sub" / "view02.jpg.png", left_half)  # view01.jpg has none: not masked
    ws = Workspace(tmp_path / "ws")
    report = detect_images(ws, images, _options(masks))
    masked = read_features(ws.features_path).images

    for name in ("view00.jpg", "sub/view02.jpg"):
        before, after = unmasked[name].keypoints, masked[name].keypoints
        # exactly the keypoints of the unmasked image whose pixel is white: x >= 320
        expected = before[np.floor(before[:, 0]) >= W // 2]
        assert 0 < len(expected) < len(before)
        np.testing.assert_array_equal(after, expected)
        assert report["masked_keypoints_per_image"][name] == len(before) - len(after)
        assert masked[name].masked_keypoints == len(before) - len(after)
    np.testing.assert_array_equal(masked["view01.jpg"].keypoints,
                                  unmasked["view01.jpg"].keypoints)
    assert set(report["masked_keypoints_per_image"]) == {"view00.jpg", "sub/view02.jpg"}
    assert report["counts"]["masked_images"] == 2
    assert report["counts"]["keypoints_masked"] == sum(
        report["masked_keypoints_per_image"].values())
    # the keypoints differ, so do the features' fingerprint (what matches.h5 is checked by)
    assert report["features_hash"] != plain["features_hash"]


def test_a_changed_mask_redetects_its_image_only(tmp_path: Path) -> None:
    images = _images(tmp_path)
    masks = tmp_path / "masks"
    _mask(masks / "view00.jpg.png", (slice(None), slice(0, W // 2)))
    _mask(masks / "view01.jpg.png", (slice(0, H // 2), slice(None)))
    ws = Workspace(tmp_path / "ws")
    first = detect_images(ws, images, _options(masks))
    again = detect_images(ws, images, _options(masks))
    assert again["counts"]["reused"] == 3 and again["features_hash"] == first["features_hash"]

    _mask(masks / "view01.jpg.png", (slice(H // 2, None), slice(None)))  # other half now
    changed = detect_images(ws, images, _options(masks))
    assert changed["counts"]["reused"] == 2 and changed["counts"]["new"] == 1
    kp = read_features(ws.features_path).images["view01.jpg"].keypoints
    assert len(kp) and np.all(kp[:, 1] < H // 2)

    (masks / "view00.jpg.png").unlink()  # no mask any more: detected again, unmasked
    unmasked = detect_images(ws, images, _options(masks))
    assert unmasked["counts"]["new"] == 1
    assert "view00.jpg" not in unmasked["masked_keypoints_per_image"]


def test_a_mask_of_the_wrong_size_is_an_error_naming_it(tmp_path: Path) -> None:
    images = _images(tmp_path)
    masks = tmp_path / "masks"
    _mask(masks / "view01.jpg.png", (slice(0, 10), slice(0, 10)), size=(W // 2, H // 2))
    with pytest.raises(SfmError, match=r"mask .*view01\.jpg\.png is 320 x 240 pixels, its "
                                       r"image 640 x 480"):
        detect_images(Workspace(tmp_path / "ws"), images, _options(masks))
    with pytest.raises(SfmError, match="--mask-path .*: no such folder"):
        _options(tmp_path / "nowhere").detect.check()


def test_the_flags_of_sfm_detect(tmp_path: Path) -> None:
    """--mask-path and --camera-per-folder from the command line: the top folder and sub/ get
    a camera each, the one mask is applied."""
    images = _images(tmp_path)
    masks = tmp_path / "masks"
    _mask(masks / "sub" / "view02.jpg.png", (slice(None), slice(0, W // 2)))
    sfm("detect", images, "-w", tmp_path / "ws", "--mask-path", masks, "--camera-per-folder",
        "-q", code=0)
    report = json.loads((tmp_path / "ws" / "reports" / "detect.json").read_text())
    assert report["counts"]["cameras"] == 2 and report["counts"]["masked_images"] == 1
    assert list(report["masked_keypoints_per_image"]) == ["sub/view02.jpg"]
    features = read_features(tmp_path / "ws" / "features.h5")
    assert features.images["view00.jpg"].camera_id == features.images["view01.jpg"].camera_id \
        != features.images["sub/view02.jpg"].camera_id
    bad = sfm("detect", images, "-w", tmp_path / "ws2", "--mask-path", tmp_path / "nowhere")
    assert bad.returncode == 1 and "no such folder" in bad.stderr
