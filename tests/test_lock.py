"""The workspace lock: a second writer exits 1 naming the holder (or waits with --wait),
readers need no lock, and a lock left by a killed process, or naming a PID now used by
another process, is taken over with a warning."""

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, SAMPLE, copy_workspace, sfm, sfm_command

from sfm_cli import lock
from sfm_cli.lock import Holder, WorkspaceBusy, workspace_lock
from sfm_cli.workspace import Workspace

HOLD = """
import sys
from sfm_cli.lock import workspace_lock
with workspace_lock(sys.argv[1], command="sfm run photos -w ws"):
    print("locked", flush=True)
    sys.stdin.readline()
"""


@pytest.fixture
def ws(sample_ws, tmp_path) -> Path:
    return copy_workspace(sample_ws, tmp_path / "ws")


@pytest.fixture
def holder(ws):
    """Another process holding the lock of ``ws`` until its stdin is closed."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(ws)], cwd=ROOT,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    yield proc
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def test_a_second_writer_exits_1_naming_the_holder(ws, holder):
    proc = sfm("match", "-w", ws, "-q")
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    line = proc.stderr.strip()
    assert line.startswith(f"error: {ws} is in use by process {holder.pid} "), line
    assert "(`sfm run photos -w ws`, started 20" in line and "--wait" in line
    run = sfm("run", SAMPLE / "images", "-w", ws, "-q")  # every writing command: run too
    assert run.returncode == 1 and f"in use by process {holder.pid}" in run.stderr
    # Readers take no lock; doctor says who is writing.
    sfm("info", "-w", ws, code=0)
    doctor = sfm("doctor", "-w", ws, code=0)
    assert f"locked by process {holder.pid}" in doctor.stdout


def test_wait_runs_once_the_holder_has_finished(ws, holder):
    report = ws / "reports" / "bundle_adjust.json"
    before = report.stat().st_mtime_ns
    waiter = subprocess.Popen(sfm_command("bundle-adjust", "-w", ws, "--wait"), cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(2.0)  # long enough to start and find the lock taken
    assert waiter.poll() is None, waiter.stderr.read()
    assert report.stat().st_mtime_ns == before, "it ran while the workspace was locked"
    holder.stdin.close()  # the holder ends
    holder.wait(timeout=30)
    _, stderr = waiter.communicate(timeout=300)
    assert waiter.returncode == 0, stderr
    stderr = " ".join(stderr.split())  # the log's lines are wrapped
    assert f"in use by process {holder.pid}" in stderr and "waiting" in stderr
    assert report.stat().st_mtime_ns != before


def test_the_lock_of_a_killed_process_is_taken_over_with_a_warning(ws, holder):
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    body = json.loads(Workspace(ws).lock_path.read_text())
    assert body["pid"] == holder.pid  # left behind: the process could not empty it
    proc = sfm("doctor", "-w", ws, "--clean", code=0)  # a command that writes: takes it
    stderr = " ".join(proc.stderr.split())  # the log's lines are wrapped
    assert f"taking over the lock of process {holder.pid}" in stderr
    assert "ended without releasing it" in stderr
    assert Workspace(ws).lock_path.read_text() == ""  # released by the new holder


def test_no_flock_a_live_holder_is_busy_a_dead_or_reused_pid_is_stale(tmp_path, monkeypatch,
                                                                       caplog):
    """Where the file system has no flock, the body is the lock: a live holder (same PID and
    process start) is busy; a dead PID, or a live PID that started at another time (reused by
    another program), is taken over."""
    def no_flock(fd, operation):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(lock.fcntl, "flock", no_flock)
    monkeypatch.setattr(lock.log, "propagate", True)  # to caplog, also after a CLI test
    root = tmp_path / "ws"
    root.mkdir()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        alive = lock.this_process("sfm run")
        alive = Holder(**{**alive.__dict__, "pid": sleeper.pid,
                          "start_ticks": lock._start_ticks(sleeper.pid)})
        reused = Holder(**{**alive.__dict__, "start_ticks": (alive.start_ticks or 0) + 1})
        path = lock.lock_path(root)
        path.write_text(json.dumps(alive.__dict__))
        with pytest.raises(WorkspaceBusy, match=f"in use by process {sleeper.pid} "):
            with workspace_lock(root):
                pass
        for stale in (reused, Holder(**{**alive.__dict__, "pid": dead_pid()})):
            path.write_text(json.dumps(stale.__dict__))
            caplog.clear()
            with workspace_lock(root) as me:
                assert json.loads(path.read_text())["pid"] == me.pid == os.getpid()
            assert f"taking over the stale lock of process {stale.pid}" in caplog.text
            assert path.read_text() == ""
    finally:
        sleeper.kill()
        sleeper.wait()


def dead_pid() -> int:
    """The PID of a process that has ended."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_wait_with_a_timeout_gives_up(ws, holder):
    start = time.monotonic()
    with pytest.raises(WorkspaceBusy) as caught:
        with workspace_lock(ws, wait=True, timeout=1.0):
            pass
    assert 1.0 <= time.monotonic() - start < 10
    assert caught.value.holder is not None and caught.value.holder.pid == holder.pid
