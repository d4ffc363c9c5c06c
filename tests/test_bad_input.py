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
from conftest import K_FILE, ROOT, SAMPLE, TEMPLE, copy_workspace, sfm, sfm_command

from sfm_cli.io.colmap_model import read_model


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


# --- two unrelated scenes in one folder ---------------------------------------------------
TEMPLE_IMAGES = TEMPLE / "images"


def _one_line(text: str) -> str:
    """The CLI's log lines wrap at the terminal width: compare with whitespace collapsed."""
    return " ".join(text.split())


@pytest.mark.skipif(not TEMPLE_IMAGES.is_dir(), reason=f"{TEMPLE_IMAGES} is absent")
def test_two_unrelated_scenes_make_separate_models_and_list_the_rest(tmp_path):
    folder = tmp_path / "imgs"
    boxes = {p.name for p in sample_images(folder, 6)}
    temple = set()
    for src in sorted(TEMPLE_IMAGES.glob("*.png"))[:6]:
        shutil.copy(src, folder / src.name)
        temple.add(src.name)
    ws = tmp_path / "ws"
    # the two scenes have different cameras: one shared camera would be wrong for either
    proc = sfm("run", folder, "-w", ws, "--no-single-camera")
    assert proc.returncode == 0, proc.stderr
    models = [{im.name for im in read_model(path).images.values()}
              for path in sorted((ws / "sparse").iterdir())]
    assert models and all(models)
    for names in models:
        assert names <= boxes or names <= temple, f"a model mixes the two scenes: {names}"
    in_models = [name for names in models for name in names]
    assert len(in_models) == len(set(in_models)), "an image is in two models"
    assert boxes <= set(in_models), "the synthetic scene is complete in one model"
    report = json.loads((ws / "reports" / "register.json").read_text())
    unregistered = report["unregistered_images"]
    assert set(in_models).isdisjoint(unregistered)
    assert set(in_models) | set(unregistered) == boxes | temple
    assert set(report["unregistered_reasons"]) == set(unregistered)
    assert report["counts"]["unregistered"] == len(unregistered)
    # either the temple is a model of its own, or its images are listed as unregistered
    assert len(models) >= 2 or temple <= set(unregistered)
    out = _one_line(proc.stderr + proc.stdout)
    if unregistered:
        assert f"{len(unregistered)} of 12 images were not registered" in out
        assert all(name in out for name in unregistered)
    assert f"the images make {len(models)} separate models" in out or len(models) == 1


# --- a workspace written by another version of the file layout ----------------------------
@pytest.fixture(scope="module")
def matched_ws(tmp_path_factory):
    """A workspace after `sfm detect`, `sfm match` and `sfm bootstrap` on 3 sample images."""
    root = tmp_path_factory.mktemp("layout")
    sample_images(root / "imgs", 3)
    ws = root / "ws"
    for args in (("detect", root / "imgs"), ("match",), ("bootstrap",)):
        proc = sfm(*args, "-w", ws, "-q")
        assert proc.returncode == 0, proc.stderr
    return ws


def _set_h5_version(path: Path, version: int) -> None:
    import h5py

    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = version


def test_features_of_another_layout_version_are_refused_by_match(matched_ws, tmp_path):
    from sfm_cli import WORKSPACE_FORMAT_VERSION

    ws = copy_workspace(matched_ws, tmp_path / "ws")
    (ws / "matches.h5").unlink()
    _set_h5_version(ws / "features.h5", WORKSPACE_FORMAT_VERSION + 1)
    proc = sfm("match", "-w", ws)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    message = _one_line(proc.stderr)
    assert str(ws / "features.h5") in message
    assert f"layout version {WORKSPACE_FORMAT_VERSION + 1}" in message
    assert f"reads version {WORKSPACE_FORMAT_VERSION}" in message
    assert "re-run `sfm detect`" in message
    assert not (ws / "matches.h5").exists()


def test_matches_of_another_layout_version_are_refused_by_bootstrap(matched_ws, tmp_path):
    from sfm_cli import WORKSPACE_FORMAT_VERSION

    ws = copy_workspace(matched_ws, tmp_path / "ws")
    shutil.rmtree(ws / "stages")
    _set_h5_version(ws / "matches.h5", 0)
    proc = sfm("bootstrap", "-w", ws)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    message = _one_line(proc.stderr)
    assert str(ws / "matches.h5") in message
    assert "layout version 0" in message and f"reads version {WORKSPACE_FORMAT_VERSION}" in message
    assert "re-run `sfm match`" in message
    assert not (ws / "stages" / "bootstrap").exists()


def test_model_of_another_layout_version_is_refused_then_redone_by_run(matched_ws, tmp_path):
    """A stage's model records its layout version only in its report: a later stage refuses
    a model whose report records another version; `sfm run` redoes that stage instead."""
    from sfm_cli import WORKSPACE_FORMAT_VERSION

    ws = copy_workspace(matched_ws, tmp_path / "ws")
    report_path = ws / "reports" / "bootstrap.json"
    report = json.loads(report_path.read_text())
    assert report["format_version"] == WORKSPACE_FORMAT_VERSION
    report["format_version"] = 0
    report_path.write_text(json.dumps(report))
    proc = sfm("triangulate", "-w", ws)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    message = _one_line(proc.stderr)
    assert str(ws / "stages" / "bootstrap") in message and str(report_path) in message
    assert "layout version 0" in message
    assert f"reads layout version {WORKSPACE_FORMAT_VERSION}" in message
    assert "re-run `sfm bootstrap`" in message
    assert not (ws / "stages" / "triangulated").exists()
    proc = sfm("run", matched_ws.parent / "imgs", "-w", ws)
    assert proc.returncode == 0, proc.stderr
    out = _one_line(proc.stderr)
    assert "detect is up to date" in out and "running bootstrap" in out
    assert json.loads(report_path.read_text())["format_version"] == WORKSPACE_FORMAT_VERSION
    assert (ws / "sparse" / "0").is_dir()


def test_exif_orientation_is_reported_and_not_applied(tmp_path):
    """COLMAP's convention: the pixels as stored, whatever the EXIF orientation says."""
    from PIL import Image

    folder = tmp_path / "imgs"
    images = sample_images(folder, 6)
    rotated = images[2]
    with Image.open(rotated) as im:
        im.load()
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 degrees clockwise to display"
    im.save(rotated, exif=exif, quality=95)
    with Image.open(rotated) as check:
        assert check.getexif()[0x0112] == 6
        stored_size = check.size  # (640, 480): the rotated view would be 480 x 640
    proc = sfm("run", folder, "-w", tmp_path / "ws", "--intrinsics", K_FILE, "-q")
    assert proc.returncode == 0, proc.stderr
    assert "orientation" in proc.stderr and rotated.name in proc.stderr  # the warning
    report = json.loads((tmp_path / "ws" / "reports" / "detect.json").read_text())
    assert report["exif_orientation"] == {rotated.name: 6}
    rec = read_model(tmp_path / "ws" / "sparse" / "0")
    (image,) = [im for im in rec.images.values() if im.name == rotated.name]
    camera = rec.cameras[image.camera_id]
    assert (camera.width, camera.height) == stored_size


# The peak RSS of a command run as the only child of a fresh interpreter (scripts/bench.py).
PEAK_RSS = ("import resource, subprocess, sys; rc = subprocess.call(sys.argv[1:]); "
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr); "
            "sys.exit(rc)")


def test_huge_jpeg_is_detected_in_bounded_memory(tmp_path):
    """A 12000 x 9000 JPEG is decoded reduced (by 8 for max_image_size 1000), not at 324 MB.

    The bound of 450 MB sits between the peaks measured with the reduced decode and with the
    full-resolution decode it replaced (docs/DECISIONS.md): the full-resolution pixels alone
    (324 MB as RGB, plus a second copy when converting from BGR) cannot fit beside the
    interpreter, OpenCV and SIFT.
    """
    from sfm_cli.io.features import read_features

    folder = tmp_path / "imgs"
    sample_images(folder, 4)
    src = cv2.imread(str(folder / "view00.jpg"))
    (folder / "view00.jpg").unlink()
    # The same scene at 12000 x 9000 (the samples are 4:3), with noise at 1/4 resolution so
    # that the file is not trivially compressible; made fast, written once.
    big = cv2.resize(src, (12000, 9000), interpolation=cv2.INTER_LINEAR)
    del src
    noise = np.random.default_rng(0).integers(0, 24, size=(2250, 3000, 3), dtype=np.uint8)
    cv2.add(big, cv2.resize(noise, (12000, 9000), interpolation=cv2.INTER_NEAREST), dst=big)
    ok, buf = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 75])
    assert ok
    del big
    buf.tofile(str(folder / "huge.jpg"))
    ws = tmp_path / "ws"
    proc = subprocess.run([sys.executable, "-c", PEAK_RSS,
                           *sfm_command("detect", folder, "-w", ws, "--jobs", "1",
                                        "--max-image-size", "1000", "-q")],
                          capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    peak_mb = int(proc.stderr.strip().splitlines()[-1]) / 1024  # ru_maxrss is in KiB
    assert peak_mb < 450, f"peak RSS {peak_mb:.0f} MB"
    assert "DecompressionBomb" not in proc.stderr  # Pillow reads the header only
    report = json.loads((ws / "reports" / "detect.json").read_text())
    assert report["reduced_decoding"] == {"huge.jpg": 8}
    assert report["keypoints_per_image"]["huge.jpg"] > 0
    (camera,) = [c for c in report["cameras"] if c["num_images"] == 1]
    assert (camera["width"], camera["height"]) == (12000, 9000)
    huge = read_features(ws / "features.h5").images["huge.jpg"]
    assert (huge.width, huge.height) == (12000, 9000)
    # keypoints in full-resolution pixels, spread over the whole image
    assert huge.keypoints[:, 0].max() > 9000 and huge.keypoints[:, 0].max() <= 12000
    assert huge.keypoints[:, 1].max() > 6000 and huge.keypoints[:, 1].max() <= 9000


# --- damaged parts of earlier outputs are redone, not trusted and not fatal -----------------
def test_damaged_image_in_features_is_detected_again(matched_ws, tmp_path):
    import h5py

    ws = copy_workspace(matched_ws, tmp_path / "ws")
    with h5py.File(ws / "features.h5", "a") as f:
        victim = sorted(f["images"])[1]
        del f["images"][victim]["descriptors"]
    proc = sfm("detect", matched_ws.parent / "imgs", "-w", ws, "-q")
    assert proc.returncode == 0, proc.stderr
    assert victim in proc.stderr and "re-detecting" in proc.stderr
    report = json.loads((ws / "reports" / "detect.json").read_text())
    assert report["counts"]["reused"] == 2 and report["counts"]["new"] == 1
    with h5py.File(ws / "features.h5") as f:
        assert f["images"][victim]["descriptors"].shape[0] > 0


def test_damaged_pair_in_matches_is_computed_again(matched_ws, tmp_path):
    import h5py

    ws = copy_workspace(matched_ws, tmp_path / "ws")
    with h5py.File(ws / "matches.h5", "a") as f:
        victim = f["pairs/name0"].asstr()[0], f["pairs/name1"].asstr()[0]
        f["pairs/model"][0] = "bogus"
    proc = sfm("match", "-w", ws, "-q")
    assert proc.returncode == 0, proc.stderr
    assert "recomputing pair" in proc.stderr and "bogus" in proc.stderr
    counts = json.loads((ws / "reports" / "match.json").read_text())["counts"]
    assert counts["pairs_computed"] == 1 and counts["pairs_reused"] == counts["pairs"] - 1
    with h5py.File(ws / "matches.h5") as f:
        row = list(zip(f["pairs/name0"].asstr()[()], f["pairs/name1"].asstr()[()])).index(victim)
        assert f["pairs/model"].asstr()[row] in ("E", "F", "H", "none")


@pytest.mark.parametrize("dataset", ["putative", "R"])  # match rows; a per-pair table
def test_damaged_matches_fail_their_checksum_and_are_computed_again(matched_ws, tmp_path,
                                                                     dataset):
    import h5py

    ws = copy_workspace(matched_ws, tmp_path / "ws")
    with h5py.File(ws / "matches.h5") as f:
        chunk = f["pairs"][dataset].id.get_chunk_info(0)
    with open(ws / "matches.h5", "r+b") as f:  # flip bytes inside the dataset's first chunk
        f.seek(chunk.byte_offset + 16)
        data = bytearray(f.read(8))
        f.seek(chunk.byte_offset + 16)
        f.write(bytes(b ^ 0xFF for b in data))
    proc = sfm("bootstrap", "-w", ws, "-q")  # a later stage does not trust them
    assert proc.returncode != 0 and str(ws / "matches.h5") in proc.stderr
    assert "corrupted" in proc.stderr and "sfm match" in proc.stderr
    proc = sfm("match", "-w", ws, "-q")
    assert proc.returncode == 0, proc.stderr
    if dataset == "putative":  # the pairs of that chunk (here all); a table: the whole file
        assert "recomputing pair" in proc.stderr
    counts = json.loads((ws / "reports" / "match.json").read_text())["counts"]
    assert counts["pairs_computed"] == counts["pairs"]  # the 3 pairs share the one chunk
    assert sfm("bootstrap", "-w", ws, "-q").returncode == 0


def test_damaged_report_makes_run_redo_the_stage_and_info_say_so(matched_ws, tmp_path):
    ws = copy_workspace(matched_ws, tmp_path / "ws")
    report = ws / "reports" / "match.json"
    report.write_text('{"stage": "match", "timings": {')  # cut short
    proc = sfm("run", matched_ws.parent / "imgs", "-w", ws, "-q")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(report.read_text())["stage"] == "match"
    assert json.loads((ws / "reports" / "run.json").read_text())["ran"][0] == "match"
    report.write_text("[]")
    proc = sfm("info", "-w", ws)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert str(report) in _one_line(proc.stderr) and "sfm match" in proc.stderr
