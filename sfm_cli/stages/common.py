"""What every stage shares: the context it runs in, the timer of its parts, the worker pool
and the progress handle.

    def run(ws: Workspace, opts: Options, ctx: StageContext = DEFAULT_CONTEXT) -> dict:
        timer = Timer()
        with timer("load"):
            ...
        return {"timings": timer.seconds, "counts": {...}, ...}
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import resource
import shutil
import signal
import time
from collections.abc import Iterator
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the stages that load a graph import it; detect and match need not
    from ..scene.correspondence_graph import GraphCache


@dataclass(frozen=True)
class StageContext:
    """What a stage is run with besides the workspace and the options. ``None`` paths mean the
    workspace's own (``ws.bootstrap_dir`` and so on)."""

    images: Path | None = None   # the image folder (detect)
    input: Path | None = None    # the model (folder) to read instead of the previous stage's
    output: Path | None = None   # where to write instead of the workspace's path
    text: bool = False           # write COLMAP's text format instead of binary
    progress: Any = None         # a rich Progress to add tasks to, or None
    graphs: GraphCache | None = None  # one graph for the stages of a run; None: each reads
    executor: Any = None         # a stages.executor.DaskExecutor for detect's images and
                                 # match's pairs; None: the stage's own threads or processes


DEFAULT_CONTEXT = StageContext()  # the workspace's own paths, binary models, no progress


class Timer:
    """Wall times of the named parts of a stage; parts nest:

        with timer("detect"):
            with timer("write"):
                writer.add(image)

    ``seconds`` has each part's own time, the parts nested in it left out, so the parts are
    disjoint and add up to the time spent in the timer (a report's ``timings``); ``nested``
    has the whole time of each nested part by its path (``"detect/write"``).
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.nested: dict[str, float] = {}
        self._open: list[tuple[str, str, float]] = []  # (part, path, start), innermost last
        self._mark = 0.0  # when the innermost open part last started counting its own time

    def _count_own(self, now: float) -> None:
        if self._open:
            part = self._open[-1][0]
            self.seconds[part] = self.seconds.get(part, 0.0) + now - self._mark
        self._mark = now

    @contextlib.contextmanager
    def __call__(self, part: str) -> Iterator[None]:
        start = time.perf_counter()
        self._count_own(start)
        path = f"{self._open[-1][1]}/{part}" if self._open else part
        self._open.append((part, path, start))
        try:
            yield
        finally:
            end = time.perf_counter()
            self._count_own(end)
            self._open.pop()
            if self._open:
                self.nested[path] = self.nested.get(path, 0.0) + end - start


def cpu_seconds() -> float:
    """CPU seconds (user + system) of this process, its threads and its child processes that
    have ended: a stage's worker processes count once its pool is joined."""
    own, children = (resource.getrusage(who) for who in (resource.RUSAGE_SELF,
                                                         resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


# --- workers --------------------------------------------------------------------------------
def keep_heap() -> None:
    """Have glibc serve every block from its heap and keep freed blocks there.

    By default glibc maps each large block (from 128 kB, rising to 32 MB) on its own and
    unmaps it at free, so the next block of that size faults in fresh pages that the kernel
    must zero. That is about as much system time as the work itself for SIFT's pyramid
    buffers of a large image, and a fifth of register's CPU time at 400 views, where each
    iteration of a global adjustment allocates arrays over 32 MB. With mmap disabled and
    trimming above 2 GB the pages are reused; the process stays near its peak memory until it
    exits, and results do not change. The CLI calls it at start, each detection worker process
    again. No-op outside glibc.
    """
    global _HEAP_KEPT
    if _HEAP_KEPT:
        return
    _HEAP_KEPT = True
    libc = _glibc()
    if libc is not None:
        libc.mallopt(-4, 0)  # M_MMAP_MAX: serve large blocks from the heap
        libc.mallopt(-1, 2**31 - 1)  # M_TRIM_THRESHOLD: give the heap's top back above 2 GB


_HEAP_KEPT = False


def release_heap() -> None:
    """Give the heap's free pages back to the system (glibc ``malloc_trim``).

    :func:`keep_heap` keeps up to 2 GB of freed blocks for reuse within a stage; between the
    stages of `sfm run` they are of no use to the next stage, whose peak they would add to.
    No-op outside glibc.
    """
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)


def _glibc():
    """glibc through ctypes, or None where the C library is another (no mallopt or
    malloc_trim to call)."""
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None


def resolve_jobs(jobs: int, tasks: int) -> int:
    """The workers to start for ``tasks`` tasks: ``jobs``, 0 meaning one per core, at most one
    per task and at least one."""
    jobs = jobs if jobs > 0 else (os.cpu_count() or 1)
    return max(1, min(jobs, tasks))


def worker_pool(jobs: int, threads: bool) -> Executor:
    """``jobs`` worker threads, or ``jobs`` worker processes started with "spawn" (no fork of
    a process that may hold OpenCV/BLAS threads; a script calling a stage with processes needs
    the usual ``if __name__ == "__main__":`` guard)."""
    if threads:
        return ThreadPoolExecutor(max_workers=jobs)
    return ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_leave_interrupts_to_the_parent)


def _leave_interrupts_to_the_parent() -> None:
    """In a worker process: ignore SIGINT and SIGTERM, which a terminal's Ctrl-C and a batch
    scheduler send to every process of the job. The parent handles them (cancels the queued
    tasks, waits for the running ones, removes its temporary files); a worker killed by them
    instead would break the pool under it. A worker whose parent is gone exits by itself (its
    task queue closes)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


# --- checkpoints ------------------------------------------------------------------------------
def remove_checkpoints(folder: Path) -> None:
    """Remove a stage's checkpoint folder once its output is in place, and the checkpoints
    folder above it when nothing else is in it."""
    shutil.rmtree(folder, ignore_errors=True)
    with contextlib.suppress(OSError):  # not empty (another stage's) or already gone
        folder.parent.rmdir()


# --- progress -------------------------------------------------------------------------------
class _NoProgress:
    def advance(self, n: int = 1, description: str | None = None) -> None:
        pass


class _RichTask:
    def __init__(self, progress: Any, task: Any):
        self.progress, self.task = progress, task

    def advance(self, n: int = 1, description: str | None = None) -> None:
        if description is not None:
            self.progress.update(self.task, description=description)
        self.progress.advance(self.task, n)


def progress_task(progress: Any, description: str, total: int | None) -> Any:
    """An object with ``.advance(n=1, description=None)`` (a new description if given).

    ``progress`` is None, a ``rich.progress.Progress`` (a task is added to it), or a callable
    ``progress(description, total)`` returning such an object.
    """
    if progress is None:
        return _NoProgress()
    if hasattr(progress, "add_task"):
        return _RichTask(progress, progress.add_task(description, total=total))
    handle = progress(description, total)
    return handle if handle is not None else _NoProgress()
