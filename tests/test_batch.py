"""`sfm batch`: the job table, exit codes, reruns that skip, --retry-failed, a crashing job as a
failed row; and detect + match on a Dask LocalCluster giving the same h5 content as locally."""

import csv
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import psutil
import pytest
from conftest import K_FILE, ROOT, SAMPLE, sfm, sfm_command

from sfm_cli.commands import batch
from sfm_cli.errors import SfmError
from sfm_cli.options import Options

SUBSET = sorted((SAMPLE / "images").glob("*.jpg"))[:5]  # small enough for a fast batch


def image_folder(path: Path, images: list[Path]) -> Path:
    path.mkdir(parents=True)
    for image in images:
        shutil.copy2(image, path / image.name)
    return path


@pytest.fixture
def folders(tmp_path) -> list[Path]:
    """A folder of five sample images, an empty folder and a folder of non-images."""
    junk = tmp_path / "in" / "junk"
    junk.mkdir(parents=True)
    (junk / "notes.txt").write_text("not an image\n")
    (junk / "broken.jpg").write_bytes(b"\xff\xd8 not really a JPEG")
    empty = tmp_path / "in" / "empty"
    empty.mkdir()
    return [image_folder(tmp_path / "in" / "views", SUBSET), empty, junk]


def table(out: Path) -> dict[str, dict]:
    rows = {r["name"]: r for r in json.loads((out / "batch.json").read_text())["jobs"]}
    with open(out / "batch.csv", newline="") as f:
        csv_rows = {r["name"]: r for r in csv.DictReader(f)}
    assert csv_rows.keys() == rows.keys()
    for name, row in rows.items():  # the CSV says the same as the JSON
        assert csv_rows[name]["status"] == row["status"]
        assert csv_rows[name]["error"] == (row["error"] or "")
    return rows


def test_batch_table_rerun_and_retry_failed(tmp_path, folders):
    out = tmp_path / "out"
    args = ["batch", *folders, "-o", out, "--jobs", "2", "--intrinsics", K_FILE]
    proc = sfm(*args, code=1)  # two bad folders: exit 1, the good one still done
    rows = table(out)
    assert [rows[n]["status"] for n in ("views", "empty", "junk")] == ["done", "failed",
                                                                       "failed"]
    views = rows["views"]
    assert views["registered"] == views["images"] == 5 and views["points"] > 100
    assert (out / "views" / "sparse" / "0" / "images.bin").is_file()
    assert "has no images" in rows["empty"]["error"]
    assert "usable image" in rows["junk"]["error"] and "broken.jpg" in rows["junk"]["error"]
    assert "has no images" in proc.stdout  # the summary table names the reasons
    log_text = (out / "views" / batch.LOG_NAME).read_text()
    assert "running bundle-adjust" in log_text

    # A rerun starts no job: the complete one is up to date, the failed ones are left failed.
    model = out / "views" / "sparse" / "0" / "images.bin"
    mtime = model.stat().st_mtime_ns
    sfm(*args, "-q", code=1)
    rows = table(out)
    assert rows["views"]["action"] == "skipped: up to date"
    assert rows["views"]["points"] == views["points"]
    assert rows["empty"]["action"].startswith("left failed")
    assert model.stat().st_mtime_ns == mtime
    assert (out / "views" / batch.LOG_NAME).read_text() == log_text  # no process started
    assert (out / "empty" / batch.LOG_NAME).read_text().count("=== sfm batch") == 1

    # Images added to the empty folder: --retry-failed reconstructs it; junk fails again.
    for image in SUBSET[:4]:
        shutil.copy2(image, folders[1] / image.name)
    sfm(*args, "-q", "--retry-failed", code=1)
    rows = table(out)
    assert rows["empty"]["status"] == "done" and rows["empty"]["registered"] == 4
    assert rows["junk"]["status"] == "failed" and rows["junk"]["action"] == "ran"
    assert rows["views"]["action"] == "skipped: up to date"
    assert (out / "empty" / batch.LOG_NAME).read_text().count("=== sfm batch") == 2

    # Only good folders: exit 0.
    sfm("batch", folders[0], folders[1], "-o", out, "--intrinsics", K_FILE, "-q", code=0)


def test_folders_sharing_a_name_are_an_error(tmp_path):
    a, b = tmp_path / "a" / "scene", tmp_path / "b" / "scene"
    a.mkdir(parents=True)
    b.mkdir(parents=True)
    proc = sfm("batch", a, b, "-o", tmp_path / "out", code=1)
    assert "two folders share the name 'scene'" in proc.stderr
    assert str(a) in proc.stderr and str(b) in proc.stderr
    assert not (tmp_path / "out" / "batch.json").exists()  # nothing started


def test_a_crashing_job_is_a_failed_row(tmp_path, monkeypatch):
    """A job that dies of SIGSEGV is a failed row naming the signal; the others go on."""
    crash = "import os, signal; os.kill(os.getpid(), signal.SIGSEGV)"
    monkeypatch.setattr(batch, "_job_command", lambda spec: [sys.executable, "-c", crash])
    folders = [tmp_path / name for name in ("one", "two", "three")]
    for folder in folders:
        folder.mkdir()
    result = batch.run(folders, tmp_path / "out", Options(), batch.BatchSettings(jobs=2))
    assert result["exit_code"] == 1
    assert [r["status"] for r in result["rows"]] == ["failed"] * 3
    assert {r["error"] for r in result["rows"]} == {"crashed: killed by SIGSEGV"}
    assert len(table(tmp_path / "out")) == 3


def test_job_names():
    with pytest.raises(SfmError, match="cannot name a workspace"):
        batch.job_names([Path("/")])
    assert list(batch.job_names([Path("a/x"), Path("b/y")])) == ["x", "y"]


def h5_contents(path: Path) -> dict[str, object]:
    """Every dataset's values and every attribute of an HDF5 file, by path."""
    contents: dict[str, object] = {}
    with h5py.File(path, "r") as f:
        def visit(name: str, obj: object) -> None:
            if isinstance(obj, h5py.Dataset):
                contents[name] = obj[()]
            contents[f"{name}@attrs"] = {k: obj.attrs[k] for k in obj.attrs}

        f.visititems(visit)
        contents["@attrs"] = {k: f.attrs[k] for k in f.attrs}
    return contents


def same(a: object, b: object) -> bool:
    """Equal values, NaN equal to NaN (a missing EXIF focal length)."""
    try:
        return bool(np.array_equal(a, b, equal_nan=True))
    except TypeError:  # strings and bytes have no NaN
        return bool(np.array_equal(a, b))


def assert_same_h5(a: Path, b: Path) -> None:
    ca, cb = h5_contents(a), h5_contents(b)
    assert ca.keys() == cb.keys()
    for key, value in ca.items():
        if isinstance(value, dict):
            assert value.keys() == cb[key].keys(), key
            for attr, v in value.items():
                assert same(v, cb[key][attr]), f"{key} {attr}"
        else:
            assert same(value, cb[key]), key


def test_dask_detect_and_match_give_the_same_files_as_local(tmp_path):
    images = image_folder(tmp_path / "images", SUBSET)
    local, dask = tmp_path / "local", tmp_path / "dask"
    for ws, executor in ((local, "local"), (dask, "dask")):
        sfm("detect", images, "-w", ws, "--jobs", "2", "--executor", executor, "-q", code=0)
        sfm("match", "-w", ws, "--jobs", "2", "--executor", executor, "-q", code=0)
    assert json.loads((dask / "reports" / "detect.json").read_text())["workers"] == "dask"
    assert json.loads((dask / "reports" / "match.json").read_text())["executor"] == "dask"
    assert_same_h5(local / "features.h5", dask / "features.h5")
    assert_same_h5(local / "matches.h5", dask / "matches.h5")


def test_sigterm_stops_the_batch_and_its_jobs(tmp_path):
    """SIGTERM (a scheduler's time limit) to a batch: it exits 143 at once, its running job
    stops too, and the next batch finishes the job."""
    folder = image_folder(tmp_path / "views", SUBSET)
    out = tmp_path / "out"
    args = ["batch", folder, "-o", out, "--intrinsics", K_FILE, "-q"]
    proc = subprocess.Popen(sfm_command(*args), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while not (out / "views" / "config.yaml").exists() and time.time() < deadline:
        time.sleep(0.05)  # the job has started its `sfm run`
    batch_process = psutil.Process(proc.pid)
    jobs = batch_process.children()
    assert jobs, "no job process"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 143
    psutil.wait_procs(jobs, timeout=20)
    assert not any(job.is_running() for job in jobs)
    assert table(out)["views"]["status"] == "pending"
    sfm(*args, code=0)
    assert table(out)["views"]["status"] == "done"
