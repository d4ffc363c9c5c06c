"""`sfm doctor` through the real entry point: a healthy workspace, then one broken file at a
time; each time the exit code, the file named and the stage to re-run."""

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import K_FILE, SAMPLE, copy_workspace, sfm

from sfm_cli.io.colmap_model import read_model, write_model


def doctor(ws: Path) -> tuple[int, list[str], str]:
    """Exit code, the output lines, and the last line (the verdict)."""
    proc = sfm("doctor", "-w", ws)
    lines = proc.stdout.strip().splitlines()
    return proc.returncode, lines, (lines[-1] if lines else proc.stderr)


def problems(lines: list[str]) -> list[str]:
    return [line for line in lines if line.startswith("problem")]


@pytest.fixture
def ws(sample_ws, tmp_path) -> Path:
    return copy_workspace(sample_ws, tmp_path / "ws")


def snapshot(root: Path) -> dict[str, float]:
    return {p.relative_to(root).as_posix(): p.stat().st_mtime_ns for p in root.rglob("*")}


def test_healthy_workspace_is_consistent_and_untouched(ws):
    before = snapshot(ws)
    code, lines, verdict = doctor(ws)
    assert code == 0, lines
    assert verdict == "workspace is consistent"
    assert not problems(lines)
    for name in ("features.h5", "matches.h5", "stages/bootstrap/", "stages/triangulated/",
                 "stages/registered/0/", "sparse/0/", "points.ply"):
        assert any(line.startswith("ok") and f" {name}:" in line for line in lines), name
    proc = sfm("doctor", "-w", ws, "--json")
    report = json.loads(proc.stdout)
    assert proc.returncode == 0 and report["consistent"] and report["rerun"] is None
    assert {f["status"] for f in report["findings"]} == {"ok"}
    assert snapshot(ws) == before, "doctor must write nothing into the workspace"


def test_deleted_matches(ws):
    (ws / "matches.h5").unlink()
    code, lines, verdict = doctor(ws)
    assert code == 1
    assert any("matches.h5" in line and "missing" in line for line in problems(lines))
    assert verdict.startswith("re-run: sfm match -w")


@pytest.mark.parametrize("damage", ["superblock", "dataset"])
def test_corrupted_features(ws, damage):
    if damage == "superblock":  # the file no longer opens: detect starts afresh
        with open(ws / "features.h5", "r+b") as f:
            f.write(bytes(range(256)) * 16)  # the first 4 KiB
    else:  # it opens, but one image is unreadable: detect re-detects that image
        with h5py.File(ws / "features.h5", "r+") as f:
            del f["images/view03.jpg/colors"]
    code, lines, verdict = doctor(ws)
    assert code == 1
    assert any(" features.h5:" in line and "corrupted" in line for line in problems(lines))
    assert str(SAMPLE / "images") in verdict  # the folder detect read, from its report
    assert verdict.startswith("re-run: sfm detect ")
    # The advice works: detect re-does what it cannot re-read, the rest stays consistent.
    assert sfm("detect", SAMPLE / "images", "-w", ws, "-q").returncode == 0
    code, lines, verdict = doctor(ws)
    assert code == 0 and verdict == "workspace is consistent", lines


def test_features_of_another_image_subset_make_matches_stale(ws, tmp_path):
    subset = tmp_path / "subset"
    subset.mkdir()
    for src in sorted((SAMPLE / "images").glob("*.jpg"))[:8]:
        shutil.copy(src, subset / src.name)
    proc = sfm("detect", subset, "-w", ws, "--intrinsics", K_FILE, "-q")
    assert proc.returncode == 0, proc.stderr
    code, lines, verdict = doctor(ws)
    assert code == 1
    assert any("matches.h5" in line and "features_hash" in line for line in problems(lines))
    # The models name view08/view09, which the new features.h5 lacks: later, not earliest.
    assert any("sparse/0/" in line and "not in features.h5" in line for line in problems(lines))
    assert verdict.startswith("re-run: sfm match -w") and "sfm detect" not in verdict


def test_model_with_a_keypoint_beyond_the_features(ws):
    model = ws / "stages" / "triangulated"
    rec = read_model(model)
    image_id = int(rec.obs_image[0])
    image = rec.images[image_id]
    n = len(image.keypoints)
    image.keypoints = np.vstack([image.keypoints, [[1.0, 1.0]]])
    rec.obs_keypoint[0] = n  # a keypoint features.h5 does not have
    write_model(rec, model)
    code, lines, verdict = doctor(ws)
    assert code == 1
    bad = [line for line in problems(lines) if "stages/triangulated/" in line]
    assert any("point2D" in line and f"point2D {n}" in line for line in bad), lines
    assert verdict.startswith("re-run: sfm triangulate -w")


@pytest.mark.parametrize("target", ["features.h5", "reports/triangulate.json"])
def test_wrong_format_version(ws, target):
    if target.endswith(".h5"):
        with h5py.File(ws / target, "r+") as f:
            f.attrs["format_version"] = 99
        version, stage = "99", "detect"
    else:
        report = json.loads((ws / target).read_text())
        report["format_version"] = 0
        (ws / target).write_text(json.dumps(report))
        version, stage = "0", "triangulate"
    code, lines, verdict = doctor(ws)
    assert code == 1
    assert any(target in line and f"version {version}" in line for line in problems(lines))
    assert verdict.startswith(f"re-run: sfm {stage} ")


def test_leftovers_are_to_clean_and_doctor_clean_removes_them(ws):
    (ws / ".tmp-matches.h5-4242424").write_bytes(b"half written")  # no such PID is running
    (ws / "stages" / ".tmp-bootstrap-4242424").mkdir()
    (ws / "stages" / ".tmp-bootstrap-4242424" / "cameras.bin").write_bytes(b"x")
    stale = ws / "checkpoints" / "match"  # older than matches.h5: a run ended in between
    stale.mkdir(parents=True)
    (stale / "a.h5").write_bytes(b"x")
    os.utime(stale / "a.h5", (1e9, 1e9))
    resumable = ws / "checkpoints" / "detect"  # newer than features.h5: the next run's
    resumable.mkdir()
    (resumable / "b.npz").write_bytes(b"x")
    code, lines, verdict = doctor(ws)
    assert code == 0, lines
    assert verdict == (f"workspace is consistent, with 3 leftover(s) to clean: sfm doctor "
                       f"--clean -w {ws}")
    to_clean = [line for line in lines if line.startswith("clean") and "leftover" in line]
    assert any(".tmp-matches.h5-4242424" in line for line in to_clean)
    assert any("stages/.tmp-bootstrap-4242424/" in line for line in to_clean)
    assert any("checkpoints/match/" in line and "older than matches.h5" in line
               for line in to_clean)
    assert not any("cameras.bin" in line for line in lines)  # not inside a leftover
    assert any(line.startswith("note") and "checkpoints/detect/" in line and "resumes" in line
               for line in lines)

    proc = sfm("doctor", "--clean", "-w", ws, code=0)
    assert sorted(line.split()[1] for line in proc.stderr.splitlines()) == sorted(
        str(p) for p in (ws / ".tmp-matches.h5-4242424", ws / "stages" /
                         ".tmp-bootstrap-4242424", stale))
    assert proc.stdout.strip().splitlines()[-1] == "workspace is consistent"
    assert not (ws / ".tmp-matches.h5-4242424").exists() and not stale.exists()
    assert (resumable / "b.npz").exists()  # kept for the next run to resume from


def test_missing_workspace(tmp_path):
    proc = sfm("doctor", "-w", tmp_path / "absent")
    assert proc.returncode == 1
    assert "absent" in proc.stderr and "does not exist" in proc.stderr
    assert not (tmp_path / "absent").exists()
