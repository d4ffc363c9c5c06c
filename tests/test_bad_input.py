"""Bad input through the real entry point: the exit code, a message naming the file and the
problem, and what was (not) written."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from sfm_cli.io.colmap_model import read_model

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data"
K_FILE = SAMPLE / "K.txt"


def sfm(*args):
    return subprocess.run([sys.executable, "-m", "sfm_cli", *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT)


def sample_images(folder: Path, count: int, names=None) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    sources = sorted((SAMPLE / "images").glob("*.jpg"))[:count]
    out = []
    for k, src in enumerate(sources):
        dst = folder / (names[k] if names else src.name)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src, dst)
        out.append(dst)
    return out


def test_empty_folder(tmp_path):
    (tmp_path / "imgs").mkdir()
    proc = sfm("run", tmp_path / "imgs", "-w", tmp_path / "ws")
    assert proc.returncode == 1
    assert "imgs" in proc.stderr and "no images" in proc.stderr.lower()
    assert not (tmp_path / "ws" / "features.h5").exists()


def test_one_image_is_not_enough(tmp_path):
    sample_images(tmp_path / "imgs", 1)
    proc = sfm("detect", tmp_path / "imgs", "-w", tmp_path / "ws")
    assert proc.returncode == 1 and "two" in proc.stderr
    assert not (tmp_path / "ws" / "features.h5").exists()


def test_bad_files_beside_images_are_skipped_and_listed(tmp_path):
    folder = tmp_path / "imgs"
    images = sample_images(folder, 6)
    (folder / "notes.txt").write_text("not an image")
    (folder / "fake.jpg").write_text("not a jpeg either")
    (folder / "empty.png").write_bytes(b"")
    data = images[0].read_bytes()
    (folder / "truncated.jpg").write_bytes(data[: len(data) // 3])
    proc = sfm("run", folder, "-w", tmp_path / "ws", "--intrinsics", K_FILE, "-q")
    assert proc.returncode == 0, proc.stderr
    report = json.loads((tmp_path / "ws" / "reports" / "detect.json").read_text())
    skipped = {s["file"] for s in report["skipped_files"]}
    assert {"fake.jpg", "empty.png", "truncated.jpg"} <= skipped
    assert report["counts"]["images"] == 6
    rec = read_model(tmp_path / "ws" / "sparse" / "0")
    assert len(rec.images) == 6


def test_special_names_and_same_name_in_two_folders(tmp_path):
    names = ["a/view.jpg", "b/view.jpg", "mit Leerzeichen.jpg", "çà_ü€.jpg", "x y/z é.jpg"]
    sample_images(tmp_path / "imgs", len(names), names)
    proc = sfm("run", tmp_path / "imgs", "-w", tmp_path / "ws", "--intrinsics", K_FILE, "-q")
    assert proc.returncode == 0, proc.stderr
    rec = read_model(tmp_path / "ws" / "sparse" / "0")
    assert sorted(im.name for im in rec.images.values()) == sorted(names)


def test_image_kinds_are_handled(tmp_path):
    """Grayscale JPEG, RGBA PNG, 16-bit TIFF and a tiny 8x8 image next to normal ones."""
    folder = tmp_path / "imgs"
    images = sample_images(folder, 5)
    bgr = [cv2.imread(str(p)) for p in images]
    cv2.imwrite(str(folder / images[1].name), cv2.cvtColor(bgr[1], cv2.COLOR_BGR2GRAY))
    rgba = cv2.cvtColor(bgr[2], cv2.COLOR_BGR2BGRA)
    rgba[..., 3] = 128
    images[2].unlink()
    cv2.imwrite(str(folder / "alpha.png"), rgba)
    images[3].unlink()
    cv2.imwrite(str(folder / "deep.tif"), bgr[3].astype(np.uint16) * 257)
    cv2.imwrite(str(folder / "tiny.png"), np.full((8, 8, 3), 90, np.uint8))
    proc = sfm("run", folder, "-w", tmp_path / "ws", "--intrinsics", K_FILE, "-q",
               "--no-single-camera")
    assert proc.returncode == 0, proc.stderr
    report = json.loads((tmp_path / "ws" / "reports" / "detect.json").read_text())
    per_image = report["keypoints_per_image"]
    assert per_image["tiny.png"] == 0
    for name in ("alpha.png", "deep.tif", images[1].name):
        assert per_image[name] > 500, name
    rec = read_model(tmp_path / "ws" / "sparse" / "0")
    assert {"alpha.png", "deep.tif", images[1].name} <= {im.name for im in rec.images.values()}


def test_two_identical_images_make_no_model(tmp_path):
    folder = tmp_path / "imgs"
    (src,) = sample_images(folder, 1)
    shutil.copy(src, folder / "copy.jpg")
    proc = sfm("run", folder, "-w", tmp_path / "ws", "--intrinsics", K_FILE)
    assert proc.returncode == 1
    assert "initial pair" in proc.stderr and "matches.h5" in proc.stderr
    assert not (tmp_path / "ws" / "stages" / "bootstrap").exists()


def test_images_without_texture_are_a_clear_error(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for k in range(3):
        cv2.imwrite(str(folder / f"grey{k}.png"), np.full((240, 320), 128, np.uint8))
    proc = sfm("run", folder, "-w", tmp_path / "ws")
    assert proc.returncode == 1
    assert "initial pair" in proc.stderr
    assert not (tmp_path / "ws" / "sparse").exists()


@pytest.mark.parametrize("stage_file,producer", [("features.h5", "detect"),
                                                  ("matches.h5", "match")])
def test_corrupted_stage_files_name_the_file_and_the_stage(tmp_path, stage_file, producer):
    ws = tmp_path / "ws"
    sample_images(tmp_path / "imgs", 3)
    assert sfm("detect", tmp_path / "imgs", "-w", ws, "-q").returncode == 0
    assert sfm("match", "-w", ws, "-q").returncode == 0
    (ws / stage_file).write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(range(256)) * 8)
    proc = sfm("bootstrap", "-w", ws)
    assert proc.returncode == 1
    assert stage_file in proc.stderr and f"sfm {producer}" in proc.stderr


@pytest.mark.parametrize("params,message", [("600,320", "2 values"),
                                            ("-600,320,240,0", "positive"),
                                            ("0,320,240,0", "positive")])
def test_bad_camera_params(tmp_path, params, message):
    sample_images(tmp_path / "imgs", 2)
    proc = sfm("detect", tmp_path / "imgs", "-w", tmp_path / "ws", "--camera-params", params)
    assert proc.returncode == 1 and message in proc.stderr
    assert not (tmp_path / "ws" / "features.h5").exists()
