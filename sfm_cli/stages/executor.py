"""Where independent pieces of work run: threads of this process, or the workers of a Dask
cluster. `sfm batch` runs its jobs through one, `sfm detect` and `sfm match` their images and
pairs (their own pools stay the default; an executor is given only for ``--executor dask``).

    with open_executor("dask", scheduler=None, workers=2) as ex:   # a LocalCluster
        for result in ex.map(detect_one, tasks, ordered=False):    # chunks of tasks per worker
            ...
        for index, result, error in ex.each(run_job, jobs):        # one task per item
            ...

Dask workers see the client's files only through a shared file system: every path in a task
must be absolute and the same on every machine. A task whose worker dies is run again on
another worker by the scheduler (up to ``distributed.scheduler.allowed-failures`` deaths, then
``KilledWorker``); a task that raises is retried ``RETRIES`` times, both being safe because
every task here either returns its result to the client or writes its files atomically.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import Any

from ..errors import SfmError

log = logging.getLogger("sfm_cli")

EXECUTORS = ("local", "dask")
# The LocalCluster's settings. Without the MALLOC_TRIM_THRESHOLD_ that Dask's nannies give their
# workers: the buffers of SIFT and of the matching would be unmapped and faulted in again at
# every image and pair (see commands/batch.py's _job_env). Without the statistical profiler
# (a stack sample every 10 ms) and with slower health checks: a task here runs for seconds to
# minutes, and an idle 2-worker cluster then costs 0.36 s of CPU in 20 s instead of 2.0 s.
LOCAL_CLUSTER_CONFIG = {
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "500ms",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
}
RETRIES = 2  # re-runs of a task that raised (a worker's death is retried by the scheduler)
CHUNKS_PER_WORKER = 4  # chunks per worker in map(): few enough for little overhead, enough
                       # that a slow chunk or a lost worker does not leave the others idle


def _apply_chunk(fn: Callable[[Any], Any], chunk: Sequence[Any]) -> list[Any]:
    """``fn`` on every item of a chunk, in order (one Dask task)."""
    return [fn(item) for item in chunk]


def chunk_size(items: int, workers: int, largest: int) -> int:
    """Items per chunk: ``CHUNKS_PER_WORKER`` chunks per worker, at most ``largest`` items."""
    return max(1, min(largest, math.ceil(items / max(1, workers * CHUNKS_PER_WORKER))))


class LocalExecutor:
    """``jobs`` threads of this process (`sfm batch`'s jobs are subprocesses: a thread only
    waits for one)."""

    def __init__(self, jobs: int):
        self.workers = max(1, jobs)

    def each(self, fn: Callable[[Any], Any], items: Sequence[Any]
             ) -> Iterator[tuple[int, Any, BaseException | None]]:
        """(index, result, None) or (index, None, error) of ``fn`` on each item, as they
        finish."""
        pool = ThreadPoolExecutor(max_workers=self.workers)
        futures = {pool.submit(fn, item): i for i, item in enumerate(items)}
        try:
            for fut in as_completed(futures):
                err = fut.exception()
                yield futures[fut], None if err else fut.result(), err
        finally:
            # not waiting for the running items: on Ctrl-C or SIGTERM the caller stops them
            pool.shutdown(wait=False, cancel_futures=True)


class DaskExecutor:
    """The workers of a Dask cluster: the one at ``scheduler`` (``tcp://host:8786``), or a
    LocalCluster of ``workers`` processes of one thread each."""

    def __init__(self, scheduler: str | None, workers: int):
        try:
            from distributed import Client, LocalCluster
        except ImportError as err:  # pragma: no cover - a dependency of the package
            raise SfmError(f"--executor dask needs the `distributed` package ({err})") from None
        self.cluster = None
        try:
            if scheduler:
                self.client = Client(scheduler, timeout="10s")
            else:
                # processes: SIFT and RANSAC hold the GIL part of the time, and a crash takes
                # one worker down, not the client; the HTTP server on a free port, not 8787
                import dask

                with dask.config.set(LOCAL_CLUSTER_CONFIG):
                    self.cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1,
                                                processes=True, dashboard_address=":0",
                                                silence_logs=logging.WARNING)
                    self.client = Client(self.cluster)
        except (OSError, TimeoutError) as err:
            self.close()
            where = scheduler or "a local cluster"
            raise SfmError(f"cannot connect to the Dask scheduler at {where}: {err}") from None

    @property
    def workers(self) -> int:
        """Worker threads of the cluster now (at least 1)."""
        info = self.client.scheduler_info(n_workers=-1)
        return max(1, sum(w.get("nthreads", 1) for w in info.get("workers", {}).values()))

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any], ordered: bool = True,
            largest_chunk: int = 64) -> Iterator[Any]:
        """``fn`` of each item, computed in chunks on the workers: in the items' order, or as
        chunks finish. Closing the iterator cancels the chunks not yet delivered."""
        return self.map_chunks(functools.partial(_apply_chunk, fn), items, ordered,
                               largest_chunk)

    def map_chunks(self, fn: Callable[[list[Any]], list[Any]], items: Sequence[Any],
                   ordered: bool = True, largest_chunk: int = 64) -> Iterator[Any]:
        """As :meth:`map`, with ``fn`` taking a chunk of items and returning their results
        (for work that shares state within a chunk, such as a cache of images)."""
        from distributed import as_completed as dask_completed

        if not items:
            return
        size = chunk_size(len(items), self.workers, largest_chunk)
        chunks = [list(items[i:i + size]) for i in range(0, len(items), size)]
        futures = self.client.map(fn, chunks, pure=False, retries=RETRIES)
        try:
            for fut in futures if ordered else dask_completed(futures):
                results = fut.result()
                fut.release()  # the chunk's arrays leave the worker's memory
                yield from results
        finally:
            self.client.cancel(futures)

    def each(self, fn: Callable[[Any], Any], items: Sequence[Any]
             ) -> Iterator[tuple[int, Any, BaseException | None]]:
        """(index, result, None) or (index, None, error) of ``fn`` on each item, one task per
        item, as they finish (an error is the task's exception or ``KilledWorker``)."""
        from distributed import as_completed as dask_completed

        futures = [self.client.submit(fn, item, pure=False, retries=RETRIES) for item in items]
        index = {fut.key: i for i, fut in enumerate(futures)}
        try:
            for fut in dask_completed(futures):
                err = fut.exception() if fut.status == "error" else None
                yield index[fut.key], None if err else fut.result(), err
                fut.release()
        finally:
            self.client.cancel(futures)

    def close(self) -> None:
        with contextlib.suppress(Exception):  # closing a half-started cluster
            if getattr(self, "client", None) is not None:
                self.client.close()
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close()


@contextlib.contextmanager
def open_executor(kind: str, scheduler: str | None = None, workers: int = 0
                  ) -> Iterator[DaskExecutor | None]:
    """The Dask executor for ``kind == "dask"``, None (the stage's own pool) for "local";
    ``workers`` (0: one per core) sizes a LocalCluster."""
    if kind not in EXECUTORS:
        raise SfmError(f"unknown executor {kind!r}: use {' or '.join(EXECUTORS)}")
    if kind == "local":
        if scheduler:
            raise SfmError("--scheduler needs --executor dask")
        yield None
        return
    executor = DaskExecutor(scheduler, workers if workers > 0 else os.cpu_count() or 1)
    try:
        yield executor
    finally:
        executor.close()
