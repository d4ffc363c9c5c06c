"""The faults of batch jobs on one machine, each injected: a full disk, a read-only file
system, a workspace under a regular file, permissions, too many open files. Each is one
line naming the path, the operation and the cause, exit 1 and no traceback; nothing half
written is left under a final name, and the next run resumes from what was finished."""

import contextlib
import errno
import os
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import K_FILE, SAMPLE, copy_workspace, detect_images, same_pair, sfm
from typer.testing import CliRunner

from sfm_cli.cli import app
from sfm_cli.errors import describe_os_error
from sfm_cli.io import features as features_io
from sfm_cli.io.features import FeatureFile
from sfm_cli.io.matches import read_matches
from sfm_cli.options import Options
from sfm_cli.stages import detect
from sfm_cli.workspace import Workspace

IMAGES = SAMPLE / "images"
NUM_IMAGES = len(list(IMAGES.glob("*.jpg")))


def error_line(proc: subprocess.CompletedProcess) -> str:
    """The one error line of a failed command, after checking it is the only output."""
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: "), proc.stderr
    return lines[0]


def leftovers(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.startswith((".tmp-", ".old-"))]


def features_hash(path: Path) -> str:
    with FeatureFile(path) as ff:
        return ff.features_hash


# --- the message, error by error ----------------------------------------------------------------
@pytest.mark.parametrize("code, words", [
    (errno.ENOSPC, "no space left on the device (ENOSPC): free some space"),
    (errno.EROFS, "the file system is read-only (EROFS)"),
    (errno.EACCES, "permission denied (EACCES)"),
    (errno.EMFILE, "too many open files in this process (EMFILE): raise the limit"),
    (errno.EDQUOT, "the disk quota is exceeded (EDQUOT)"),
    (errno.EBUSY, f"{os.strerror(errno.EBUSY)} (EBUSY)"),  # the others: their strerror
])
def test_each_errno_in_words_naming_the_output_not_its_temporary(tmp_path, code, words):
    final = tmp_path / "ws" / "matches.h5"
    tmp = final.with_name(".tmp-matches.h5-123")
    err = OSError(code, os.strerror(code), str(tmp))
    err.sfm_output = (final, tmp)  # as atomic_path records it
    message = describe_os_error(err)
    assert message.startswith(f"cannot write {final}: ")
    assert words in message
    assert ".tmp-" not in message


def test_an_h5py_message_gives_the_path_and_the_cause():
    err = OSError(errno.EMFILE, "Unable to synchronously open file (unable to open file: name "
                                "= 'ws/features.h5', errno = 24, error message = 'Too many "
                                "open files', flags = 0, o_flags = 0)")
    assert describe_os_error(err).startswith("cannot access ws/features.h5: too many open "
                                             "files in this process (EMFILE)")


# --- through the command -----------------------------------------------------------------------
def test_a_workspace_under_a_regular_file(tmp_path):
    (tmp_path / "some_file").write_text("not a folder")
    proc = sfm("detect", IMAGES, "-w", tmp_path / "some_file" / "ws")
    assert proc.returncode == 1
    line = error_line(proc)
    assert f"cannot create the folder {tmp_path / 'some_file' / 'ws'}" in line
    assert f"{tmp_path / 'some_file'} is a file, not a folder (ENOTDIR)" in line


def test_too_many_open_files_is_a_message_not_a_corrupted_file(sample_ws, tmp_path,
                                                                monkeypatch):
    """h5py's EMFILE (patched in, in this process) names features.h5 and the limit; before,
    the open failure was taken for a corrupted file."""
    ws = copy_workspace(sample_ws, tmp_path / "ws")
    real = h5py.File

    def file_or_emfile(path, *args, **kwargs):
        if Path(path).name == "features.h5":
            raise OSError(errno.EMFILE, f"Unable to synchronously open file (unable to open "
                                        f"file: name = '{path}', errno = 24, error message = "
                                        f"'Too many open files', flags = 0, o_flags = 0)")
        return real(path, *args, **kwargs)

    monkeypatch.setattr(features_io.h5py, "File", file_or_emfile)
    result = CliRunner().invoke(app, ["match", "-w", str(ws), "-q"], terminal_width=400)
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    assert (f"cannot open {ws / 'features.h5'}: too many open files in this process (EMFILE)"
            in result.output)
    assert "corrupted" not in result.output
    assert not leftovers(ws)


def test_too_many_open_files_does_not_skip_images(tmp_path, monkeypatch):
    """An image that cannot be read for want of file handles is not 'unreadable': the stage
    fails (and resumes later) instead of reconstructing without it."""
    real = np.fromfile
    calls = []

    def fromfile_or_emfile(path, *args, **kwargs):
        calls.append(path)
        if len(calls) == 3:
            raise OSError(errno.EMFILE, os.strerror(errno.EMFILE), str(path))
        return real(path, *args, **kwargs)

    opts = Options()
    opts.detect.jobs = 1
    ws = Workspace(tmp_path / "ws")
    monkeypatch.setattr(detect.np, "fromfile", fromfile_or_emfile)
    with pytest.raises(OSError) as caught:
        detect_images(ws, IMAGES, opts)
    monkeypatch.undo()
    assert caught.value.errno == errno.EMFILE
    assert not ws.features_path.exists() and not leftovers(ws.root)
    report = detect_images(ws, IMAGES, opts)
    assert report["counts"]["resumed"] == 2 and report["counts"]["skipped"] == 0


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS, errno.EIO])
def test_a_failed_rename_of_features_h5_leaves_nothing_and_resumes(tmp_path, sample_ws,
                                                                    monkeypatch, code):
    """os.replace of the finished features.h5 fails (patched): no features.h5, no temporary,
    the message names features.h5; the checkpoints make the next run detect nothing."""
    ws = Workspace(tmp_path / "ws")
    real = os.replace

    def replace(src, dst):
        if Path(dst) == ws.features_path:
            raise OSError(code, os.strerror(code), str(src), str(dst))
        return real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError) as caught:
        detect_images(ws, IMAGES, Options())
    monkeypatch.undo()
    message = describe_os_error(caught.value)
    assert message.startswith(f"cannot write {ws.features_path}: ")
    assert f"({errno.errorcode[code]})" in message
    assert not ws.features_path.exists() and not leftovers(ws.root)
    assert len(list(ws.detect_checkpoint_dir.glob("*.npz"))) == NUM_IMAGES
    report = detect_images(ws, IMAGES, Options())
    assert report["counts"]["resumed"] == NUM_IMAGES and report["counts"]["new"] == 0
    assert features_hash(ws.features_path) == features_hash(sample_ws / "features.h5")


def tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*")
            if p.is_file()}


def test_a_failed_replace_of_a_model_folder_keeps_the_old_one(sample_ws, tmp_path, monkeypatch):
    """The second rename of a folder's replacement (sparse/, all the final models at once)
    fails: the previous models are moved back whole, not left as .old-."""
    ws = copy_workspace(sample_ws, tmp_path / "ws")
    model = ws / "sparse"
    before = tree(model)
    real = os.replace

    def replace(src, dst):
        if Path(src).name.startswith(".tmp-") and Path(dst) == model:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(src), str(dst))
        return real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    result = CliRunner().invoke(app, ["bundle-adjust", "-w", str(ws), "-q"],
                                terminal_width=400)
    monkeypatch.undo()
    assert result.exit_code == 1, result.output
    assert f"cannot write {model}: the file system is read-only (EROFS)" in result.output
    assert tree(model) == before
    assert not leftovers(ws)


# --- real file systems -------------------------------------------------------------------------
@contextlib.contextmanager
def tmpfs(path: Path, size: str):
    """A tmpfs of ``size`` at ``path`` (root only); skips the test where it cannot mount."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    path.mkdir(parents=True, exist_ok=True)
    try:
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                              capture_output=True, text=True)
    except FileNotFoundError:
        pytest.skip("no mount command")
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {proc.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_a_full_disk_during_detect_then_the_run_resumes(tmp_path, sample_ws):
    """A 3 MB tmpfs holds the checkpoints of a few images: one line, nothing half written;
    with space again, detect resumes them and features.h5 is an uninterrupted run's."""
    with tmpfs(tmp_path / "disk", "3m") as disk:
        ws = disk / "ws"
        proc = sfm("detect", IMAGES, "-w", ws, "--intrinsics", K_FILE, "-q")
        assert proc.returncode == 1, proc.stderr
        line = error_line(proc)
        assert f"cannot write {ws}" in line
        assert "no space left on the device (ENOSPC): free some space" in line
        assert not (ws / "features.h5").exists() and not leftovers(ws)
        done = len(list((ws / "checkpoints" / "detect").glob("*.npz")))
        assert 0 < done < NUM_IMAGES
        subprocess.run(["mount", "-o", "remount,size=64m", str(disk)], check=True)
        sfm("detect", IMAGES, "-w", ws, "--intrinsics", K_FILE, "-q", code=0)
        report = Workspace(ws).read_report("detect")
        assert report["counts"]["resumed"] == done
        assert features_hash(ws / "features.h5") == features_hash(sample_ws / "features.h5")


def test_a_read_only_workspace(tmp_path, sample_ws):
    """As root a read-only tmpfs (chmod does not stop root), else a folder without write
    permission: one line naming config.yaml, the first file a command writes."""
    with contextlib.ExitStack() as stack:
        if os.geteuid() == 0:
            disk = stack.enter_context(tmpfs(tmp_path / "disk", "32m"))
            ws = copy_workspace(sample_ws, disk / "ws")
            subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
            cause = "the file system is read-only (EROFS)"
        else:
            ws = copy_workspace(sample_ws, tmp_path / "ws")
            ws.chmod(0o555)
            stack.callback(ws.chmod, 0o755)
            cause = "permission denied (EACCES)"
        proc = sfm("match", "-w", ws, "-q")
        assert proc.returncode == 1
        assert error_line(proc).startswith(f"error: cannot write {ws / 'config.yaml'}: {cause}")
        assert not leftovers(ws)
        sfm("info", "-w", ws, code=0)  # reading is fine


def test_the_rest_resume_after_a_failed_match(sample_ws, tmp_path, monkeypatch):
    """matches.h5's own write fails after half the pairs (patched, in this process): the
    pairs already checkpointed are not matched again."""
    from sfm_cli.stages import match

    ws = copy_workspace(sample_ws, tmp_path / "ws")
    (ws / "matches.h5").unlink()
    monkeypatch.setattr(match, "CHECKPOINT_PAIRS", 5)
    monkeypatch.setattr(match, "CHECKPOINT_SECONDS", 1e9)
    real = match.write_matches

    def write_then_fail(path, pairs, *args, **kwargs):
        if not Path(path).name.startswith(".tmp-matches.h5"):
            return real(path, pairs, *args, **kwargs)  # a checkpoint
        for k, _ in enumerate(pairs):
            if k == 13:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return None

    monkeypatch.setattr(match, "write_matches", write_then_fail)
    opts = Options()
    opts.match.pairs, opts.match.overlap = "sequential", 3  # 24 pairs: a faster test
    with pytest.raises(OSError) as caught:
        match.run(Workspace(ws), opts)
    monkeypatch.setattr(match, "write_matches", real)
    assert describe_os_error(caught.value).startswith(f"cannot write {ws / 'matches.h5'}: no "
                                                      "space left on the device")
    assert not (ws / "matches.h5").exists() and not leftovers(ws)
    report = match.run(Workspace(ws), opts)
    assert report["counts"]["pairs_resumed"] == 10
    assert report["counts"]["pairs_computed"] == report["counts"]["pairs"] - 10 == 14
    assert not (ws / "checkpoints").exists()
    # Every pair as the uninterrupted exhaustive run of sample_ws has it (same keys).
    ours, reference = read_matches(ws / "matches.h5"), read_matches(sample_ws / "matches.h5")
    for names, pm in ours.items():
        assert same_pair(pm, reference[names]), names
