"""One writer per workspace: an exclusive lock on ``WS/.sfm.lock`` held while a command writes.

    with workspace_lock(ws.root, wait=False):    # WorkspaceBusy (an SfmError) if in use
        pipeline.run(ws, opts, ctx)

The lock is ``flock`` on the file, which the kernel releases when the process ends however it
ends (Ctrl-C, SIGTERM, SIGKILL, a crash), so a lock is never left held by a dead process. The
file's body says who holds it, as JSON (pid, command, start time, host, the process's start
in clock ticks since boot and the boot id, which tell a reused PID from the holder); the body
is emptied on release. A body found non-empty by the next holder is that of a process that
ended without releasing (killed): it is taken over with a warning.

Where the file system has no flock (some network and FUSE file systems answer ENOLCK or
EOPNOTSUPP), the body alone is the lock: a body naming a live process on this host (same PID
and process start time) means busy; one naming a dead process, or a PID now used by another
program, is stale and taken over with a warning. That fallback is not atomic between two
processes starting in the same instant.

The lock is not re-entrant: a process takes it once, around everything it writes (``sfm run``
takes it once for all its stages); a process it starts must not take it again.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import shlex
import socket
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from .errors import SfmError

log = logging.getLogger("sfm_cli")

LOCK_NAME = ".sfm.lock"
POLL_SECONDS = 0.5  # --wait: how often the lock is tried again
# errnos of a file system without flock: the body alone is the lock there
_NO_FLOCK = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL)


@dataclass(frozen=True)
class Holder:
    """Who holds (or last held) a workspace's lock: the lock file's body."""

    pid: int
    command: str
    started: str  # local time, ISO 8601
    host: str
    start_ticks: int | None = None  # the process's start, clock ticks since boot (Linux)
    boot_id: str | None = None

    def describe(self) -> str:
        where = "" if self.host == socket.gethostname() else f" on {self.host}"
        return f"process {self.pid}{where} (`{self.command}`, started {self.started})"

    def alive(self) -> bool | None:
        """Whether that process still runs: False when the PID is gone, or is now another
        process (another start time, or another boot); None when it cannot be told (another
        host)."""
        if self.host != socket.gethostname():
            return None
        if self.boot_id and _boot_id() not in (None, self.boot_id):
            return False  # the machine rebooted since
        try:
            os.kill(self.pid, 0)  # signal 0 only asks whether the PID exists
        except ProcessLookupError:
            return False
        except PermissionError:
            pass  # it exists, as another user
        except (OSError, OverflowError):
            return False
        ticks = _start_ticks(self.pid)
        if self.start_ticks is not None and ticks is not None and ticks != self.start_ticks:
            return False  # the PID was reused by a process started later
        return True


class WorkspaceBusy(SfmError):
    """The workspace is locked by another live process (``holder``, None if its body is not
    written yet)."""

    def __init__(self, root: Path, holder: Holder | None):
        who = holder.describe() if holder else "another process"
        super().__init__(f"{root} is in use by {who}: wait for it to finish, or add --wait "
                         "to wait for it")
        self.root, self.holder = root, holder


# --- /proc -------------------------------------------------------------------------------------
def _start_ticks(pid: int) -> int | None:
    """The start of process ``pid`` in clock ticks since boot (``/proc/PID/stat`` field 22),
    None where there is no /proc."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return int(stat.rsplit(")", 1)[1].split()[19])  # after the command, which may hold ')'
    except (OSError, ValueError, IndexError):
        return None


def _boot_id() -> str | None:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None


def this_process(command: str | None = None) -> Holder:
    """The body that this process writes when it takes a lock."""
    if command is None:
        command = shlex.join(["sfm", *sys.argv[1:]])
    return Holder(pid=os.getpid(), command=command, started=time.strftime("%Y-%m-%dT%H:%M:%S"),
                  host=socket.gethostname(), start_ticks=_start_ticks(os.getpid()),
                  boot_id=_boot_id())


# --- the lock file -------------------------------------------------------------------------------
def lock_path(root: Path) -> Path:
    return Path(root) / LOCK_NAME


def _read_body(fd: int) -> Holder | None:
    """The holder written in the lock file, None when it is empty or not a body."""
    try:
        data = os.pread(fd, 1 << 16, 0)
        body = json.loads(data.decode())
        return Holder(**{k: body.get(k) for k in Holder.__dataclass_fields__})
    except (OSError, ValueError, TypeError, AttributeError):
        return None


def read_holder(root: Path) -> Holder | None:
    """Who holds the lock of the workspace ``root`` now, if anyone (for `sfm doctor`): the
    body's process when the lock is held (or, without flock, when it is alive)."""
    path = lock_path(root)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        holder = _read_body(fd)
        if holder is None:
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return holder  # held: the body is the holder's
        except OSError as err:
            if err.errno in _NO_FLOCK:
                return holder if holder.alive() is not False else None
            raise
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None  # not held: the body is that of a process that ended without releasing
    finally:
        os.close(fd)


def _open(path: Path) -> int | None:
    """The lock file open for writing its body, else (another user's file) for reading only:
    flock needs no write access. None where it cannot be created (a read-only file system, a
    folder of another user), where this process cannot write the workspace either."""
    try:
        return os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        if err.errno not in (errno.EROFS, errno.EACCES, errno.EPERM):
            raise
    try:
        return os.open(path, os.O_RDONLY)
    except OSError as err:
        if err.errno not in (errno.ENOENT, errno.EACCES, errno.EPERM):
            raise
        return None


def _write_body(fd: int, holder: Holder | None) -> None:
    """Replace the body (None: empty it); a no-op on a lock file opened read-only."""
    with contextlib.suppress(OSError):  # EBADF (read-only), or a disk that went away
        os.ftruncate(fd, 0)
        if holder is not None:
            os.pwrite(fd, (json.dumps(asdict(holder)) + "\n").encode(), 0)


def _try_lock(fd: int, root: Path, me: Holder) -> bool:
    """Take the lock if it is free: True when taken, False when another process holds it."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as err:
        if err.errno not in _NO_FLOCK:
            raise
        return _try_body_lock(fd, root, me)
    previous = _read_body(fd)
    if previous is not None:  # its holder ended without emptying it (killed, or a copy)
        alive = previous.alive()
        state = ("ended without releasing it" if alive is False else
                 "runs but does not hold it (a copy of a workspace in use?)" if alive else
                 "did not release it (another host: not checked)")
        log.warning("%s: taking over the lock of %s, which %s", root, previous.describe(),
                    state)
    _write_body(fd, me)
    return True


def _try_body_lock(fd: int, root: Path, me: Holder) -> bool:
    """The lock without flock: the body names its holder while that process lives."""
    previous = _read_body(fd)
    if previous is not None and previous.pid != me.pid and previous.alive() is not False:
        return False
    if previous is not None and previous.pid != me.pid:
        log.warning("%s: taking over the stale lock of %s, which is no longer running (its "
                    "PID is free or another program's)", root, previous.describe())
    _write_body(fd, me)
    return True


@contextlib.contextmanager
def workspace_lock(root: Path, wait: bool = False, timeout: float | None = None,
                   command: str | None = None, create: bool = True) -> Iterator[Holder]:
    """Hold the lock of the workspace ``root`` (created if absent, with ``create``; else an
    SfmError) for the block.

    A workspace in use raises :class:`WorkspaceBusy` naming the holder's PID, command and
    start, or with ``wait`` polls until it is free (at most ``timeout`` seconds, if given,
    then WorkspaceBusy). ``command`` is what the body records (default: this command line).
    Yields this process's :class:`Holder`.
    """
    root = Path(root)
    if create:
        root.mkdir(parents=True, exist_ok=True)
    elif not root.is_dir():
        raise SfmError(f"{root}: the workspace does not exist (or is not a folder)")
    me = this_process(command)
    fd = _open(lock_path(root))
    if fd is None:  # a workspace this process cannot write: nothing to protect from it
        log.debug("%s is not writable here: not locked", root)
        yield me
        return
    try:
        deadline = None if timeout is None else time.monotonic() + timeout
        announced = False
        attempts = 0
        while not _try_lock(fd, root, me):
            attempts += 1
            holder = _read_body(fd)
            if holder is None and attempts < 20:
                time.sleep(0.05)  # the holder is writing its body, or just released
                continue
            if not wait or (deadline is not None and time.monotonic() >= deadline):
                raise WorkspaceBusy(root, holder)
            if not announced:
                log.warning("%s is in use by %s: waiting for it to finish", root,
                            holder.describe() if holder else "another process")
                announced = True
            time.sleep(POLL_SECONDS)
        try:
            yield me
        finally:
            _write_body(fd, None)
    finally:
        os.close(fd)  # releases the flock


def holder_as_dict(holder: Holder | None) -> dict[str, Any] | None:
    return None if holder is None else asdict(holder)
