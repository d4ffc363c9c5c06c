"""Interrupted stages leave nothing a later stage would trust, and a fixed seed (and any
number of jobs) gives byte-identical models."""

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data"
RUN = ["run", SAMPLE / "images", "--intrinsics", SAMPLE / "K.txt", "-q"]
MODEL_FILES = ["cameras.bin", "images.bin", "points3D.bin"]


def sfm_cmd(*args):
    return [sys.executable, "-m", "sfm_cli", *map(str, args)]


def sfm(*args):
    proc = subprocess.run(sfm_cmd(*args), capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return proc


def model_bytes(ws: Path) -> dict[str, bytes]:
    return {name: (ws / "sparse" / "0" / name).read_bytes() for name in MODEL_FILES}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    ws = tmp_path_factory.mktemp("reference") / "ws"
    sfm(*RUN, "-w", ws)
    return model_bytes(ws)


def interrupt(args, ws: Path, sig: int, when) -> int:
    """Start ``sfm args``, send ``sig`` once ``when()`` holds, return the exit code."""
    proc = subprocess.Popen(sfm_cmd(*args, "-w", ws), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while not when() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the command finished before it could be interrupted"
    proc.send_signal(sig)
    return proc.wait(timeout=60)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_interrupted_detect_then_run_gives_the_same_model(tmp_path, reference, sig):
    ws = tmp_path / "ws"
    # Interrupt once detection is under way: the config is written before any work starts.
    code = interrupt(RUN, ws, sig, lambda: (ws / "config.yaml").exists())
    assert code != 0
    # features.h5 is either absent or complete; never a half file under the final name.
    assert not (ws / "features.h5").exists() or (ws / "reports" / "detect.json").exists()
    if sig == signal.SIGINT:
        assert not list(ws.rglob(".tmp-*")), "SIGINT must clean up its temporary files"
    sfm(*RUN, "-w", ws)
    assert model_bytes(ws) == reference


def test_killed_register_then_run_gives_the_same_model(tmp_path, reference):
    ws = tmp_path / "ws"
    for stage in (("detect", SAMPLE / "images", "--intrinsics", SAMPLE / "K.txt"), ("match",),
                  ("bootstrap",), ("triangulate",)):
        sfm(*stage, "-w", ws, "-q")
    # Kill register half-way: once its first model folder is being written or after 1 s.
    start = time.time()
    code = interrupt(["register", "-q"], ws, signal.SIGKILL, lambda: time.time() - start > 1.0)
    assert code != 0
    assert not (ws / "stages" / "registered" / "0" / "images.bin").exists()
    proc = sfm(*RUN[:-1], "-w", ws)
    assert "skipped" in proc.stderr or "up to date" in proc.stderr
    assert model_bytes(ws) == reference


def test_one_or_two_jobs_give_byte_identical_models(tmp_path, reference):
    ws = tmp_path / "ws"
    sfm(*RUN, "-w", ws, "--jobs", "1")
    assert model_bytes(ws) == reference
