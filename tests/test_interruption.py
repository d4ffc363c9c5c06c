"""Interrupted stages (Ctrl-C, SIGTERM, SIGKILL) leave nothing a later stage would trust, an
interrupted detect or match resumes from its checkpoints, and a fixed seed (and any number of
jobs) gives byte-identical models."""

import json
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    ROOT,
    SAMPLE,
    copy_workspace,
    detect_images,
    h5_differences,
    same_pair,
    sfm,
    sfm_command,
)

from sfm_cli.errors import Terminated
from sfm_cli.features.sift import detection_options
from sfm_cli.io.features import checkpoint_key, read_features
from sfm_cli.io.images import file_hash
from sfm_cli.io.matches import MatchFile, read_matches
from sfm_cli.options import Options
from sfm_cli.stages import detect, match
from sfm_cli.workspace import Workspace

RUN = ["run", SAMPLE / "images", "--intrinsics", SAMPLE / "K.txt", "-q"]
MODEL_FILES = ["cameras.bin", "images.bin", "points3D.bin"]
NUM_IMAGES = len(list((SAMPLE / "images").glob("*.jpg")))
# The exit codes of an interrupted command. SIGINT: 130, or death by SIGINT, which a shell
# reports as 130 too: under `python -m`, CPython ends the process by SIGINT after a handled
# KeyboardInterrupt if the interrupt came while code compiled from a string ran (numba's
# generated code, as its cached kernels load): `run_eval_code_obj` sets a flag that
# `Py_RunMain` checks at exit.
EXIT_CODES = {signal.SIGINT: (130, -signal.SIGINT), signal.SIGKILL: (-signal.SIGKILL,)}


def model_bytes(ws: Path) -> dict[str, bytes]:
    return {name: (ws / "sparse" / "0" / name).read_bytes() for name in MODEL_FILES}


@pytest.fixture(scope="module")
def reference(sample_ws):
    """The model of an uninterrupted `sfm run` (RUN) of sample_data."""
    return model_bytes(sample_ws)


def interrupt(args, ws: Path, sig: int, when) -> int:
    """Start ``sfm args``, send ``sig`` once ``when()`` holds, return the exit code."""
    # SIGINT's default action for the child, even where this test runs with SIGINT ignored
    # (a background job): Python then raises KeyboardInterrupt as in a terminal.
    proc = subprocess.Popen(sfm_command(*args, "-w", ws), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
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
    sfm(*RUN, "-w", ws, code=0)
    assert model_bytes(ws) == reference


@pytest.fixture(scope="module")
def triangulated_ws(tmp_path_factory) -> Path:
    """sample_data through `sfm triangulate`, stage by stage: the state register starts from.
    Read it only; a test takes a copy."""
    ws = tmp_path_factory.mktemp("triangulated") / "ws"
    for stage in (("detect", SAMPLE / "images", "--intrinsics", SAMPLE / "K.txt"), ("match",),
                  ("bootstrap",), ("triangulate",)):
        sfm(*stage, "-w", ws, "-q", code=0)
    return ws


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_interrupted_register_then_run_redoes_only_register_on(tmp_path, reference,
                                                               triangulated_ws, sig):
    ws = copy_workspace(triangulated_ws, tmp_path / "ws")
    # Interrupt register once it is under way (the command saves the config just before the
    # stage starts; the stage takes seconds on sample_data). A fixed delay instead raced
    # with the start: on a loaded machine SIGINT came during the imports (exit by the
    # signal), on a fast one after the stage had finished (exit 0).
    config = ws / "config.yaml"
    saved = config.stat().st_mtime_ns
    code = interrupt(["register", "-q"], ws, sig,
                     lambda: config.stat().st_mtime_ns != saved)
    assert code in EXIT_CODES[sig]
    assert not (ws / "stages" / "registered" / "0" / "images.bin").exists()
    if sig == signal.SIGINT:
        assert not list(ws.rglob(".tmp-*")), "SIGINT must clean up its temporary files"
    sfm(*RUN[:-1], "-w", ws, code=0)
    run_report = json.loads((ws / "reports" / "run.json").read_text())
    assert run_report["ran"] == ["register", "bundle_adjust"]
    assert model_bytes(ws) == reference


def test_one_or_two_jobs_give_byte_identical_models(tmp_path, reference):
    ws = tmp_path / "ws"
    sfm(*RUN, "-w", ws, "--jobs", "1", code=0)
    assert model_bytes(ws) == reference


def checkpoint_files(ws: Path) -> list[Path]:
    return sorted(Workspace(ws).detect_checkpoint_dir.glob("*.npz"))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])  # SIGTERM: see match's
def test_interrupted_detect_resumes_from_its_checkpoint(tmp_path, reference, sig):
    ws = tmp_path / "ws"
    # Two workers whatever the machine, so that the ten images take a few seconds and the
    # signal lands while detection is under way; the checkpoint does not depend on jobs.
    code = interrupt([*RUN, "--jobs", "2"], ws, sig, lambda: len(checkpoint_files(ws)) >= 2)
    assert code in EXIT_CODES[sig]
    assert not (ws / "features.h5").exists(), "detect finished before it was interrupted"
    done = len(checkpoint_files(ws))
    assert 2 <= done < NUM_IMAGES
    if sig == signal.SIGINT:
        assert not list(ws.rglob(".tmp-*")), "SIGINT must clean up its temporary files"
    sfm(*RUN, "-w", ws, code=0)
    counts = json.loads((ws / "reports" / "detect.json").read_text())["counts"]
    assert counts["images"] == NUM_IMAGES and counts["reused"] == 0
    assert counts["resumed"] == done  # every checkpoint written before the signal is used
    assert counts["new"] == NUM_IMAGES - counts["resumed"]
    assert not (ws / "checkpoints").exists(), "the checkpoint is removed once features.h5 is"
    assert model_bytes(ws) == reference


def test_damaged_checkpoint_files_are_detected_again(tmp_path, monkeypatch):
    images = tmp_path / "images"
    images.mkdir()
    for src in sorted((SAMPLE / "images").glob("*.jpg"))[:6]:
        shutil.copy(src, images / src.name)
    names = sorted(p.name for p in images.iterdir())
    opts = Options()
    opts.detect.jobs = 1
    params = detection_options(opts.detect)
    ws = Workspace(tmp_path / "ws")

    # Interrupt (as Ctrl-C would) when the sixth image is about to be detected.
    real_task = detect._detect_task

    def task_then_interrupt(task):
        if task[1] == names[5]:
            raise KeyboardInterrupt
        return real_task(task)

    monkeypatch.setattr(detect, "_detect_task", task_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        detect_images(ws, images, opts)
    monkeypatch.undo()
    assert not ws.features_path.exists()
    path = {n: ws.detect_checkpoint_dir / f"{checkpoint_key(n, file_hash(images / n), params)}.npz"
            for n in names}
    assert sorted(checkpoint_files(ws.root)) == sorted(path[n] for n in names[:5])

    data = path[names[0]].read_bytes()
    path[names[0]].write_bytes(data[: len(data) // 2])  # truncated
    flipped = bytearray(path[names[1]].read_bytes())
    flipped[len(flipped) // 2] ^= 0xFF  # one byte changed, in the descriptors
    path[names[1]].write_bytes(bytes(flipped))
    path[names[2]].write_bytes(b"")  # a rename that the disk lost the data of
    shutil.copy(path[names[4]], path[names[3]])  # another image's checkpoint under this name
    report = detect_images(ws, images, opts)
    assert report["counts"]["resumed"] == 1  # names[4], the intact one
    assert report["counts"]["new"] == 5 and report["counts"]["images"] == 6
    assert not ws.detect_checkpoint_dir.exists()

    fresh = Workspace(tmp_path / "fresh")
    detect_images(fresh, images, opts)
    a, b = read_features(fresh.features_path), read_features(ws.features_path)
    assert a.features_hash == b.features_hash and list(a.images) == list(b.images)
    for name, im in a.images.items():
        other = b.images[name]
        assert np.array_equal(im.keypoints, other.keypoints)
        assert np.array_equal(im.descriptors, other.descriptors)
        assert np.array_equal(im.colors, other.colors)
        assert (im.width, im.height, im.camera_id) == (other.width, other.height,
                                                         other.camera_id)


# --- match ---------------------------------------------------------------------------------------
def match_checkpoint_pairs(ws: Path) -> int:
    """The pairs in the match checkpoints of ``ws`` (0 while a batch is being written)."""
    total = 0
    for path in Workspace(ws).match_checkpoint_dir.glob("*.h5"):
        with MatchFile(path) as mf:
            total += len(mf)
    return total


def test_sigterm_during_match_keeps_finished_pairs_and_the_rerun_matches_the_rest(
        tmp_path, sample_ws):
    """SIGTERM (a scheduler's time limit) during `sfm match`: exit 143, no temporary files,
    the finished pairs kept and reported by doctor; the next run matches only the others and
    writes the matches.h5 of an uninterrupted run."""
    ws = copy_workspace(sample_ws, tmp_path / "ws")
    (ws / "matches.h5").unlink()
    checkpoints = Workspace(ws).match_checkpoint_dir
    # One job, so that the 45 pairs take a few seconds and a batch is saved (every second)
    # before the end.
    code = interrupt(["match", "--jobs", "1", "-q"], ws, signal.SIGTERM,
                     lambda: any(checkpoints.glob("*.h5")))
    assert code == 143
    assert not (ws / "matches.h5").exists()
    assert not list(ws.rglob(".tmp-*")), "SIGTERM cleans up its temporary files"
    done = match_checkpoint_pairs(ws)
    assert 0 < done < 45
    doctor = sfm("doctor", "-w", ws)
    assert any(line.startswith("note") and "checkpoints/match/" in line and "resumes" in line
               for line in doctor.stdout.splitlines()), doctor.stdout
    sfm("match", "-w", ws, "-q", code=0)
    counts = json.loads((ws / "reports" / "match.json").read_text())["counts"]
    assert counts["pairs_resumed"] == done and counts["pairs_computed"] == 45 - done
    assert not (ws / "checkpoints").exists(), "the checkpoints go once matches.h5 is written"
    assert h5_differences(ws / "matches.h5", sample_ws / "matches.h5") == []


def test_match_interrupted_after_n_pairs_resumes_exactly_those(tmp_path, sample_ws,
                                                              monkeypatch):
    """In this process: interrupted at the 13th computed pair with batches of 5, 10 pairs are
    kept; a damaged batch is ignored (its pairs matched again), the others are resumed."""
    ws = Workspace(copy_workspace(sample_ws, tmp_path / "ws"))
    ws.matches_path.unlink()
    opts = Options()
    opts.match.pairs, opts.match.overlap, opts.match.jobs = "sequential", 3, 1  # 24 pairs
    monkeypatch.setattr(match, "CHECKPOINT_PAIRS", 5)
    monkeypatch.setattr(match, "CHECKPOINT_SECONDS", 1e9)
    real_run, calls = match._PairWorker.run, []

    def run_then_terminate(self, task):
        calls.append(task)
        if len(calls) == 13:
            raise Terminated("signal SIGTERM")
        return real_run(self, task)

    monkeypatch.setattr(match._PairWorker, "run", run_then_terminate)
    with pytest.raises(Terminated):
        match.run(ws, opts)
    monkeypatch.setattr(match._PairWorker, "run", real_run)
    assert not ws.matches_path.exists() and not list(ws.root.rglob(".tmp-*"))
    batches = sorted(ws.match_checkpoint_dir.glob("*.h5"))
    assert len(batches) == 2 and match_checkpoint_pairs(ws.root) == 10
    data = batches[0].read_bytes()
    batches[0].write_bytes(data[: len(data) // 2])  # truncated: its 5 pairs are redone
    report = match.run(ws, opts)
    assert report["counts"]["pairs_resumed"] == 5
    assert report["counts"]["pairs_computed"] == 24 - 5
    ours, reference = read_matches(ws.matches_path), read_matches(sample_ws / "matches.h5")
    assert len(ours) == 24
    for names, pm in ours.items():
        assert same_pair(pm, reference[names]), names
