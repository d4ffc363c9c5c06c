"""`sfm batch`: `sfm run` over many image folders, one workspace each, with a table of the jobs.

    result = run([Path("flights/a"), Path("flights/b")], Path("out"), opts,
                 BatchSettings(jobs=2))
    result["exit_code"]      # 0 only when every job of this call succeeded
    print_summary(result, Console())

- ``OUT/<folder name>/`` is the workspace of a folder; two folders of one name are an error
  before any work starts.
- A job is ``sfm run FOLDER -w OUT/<name> --config OUT/batch-config.yaml`` in a process of its
  own (a subprocess of this one, or of a Dask worker with ``--executor dask``): the same stages
  and options as `sfm run` (``batch-config.yaml`` holds this batch's effective options), its
  output appended to ``OUT/<name>/batch.log``. A job's crash, even a segfault, is a failed
  row: the batch goes on. A job process dies with the process that started it (Linux), so a
  killed batch or a killed Dask worker leaves no job running on its own.
- ``OUT/batch.json`` and ``OUT/batch.csv``: the table (``COLUMNS``), rewritten atomically
  when the batch starts and after every job, so a killed batch keeps every finished row.
- On a rerun a job is complete, and skipped without starting a process, when its workspace
  is up to date (`sfm run` would run no stage: same images, same options) and was made from
  the same folder. A failed job is left failed unless ``--retry-failed``, as a job scheduler
  leaves a failed job to the user: re-running a folder that failed for want of images only
  fails again. Jobs pending or running when an earlier batch was killed, and jobs whose
  images or options changed, run. Rows of folders not given this time are kept in the table.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import ctypes
import functools
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from .. import __version__
from ..errors import SfmError
from ..io.files import atomic_path, write_json
from ..options import PAIR_MODES, Options, save_config
from ..stages.common import progress_task
from ..stages.executor import LocalExecutor, open_executor
from ..stages.pipeline import stages_to_run
from ..stages.registry import pipeline_stages
from ..workspace import Workspace

log = logging.getLogger("sfm_cli")

TABLE_VERSION = 1
COLUMNS = ("name", "folder", "status", "start", "wall_seconds", "registered", "images",
           "models", "points", "error", "action")
DONE, FAILED, PENDING = "done", "failed", "pending"
RESERVED = ("batch.json", "batch.csv", "batch-config.yaml")  # OUT's own files
LOG_NAME = "batch.log"


@dataclass(frozen=True)
class BatchSettings:
    """How the jobs run; none of it changes a model."""

    jobs: int = 1                 # jobs at once (local threads, or LocalCluster workers)
    retry_failed: bool = False    # run the jobs that failed before again
    force: bool = False           # run every job, and every stage (`sfm run --force`)
    text: bool = False            # models in COLMAP's text format
    executor: str = "local"       # local or dask
    scheduler: str | None = None  # a Dask scheduler's address; None: a LocalCluster


# --- the folders ------------------------------------------------------------------------------
def job_names(folders: list[Path]) -> dict[str, Path]:
    """Workspace name -> absolute folder; an error when two folders share a name."""
    names: dict[str, Path] = {}
    for folder in folders:
        path = Path(folder).resolve()
        name = path.name
        if not name or name in RESERVED:
            raise SfmError(f"{folder}: cannot name a workspace after it ({name or 'no name'}); "
                           "give the images a folder of their own")
        if name in names:
            raise SfmError(f"two folders share the name {name!r}: {names[name]} and {path}; "
                           f"each gets the workspace OUT/<folder name>/, so rename one or "
                           f"run them in separate batches")
        names[name] = path
    return names


# --- one job (in a thread of this process, or on a Dask worker) -------------------------------
def _libc_prctl() -> Any:
    try:
        return ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):  # not glibc Linux: jobs outlive a killed parent
        return None


_PRCTL = _libc_prctl()
_PR_SET_PDEATHSIG = 1


def _die_with_parent(parent: int) -> None:
    """In the job's process before it starts: SIGTERM when the thread that started it dies
    (a killed batch or Dask worker), so that no orphan goes on writing the workspace while
    the job is run again elsewhere."""
    _PRCTL(_PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:  # the parent died before the call
        os._exit(143)


# The job processes this process is waiting for (in its threads), stopped when the batch is.
_RUNNING: set[subprocess.Popen] = set()
_RUNNING_LOCK = threading.Lock()


def stop_jobs() -> None:
    """SIGTERM to the running jobs: each stops as `sfm run` does (exit 143, resumable)."""
    with _RUNNING_LOCK:
        for proc in _RUNNING:
            with contextlib.suppress(OSError):
                proc.send_signal(signal.SIGTERM)


def _job_command(spec: dict[str, Any]) -> list[str]:
    # --wait: a job run again while another process still holds its workspace (the job of a
    # worker that was given up for dead, another batch) waits for it, then resumes
    command = [sys.executable, "-m", "sfm_cli", "run", spec["folder"], "-w", spec["workspace"],
               "--config", spec["config"], "--wait"]
    return command + (["--text"] if spec["text"] else []) + (["--force"] if spec["force"]
                                                             else [])


def _in_dask_worker() -> bool:
    if "distributed" not in sys.modules:  # never imported: not a Dask worker
        return False
    from distributed import get_worker

    try:
        get_worker()
        return True
    except ValueError:
        return False


def _job_env() -> dict[str, str]:
    env = dict(os.environ)
    if _in_dask_worker():
        # Dask's nanny sets MALLOC_TRIM_THRESHOLD_ for its workers, to give memory back to
        # the OS; a job inherits it, and the buffers of SIFT and RANSAC are then unmapped and
        # faulted in again at every image and pair: 12 times the system time of a local job,
        # 20% more wall time (sample_data).
        env.pop("MALLOC_TRIM_THRESHOLD_", None)
    # the job runs the sfm_cli of the process that starts it (this one, or a Dask worker),
    # installed or not (a checkout, a worktree)
    package_parent = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_parent, env.get("PYTHONPATH"))
                                        if p)
    env["COLUMNS"] = "160"  # rich wraps the log's lines at this width
    return env


def _error_message(code: int, log_text: str) -> str:
    """Why a job failed: its `error:` line, else how it ended."""
    lines = [line.strip() for line in log_text.splitlines() if line.strip()]
    errors = [line[len("error:"):].strip() for line in lines if line.startswith("error:")]
    if errors:
        return errors[-1]
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"crashed: killed by {signal.Signals(-code).name}"
        return f"crashed: killed by signal {-code}"
    if code == 130:
        return "interrupted"
    return f"exited with code {code}" + (f": {lines[-1]}" if lines else "")


def _counts(ws: Workspace) -> dict[str, Any]:
    """Registered images, images, models and points of a finished run."""
    try:
        counts = (ws.read_report("run") or {}).get("counts", {})
    except SfmError:
        counts = {}
    return {key: counts.get(key) for key in ("registered", "images", "models", "points")}


def run_job(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one folder's `sfm run` in a process of its own; its row of the table (never
    raises for a failed job: a failure is a row)."""
    start = datetime.now().isoformat(timespec="seconds")
    t0 = time.perf_counter()
    ws = Workspace(Path(spec["workspace"]))
    try:
        ws.root.mkdir(parents=True, exist_ok=True)
        log_path = ws.root / LOG_NAME
        with open(log_path, "a", encoding="utf-8") as out:
            out.write(f"\n=== sfm batch {start}: {' '.join(_job_command(spec))}\n")
            out.flush()
            offset = out.tell()
            preexec = functools.partial(_die_with_parent, os.getpid()) if _PRCTL else None
            proc = subprocess.Popen(_job_command(spec), stdout=out, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=_job_env(),
                                    preexec_fn=preexec)
            with _RUNNING_LOCK:
                _RUNNING.add(proc)
            try:
                code = proc.wait()
            finally:
                with _RUNNING_LOCK:
                    _RUNNING.discard(proc)
        with open(log_path, encoding="utf-8", errors="replace") as f:
            f.seek(offset)
            error = "" if code == 0 else _error_message(code, f.read())
    except OSError as err:
        code, error = -1, f"{err.filename or ws.root}: {err.strerror or err}"
    row = {"status": DONE if code == 0 else FAILED, "start": start,
           "wall_seconds": round(time.perf_counter() - t0, 2), "error": error}
    return {**row, **(_counts(ws) if code == 0 else dict.fromkeys(
        ("registered", "images", "models", "points")))}


# --- the table --------------------------------------------------------------------------------
def _read_table(out: Path) -> dict[str, dict[str, Any]]:
    """The rows of an earlier batch in ``out``, by name ({} if none or unreadable)."""
    path = out / "batch.json"
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
        return {row["name"]: row for row in data["jobs"]}
    except (OSError, ValueError, KeyError, TypeError) as err:
        log.warning("ignoring the unreadable job table %s (%s): every job's workspace is "
                    "checked instead", path, err)
        return {}


def _write_table(out: Path, rows: list[dict[str, Any]], settings: BatchSettings) -> None:
    """batch.json and batch.csv, each written atomically."""
    write_json(out / "batch.json", {
        "table_version": TABLE_VERSION, "sfm_cli_version": __version__,
        "updated": datetime.now().isoformat(timespec="seconds"),
        "executor": settings.executor, "config": "batch-config.yaml",
        "jobs": [{c: row.get(c) for c in COLUMNS} for row in rows]})
    with atomic_path(out / "batch.csv") as tmp, open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(COLUMNS)
        for row in rows:
            writer.writerow(["" if row.get(c) is None else row[c] for c in COLUMNS])


def _absolute_paths(opts: Options) -> Options:
    """A copy of ``opts`` whose files (intrinsics, a pairs list, the masks) are absolute
    paths: every job reads them, from whichever folder or machine it runs in."""
    opts = copy.deepcopy(opts)
    if opts.camera.intrinsics:
        opts.camera.intrinsics = str(Path(opts.camera.intrinsics).resolve())
    if opts.match.pairs not in PAIR_MODES:
        opts.match.pairs = str(Path(opts.match.pairs).resolve())
    if opts.detect.mask_path:
        opts.detect.mask_path = str(Path(opts.detect.mask_path).resolve())
    return opts


def _complete(ws: Workspace, folder: Path, opts: Options) -> bool:
    """Whether `sfm run` of ``folder`` in ``ws`` would run no stage (reads reports and
    modification times only), its workspace made from that folder."""
    try:
        # the stage that reads the images (detect, or track with --tracker klt) records them
        first = next(s for s in pipeline_stages(opts.pipeline.tracker) if s.reads_images)
        recorded = (ws.read_report(first.report) or {}).get("images_dir")
        if recorded != str(folder) or ws.read_report("run") is None:
            return False
        return not stages_to_run(ws, opts, folder)
    except (SfmError, OSError):  # the folder or a report is gone: the job says why
        return False


def _decide(name: str, folder: Path, ws: Workspace, old: dict[str, Any] | None,
            opts: Options, settings: BatchSettings) -> dict[str, Any] | None:
    """The row of a job that is not run this time, or None to run it."""
    if settings.force:
        return None
    same_folder = old is not None and old.get("folder") == str(folder)
    if same_folder and old.get("status") == FAILED and not settings.retry_failed:
        return {**old, "action": "left failed (--retry-failed runs it again)"}
    if _complete(ws, folder, opts):
        row = {**(old if same_folder else {}), **_counts(ws)}
        return {**row, "name": name, "folder": str(folder), "status": DONE, "error": "",
                "action": "skipped: up to date"}
    return None


# --- the batch --------------------------------------------------------------------------------
def run(folders: list[Path], out: Path, opts: Options, settings: BatchSettings,
        progress: Any = None) -> dict[str, Any]:
    """Run every folder's job that is not complete; the rows of this call's folders (in
    order), the table's path and the exit code."""
    t0 = time.perf_counter()
    names = job_names(folders)
    out = Path(out).resolve()  # Dask workers may run in another folder (or machine)
    config = out / "batch-config.yaml"
    opts = _absolute_paths(opts)  # the options of every job, and of the up-to-date test
    save_config(opts, config)
    old = _read_table(out)
    rows: dict[str, dict[str, Any]] = {}
    specs: list[dict[str, Any]] = []
    for name, folder in names.items():
        ws = Workspace(out / name)
        row = _decide(name, folder, ws, old.get(name), opts, settings)
        if row is None:
            row = {"name": name, "folder": str(folder), "status": PENDING, "action": "ran"}
            specs.append({"name": name, "folder": str(folder), "workspace": str(ws.root),
                          "config": str(config), "text": settings.text,
                          "force": settings.force})
        rows[name] = row
    kept = [row for name, row in old.items() if name not in rows]

    def table() -> list[dict[str, Any]]:
        return list(rows.values()) + kept

    _write_table(out, table(), settings)
    if specs:
        log.info("%d job(s) to run, %d complete or left as they are", len(specs),
                 len(rows) - len(specs))
        bar = progress_task(progress, "batch", len(specs))
        with _executor(settings) as executor:
            try:
                for index, result, error in executor.each(run_job, specs):
                    name = specs[index]["name"]
                    if error is not None:  # the task itself failed: a Dask worker died
                        result = {"status": FAILED, "error": f"{type(error).__name__}: {error}"}
                    rows[name].update(result)
                    _write_table(out, table(), settings)
                    _log_job(rows[name])
                    bar.advance()
            except BaseException:  # Ctrl-C, SIGTERM: the running jobs stop too (resumable)
                stop_jobs()
                raise
    this = list(rows.values())
    return {"rows": this, "table": out / "batch.csv", "seconds": time.perf_counter() - t0,
            "exit_code": 0 if all(r["status"] == DONE for r in this) else 1}


@contextlib.contextmanager
def _executor(settings: BatchSettings) -> Any:
    if settings.executor == "local":
        with open_executor("local", settings.scheduler):  # checks the flags
            yield LocalExecutor(settings.jobs)
    else:
        with open_executor(settings.executor, settings.scheduler, settings.jobs) as executor:
            yield executor


def _log_job(row: dict[str, Any]) -> None:
    if row["status"] == DONE:
        log.info("%s: done, %s/%s images registered, %s points, %.1f s", row["name"],
                 row.get("registered"), row.get("images"), f"{row.get('points') or 0:,}",
                 row.get("wall_seconds") or 0.0)
    else:
        log.warning("%s: failed: %s", row["name"], row.get("error"))


def print_summary(result: dict[str, Any], console: Console) -> None:
    """The rows of this call as a table, and where the job table is."""
    rows = result["rows"]
    done = sum(r["status"] == DONE for r in rows)
    table = Table(title=f"sfm batch: {done} of {len(rows)} done, {len(rows) - done} failed "
                        f"({result['seconds']:.1f} s)", title_justify="left")
    for column, justify in (("folder", "left"), ("status", "left"), ("registered", "right"),
                            ("points", "right"), ("wall time", "right"), ("error / note", "left")):
        table.add_column(column, justify=justify)  # type: ignore[arg-type]
    for r in rows:
        status = f"[green]{r['status']}[/]" if r["status"] == DONE else f"[red]{r['status']}[/]"
        registered = f"{r['registered']} / {r['images']}" if r.get("images") else "-"
        points = f"{r['points']:,}" if r.get("points") is not None else "-"
        wall = f"{r['wall_seconds']:.1f} s" if r.get("wall_seconds") is not None else "-"
        note = r.get("error") or ""
        if r.get("action", "ran") != "ran":
            note = f"{r['action']}" + (f": {note}" if note else "")
        table.add_row(escape(r["name"]), status, registered, points, wall, escape(note))
    console.print(table)
    console.print(f"job table: {result['table']} (and batch.json); logs: "
                  f"{Path(result['table']).parent}/<folder>/{LOG_NAME}")
