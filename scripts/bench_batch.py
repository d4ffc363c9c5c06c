"""Benchmark of `sfm batch`: a batch of 12 small folders on the local and the Dask executor.

    python scripts/bench_batch.py                     # the folders in a temporary directory
    python scripts/bench_batch.py --keep bench/batch  # keep the folders and the batches

The 12 folders are made of symbolic links to images (nothing is copied into the repository):
sample_data's images (all, the even and the odd ones), two halves of
middlebury-templeSparseRing, 8 images of middlebury-templeRing, two excerpts of 8 frames
(every 4th) of kitti-vo-seq1 and of kitti-vo-seq2, an empty folder and a folder of non-image
files. (kitti-vo-seq2's frames 0-28 register 2 of 8 without intrinsics; 10-38 make `register`
run for more than 15 minutes: neither is used.) Three measurements, each batch
`sfm batch FOLDERS -o OUT --jobs 2` in a fresh OUT and as a process of its own:

1. ``--executor dask`` on a 2-worker LocalCluster: every good folder done, the two bad ones
   failed with their reasons, exit code 1.
2. The same batch with one Dask worker SIGKILLed while it runs a job (once half of the jobs
   are done), then run again: every model file (sparse/, points.ply) byte-identical to those of
   the undisturbed batch of 1.
3. Overhead: the wall time of the batch with ``--executor dask`` over ``--executor local``,
   alternating ``--repeat`` times (median of each).

It prints a table and writes ``--output`` (JSON). ../shared/datasets must be beside the
repository.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import psutil

ROOT = Path(__file__).resolve().parents[1]
DATASETS = ROOT.parent / "shared" / "datasets"
BAD = ("empty", "not-images")


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".png"))


def make_folders(base: Path) -> list[Path]:
    """The 12 folders of the batch, as links to the images."""
    sample = _images(ROOT / "sample_data" / "images")
    sparse = _images(DATASETS / "middlebury-templeSparseRing" / "images")
    ring = _images(DATASETS / "middlebury-templeRing" / "images")
    kitti1 = _images(DATASETS / "kitti-vo-seq1" / "images")
    kitti2 = _images(DATASETS / "kitti-vo-seq2" / "images")
    sets = {"sample-all": sample, "sample-even": sample[0::2], "sample-odd": sample[1::2],
            "temple-sparse-a": sparse[:8], "temple-sparse-b": sparse[8:],
            "temple-ring": ring[:8],
            "kitti1-a": kitti1[0:29:4], "kitti1-b": kitti1[20:49:4],
            "kitti2-a": kitti2[21:50:4], "kitti2-b": kitti2[20:49:4], "empty": []}
    folders = []
    for name, images in sets.items():
        folder = base / name
        folder.mkdir(parents=True)
        for image in images:
            (folder / image.name).symlink_to(image.resolve())
        folders.append(folder)
    junk = base / "not-images"
    junk.mkdir()
    (junk / "notes.txt").write_text("a text file\n")
    (junk / "photo.jpg").write_bytes(b"\xff\xd8 this is no JPEG" * 10)
    folders.append(junk)
    return folders


# Run a command as a child and print the CPU seconds of its whole process tree (the batch, the
# Dask scheduler and workers, the jobs: each waits for its children): on a machine that others
# share, wall time measures their load as much as ours.
TREE_CPU = ("import resource, subprocess, sys; rc = subprocess.call(sys.argv[1:]); "
            "u = resource.getrusage(resource.RUSAGE_CHILDREN); "
            "print(f'tree cpu {u.ru_utime + u.ru_stime}', file=sys.stderr); sys.exit(rc)")


def batch_command(folders: list[Path], out: Path, executor: str) -> list[str]:
    return [sys.executable, "-m", "sfm_cli", "batch", *map(str, folders), "-o", str(out),
            "--jobs", "2", "--executor", executor, "-q"]


def _tree_cpu(stderr: str) -> float | None:
    lines = [line for line in stderr.splitlines() if line.startswith("tree cpu ")]
    return float(lines[-1].split()[-1]) if lines else None


def run_batch(folders: list[Path], out: Path, executor: str, fresh: bool = True
              ) -> dict[str, Any]:
    """One batch as a process of its own: exit code, wall time and the job table."""
    if fresh and out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", TREE_CPU, *batch_command(folders, out,
                                                                          executor)],
                          cwd=ROOT, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    return {"code": proc.returncode, "seconds": seconds, "cpu_seconds": _tree_cpu(proc.stderr),
            "rows": read_rows(out), "stderr": proc.stderr[-2000:]}


def read_rows(out: Path) -> dict[str, dict[str, Any]]:
    path = out / "batch.json"
    if not path.exists():
        return {}
    return {r["name"]: r for r in json.loads(path.read_text())["jobs"]}


def check_table(result: dict[str, Any], folders: list[Path]) -> list[str]:
    """What is wrong with a batch's outcome (empty: as expected)."""
    problems = []
    if result["code"] != 1:
        problems.append(f"exit code {result['code']}, expected 1")
    for folder in folders:
        row = result["rows"].get(folder.name)
        expected = "failed" if folder.name in BAD else "done"
        if row is None or row["status"] != expected:
            problems.append(f"{folder.name}: {row and row['status']}, expected {expected}")
        elif expected == "failed" and not row["error"]:
            problems.append(f"{folder.name}: failed without a reason")
    return problems


def model_files(ws: Path) -> dict[str, bytes]:
    files = sorted((ws / "sparse").rglob("*")) + [ws / "points.ply"]
    return {str(p.relative_to(ws)): p.read_bytes() for p in files if p.is_file()}


def compare_models(a: Path, b: Path, folders: list[Path]) -> dict[str, str]:
    """Per good folder: "identical", or what differs between the two batches' models."""
    verdict = {}
    for folder in folders:
        if folder.name in BAD:
            continue
        fa, fb = model_files(a / folder.name), model_files(b / folder.name)
        if not fa:
            verdict[folder.name] = "no model"
        elif fa.keys() != fb.keys():
            verdict[folder.name] = f"files differ: {sorted(set(fa) ^ set(fb))}"
        else:
            differ = [name for name in fa if fa[name] != fb[name]]
            verdict[folder.name] = "identical" if not differ else f"bytes differ: {differ}"
    return verdict


def _dask_workers(batch: psutil.Process) -> list[psutil.Process]:
    """The LocalCluster's worker processes: children of the batch started by multiprocessing."""
    return [p for p in batch.children()
            if any("spawn_main" in part for part in p.cmdline())]


def killed_batch(folders: list[Path], out: Path) -> dict[str, Any]:
    """The dask batch with one worker SIGKILLed while it runs a job, once half of the jobs
    are finished; then the batch again."""
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    proc = subprocess.Popen(batch_command(folders, out, "dask"), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    batch = psutil.Process(proc.pid)
    killed: dict[str, Any] = {}
    while proc.poll() is None and not killed:
        finished = sum(r["status"] in ("done", "failed") for r in read_rows(out).values())
        if finished >= len(folders) // 2:
            for worker in _dask_workers(batch):
                jobs = [c for c in worker.children(recursive=True)
                        if "run" in c.cmdline() and "sfm_cli" in c.cmdline()]
                if jobs:
                    job = jobs[0].cmdline()[jobs[0].cmdline().index("run") + 1]
                    worker.send_signal(signal.SIGKILL)
                    killed = {"worker_pid": worker.pid, "job": Path(job).name,
                              "after_finished": finished,
                              "at_seconds": round(time.perf_counter() - t0, 1)}
                    break
        time.sleep(0.1)
    stderr = proc.communicate()[1]
    first = {"code": proc.returncode, "seconds": time.perf_counter() - t0,
             "rows": read_rows(out), "stderr": stderr[-2000:]}
    rerun = run_batch(folders, out, "dask", fresh=False)
    job_log = out / killed.get("job", "-") / "batch.log"
    attempts = job_log.read_text().count("=== sfm batch") if job_log.exists() else 0
    return {"killed": killed, "first": first, "rerun": rerun,
            "attempts_of_killed_job": attempts}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--keep", type=Path, help="folder to keep the folders and batches in")
    parser.add_argument("--repeat", type=int, default=2,
                        help="alternating local / dask batches for the overhead")
    parser.add_argument("--output", type=Path, default=None, help="JSON file of the results")
    parser.add_argument("--skip-kill", action="store_true",
                        help="only the table and the overhead, not the killed worker")
    args = parser.parse_args()
    if not DATASETS.is_dir():
        print(f"{DATASETS} is missing", file=sys.stderr)
        return 2
    base = args.keep or Path(tempfile.mkdtemp(prefix="sfm-bench-batch-"))
    base.mkdir(parents=True, exist_ok=True)
    try:
        return _measure(base, args)
    finally:
        if args.keep is None:
            shutil.rmtree(base, ignore_errors=True)


def _measure(base: Path, args: argparse.Namespace) -> int:
    folders = make_folders(base / "folders")
    times: dict[str, list[float]] = {"local": [], "dask": []}
    cpu: dict[str, list[float]] = {"local": [], "dask": []}
    reference: dict[str, Any] = {}
    for i in range(args.repeat):
        for executor in ("local", "dask"):
            result = run_batch(folders, base / f"{executor}-{i}", executor)
            times[executor].append(result["seconds"])
            cpu[executor].append(result["cpu_seconds"] or float("nan"))
            problems = check_table(result, folders)
            print(f"batch {executor} #{i}: {result['seconds']:.1f} s, "
                  f"{result['cpu_seconds']:.1f} s CPU, exit {result['code']}"
                  + (f", PROBLEMS: {problems}" if problems else ", table as expected"),
                  flush=True)
            if executor == "dask" and i == 0:
                reference = result
    first_dask = base / "dask-0"
    if args.skip_kill:
        killed = {"rerun": reference}
        models = {}
    else:
        killed = killed_batch(folders, base / "killed")
        print(f"killed: {killed['killed']}; first run exit {killed['first']['code']} in "
              f"{killed['first']['seconds']:.1f} s, rerun exit {killed['rerun']['code']} in "
              f"{killed['rerun']['seconds']:.1f} s; the killed job ran "
              f"{killed['attempts_of_killed_job']} time(s)", flush=True)
        models = compare_models(first_dask, base / "killed", folders)
    local_models = compare_models(first_dask, base / "local-0", folders)
    ratio = statistics.median(times["dask"]) / statistics.median(times["local"])
    cpu_ratio = statistics.median(cpu["dask"]) / statistics.median(cpu["local"])
    results = {
        "folders": [f.name for f in folders],
        "cores": os.cpu_count(),
        "dask_batch": {"code": reference["code"], "problems": check_table(reference, folders),
                       "rows": reference["rows"]},
        "killed_worker": {**killed, "models_vs_undisturbed": models,
                          "problems_after_rerun": check_table(killed["rerun"], folders)},
        "local_vs_dask_models": local_models,
        "seconds": times,
        "cpu_seconds": cpu,
        "overhead_ratio_dask_over_local": ratio,
        "cpu_ratio_dask_over_local": cpu_ratio,
        "load_average_after": os.getloadavg(),
    }
    print("\nfolder            status  registered  points  error")
    for name, row in reference["rows"].items():
        reg = f"{row['registered']}/{row['images']}" if row.get("images") else "-"
        print(f"{name:17} {row['status']:7} {reg:>10}  {row.get('points') or '-':>6}  "
              f"{(row.get('error') or '')[:70]}")
    print(f"\nmodels after the killed worker and rerun: "
          f"{sum(v == 'identical' for v in models.values())}/{len(models)} identical "
          f"{'' if all(v == 'identical' for v in models.values()) else models}")
    print(f"models local vs dask: {sum(v == 'identical' for v in local_models.values())}/"
          f"{len(local_models)} identical")
    shown = {k: ", ".join(f"{s:.1f}" for s in v) for k, v in times.items()}
    print(f"wall seconds local [{shown['local']}], dask [{shown['dask']}]: dask / local = "
          f"{ratio:.3f} (medians)")
    shown = {k: ", ".join(f"{s:.1f}" for s in v) for k, v in cpu.items()}
    print(f"CPU seconds of the process tree local [{shown['local']}], dask [{shown['dask']}]: "
          f"dask / local = {cpu_ratio:.3f} (medians); load average now "
          f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(results, indent=2, default=str) + "\n")
    ok = (not results["dask_batch"]["problems"] and not results["killed_worker"][
        "problems_after_rerun"] and all(v == "identical" for v in models.values()))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
