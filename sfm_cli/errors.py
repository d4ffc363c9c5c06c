"""The errors a user can act on. Every layer raises them; the CLI prints them without a
traceback and exits non-zero. Messages name the file, the problem and the command that fixes
it (``run `sfm match` first``).

An ``OSError`` (a full disk, a read-only file system, a path under a regular file, ...) is
not turned into an SfmError where it happens: it travels up as it is and the CLI prints it as
one line with :func:`describe_os_error`. A stage's outputs go through
``io.files.atomic_path``, which records on the error which output was being written, so the
line names ``ws/features.h5`` rather than its temporary name.

    try:
        run_the_command()
    except (SfmError, OSError) as err:
        print("error:", user_message(err))     # one line: path, operation, cause
        exit_code = EXIT_ERROR
    except Terminated:                          # SIGTERM, see sigterm_raises()
        exit_code = EXIT_TERMINATED
"""

from __future__ import annotations

import contextlib
import errno
import re
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType

# The exit codes of every command (and of a batch job): an error the user can act on, Ctrl-C
# (128 + SIGINT) and SIGTERM (128 + SIGTERM), as a shell reports a process killed by them.
EXIT_ERROR = 1
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143


class SfmError(Exception):
    """An error the user can act on; the CLI prints it without a traceback and exits non-zero."""


class MissingInputError(SfmError):
    """A stage's input is absent: the message names the file and the stage that makes it."""

    def __init__(self, path: Path, producer: str):
        super().__init__(f"{path} does not exist: run `sfm {producer}` first")
        self.path = path
        self.producer = producer


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived (what a batch scheduler sends at a job's time limit). A subclass of
    KeyboardInterrupt so that every clean-up written for Ctrl-C (temporary files removed,
    workers cancelled, checkpoints kept) runs for it too; the CLI exits 143 instead of 130."""


# --- signals ---------------------------------------------------------------------------------
@contextlib.contextmanager
def sigterm_raises() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` in the main thread (once: a second
    SIGTERM during the clean-up is ignored, so that the clean-up finishes); the previous
    handler is restored after. Outside the main thread, where Python cannot set signal
    handlers, the block runs unchanged."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received = False

    def handler(signum: int, frame: object) -> None:
        nonlocal received
        if received:
            return
        received = True
        raise Terminated(f"signal {signal.Signals(signum).name}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


# --- OS errors -------------------------------------------------------------------------------
# errno -> (the cause in words, what to do). The others are described by their strerror.
_FREE_SPACE = "free some space and run the command again: it resumes from what was finished"
_PERMISSIONS = "check the owner and permissions of the folder"
_CAUSES: dict[int, tuple[str, str]] = {
    errno.ENOSPC: ("no space left on the device", _FREE_SPACE),
    errno.EDQUOT: ("the disk quota is exceeded", _FREE_SPACE),
    errno.EROFS: ("the file system is read-only", "give a workspace on a writable disk (-w)"),
    errno.ENOTDIR: ("a part of the path is a file, not a folder",
                    "give a workspace path whose parents are folders (-w)"),
    errno.EACCES: ("permission denied", _PERMISSIONS),
    errno.EPERM: ("operation not permitted", _PERMISSIONS),
    errno.EMFILE: ("too many open files in this process",
                   "raise the limit (`ulimit -n`) or use fewer --jobs"),
    errno.ENFILE: ("too many open files on this machine",
                   "close other programs or raise the system's limit, then run again"),
    errno.ENOENT: ("no such file or folder", ""),
    errno.EISDIR: ("it is a folder, not a file", ""),
    errno.EIO: ("an input/output error (a failing disk or a lost network file system)",
                "check the disk, then run the command again"),
    errno.ENOMEM: ("out of memory", "use fewer --jobs or a smaller --max-image-size"),
    errno.ENAMETOOLONG: ("the file name is too long", "use a shorter workspace path"),
}

# The innermost library function of the traceback (pathlib, shutil, h5py, numpy) -> what was
# being done; for os functions, which leave no frame, the errno and atomic_path tell.
_OPERATIONS = {
    "mkdir": "create the folder", "makedirs": "create the folder",
    "replace": "rename", "rename": "rename",
    "unlink": "remove", "rmtree": "remove", "rmdir": "remove",
    "write_text": "write", "write_bytes": "write", "savez": "write", "_savez": "write",
    "create_dataset": "write", "create_group": "write", "__setitem__": "write",
    "resize": "write", "flush": "write",
    "read_text": "read", "read_bytes": "read", "load": "read", "__getitem__": "read",
    "make_fid": "open", "open": "open", "touch": "create",
    "iterdir": "list", "scandir": "list", "walk": "list", "glob": "list", "rglob": "list",
    "stat": "look up", "copy": "copy", "copy2": "copy", "copyfile": "copy", "copytree": "copy",
}
_OWN_VERBS = {"open": "open", "read": "read", "load": "read", "write": "write",
              "save": "write", "remove": "remove", "list": "list"}
_WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS)
_PACKAGE_DIR = str(Path(__file__).resolve().parent)
_H5_NAME = re.compile(r"\b(?:file)?name = '([^']*)'")
_H5_MESSAGE = re.compile(r"error message = '([^']*)'")


def note_output(err: OSError, final: Path, tmp: Path) -> None:
    """Record on ``err`` that it happened while ``final`` was written through its temporary
    ``tmp`` (the innermost atomic write wins): :func:`describe_os_error` then names ``final``."""
    if getattr(err, "sfm_output", None) is None:
        err.sfm_output = (Path(final), Path(tmp))  # type: ignore[attr-defined]


def _operation(err: OSError) -> str | None:
    """The operation named by the innermost frame of the traceback that tells one: a library
    function of _OPERATIONS, or one of this package named after its verb (``open_h5``,
    ``read_model``, ``write_json``)."""
    tb: TracebackType | None = err.__traceback__
    found = None
    while tb is not None:
        code = tb.tb_frame.f_code
        if code.co_filename.startswith(_PACKAGE_DIR):
            verb = code.co_name.lstrip("_").split("_", 1)[0]
            found = _OWN_VERBS.get(verb, found) if "_" in code.co_name.lstrip("_") else found
        elif code.co_name in _OPERATIONS:
            found = _OPERATIONS[code.co_name]
        tb = tb.tb_next
    return found


def _path(err: OSError) -> tuple[str | None, bool]:
    """The path to name, and whether it is (inside) the temporary of an output being written
    (then the output's own name)."""
    name = err.filename
    if name is None:  # h5py names its file in the message only
        match = _H5_NAME.search(str(err.strerror or err))
        name = match.group(1) if match else None
    output = getattr(err, "sfm_output", None)
    if output is None:
        return (None if name is None else str(name)), False
    final, tmp = output
    if name is None:
        return str(final), True
    path = Path(str(name))
    if path == tmp:
        return str(final), True
    if tmp in path.parents:  # a file inside a folder being written (a model)
        return str(final / path.relative_to(tmp)), True
    return str(path), False


def _offending_file(path: str) -> Path | None:
    """For ENOTDIR: the first part of ``path`` that exists and is not a folder."""
    for part in reversed(Path(path).parents):
        if part.exists() and not part.is_dir():
            return part
    return None


def describe_os_error(err: OSError) -> str:
    """One line naming the path, the operation and the cause of ``err``, and what to do:

    ``cannot write ws/features.h5: no space left on the device (ENOSPC): free some space ...``
    """
    path, writing = _path(err)
    code = err.errno
    operation = _operation(err)
    if operation is None or (writing and operation != "create the folder"):
        # an output's temporary opened, written or renamed: to the user, the output written
        operation = ("write" if writing or code in _WRITE_ERRNOS else
                     "rename" if err.filename2 else "access")
    cause, advice = _CAUSES.get(code, ("", "")) if code is not None else ("", "")
    if not cause:
        strerror = str(err.strerror or err)
        match = _H5_MESSAGE.search(strerror)  # h5py's long messages hold the C library's
        cause = match.group(1) if match else strerror.splitlines()[0]
    if code == errno.ENOTDIR and path:
        offending = _offending_file(path)
        if offending is not None:
            cause = f"{offending} is a file, not a folder"
    name = errno.errorcode.get(code, "") if code is not None else ""
    target = f" {path}" if path else ""
    if err.filename2 and not writing:
        target += f" to {err.filename2}"
    line = f"cannot {operation}{target}: {cause}" + (f" ({name})" if name else "")
    return line + (f": {advice}" if advice else "")


def user_message(err: BaseException) -> str | None:
    """The one line to show for an error the user can act on (SfmError, OSError); None for
    others (a bug, whose traceback is wanted)."""
    if isinstance(err, SfmError):
        return str(err)
    if isinstance(err, OSError):
        return describe_os_error(err)
    return None


# Errors of the machine, not of one input file: never a reason to skip an image as unreadable.
RESOURCE_ERRNOS = frozenset((errno.EMFILE, errno.ENFILE, errno.ENOMEM, errno.ENOSPC,
                             errno.EDQUOT))


def raise_if_resource_error(err: OSError) -> None:
    """Re-raise ``err`` when it is a shortage of the machine (open files, memory, space):
    code that skips an unreadable file must not skip every file when the machine is short."""
    if err.errno in RESOURCE_ERRNOS:
        raise err
