"""Benchmark: our pipeline beside pycolmap's, on the same machine in the same run.

    python scripts/bench.py                                   # every set of configs/bench.yaml
    python scripts/bench.py --datasets strecha-fountain-P11 --settings known_K --repeat 3
    python scripts/bench.py --datasets kitti-vo-seq1 kitti-vo-seq2 --repeat 1   # KLT and SIFT
    python scripts/bench.py --datasets sample_data --tracker klt                # any set, KLT

For each data set and camera setting of the manifest it runs, alternating and ``--repeat``
times, ``sfm run`` and ``sfm reference`` (pycolmap's extraction, exhaustive matching and
incremental mapping with the same camera settings), each in a fresh workspace and as its own
process tree, so wall time, CPU time and peak memory (the largest process's RSS) are
measured the same way for both. A data set's ``ours`` entry may name several variants of
``sfm run`` (label -> extra arguments: the KLT tracker and SIFT with sequential pairs on a
video), each a system of its own; ``--tracker T`` adds ``--tracker T`` to every variant. It
then evaluates the final models against the ground truth with the same code
(``sfm_cli.evaluation.metrics``) and writes ``bench/results.json`` and ``bench/results.md``:
per set and system the median over repeats of the wall time per stage and in total, the
ratio of each variant to pycolmap, peak memory, registered images, rotation and centre
errors, AUC@1/3/5/10, the trajectory error (sequences), points and mean reprojection error
(our statistic on both models).
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sfm_cli.evaluation.metrics import evaluate_poses
from sfm_cli.evaluation.readers import read_gt
from sfm_cli.io.colmap_model import read_model
from sfm_cli.scene.statistics import mean_reprojection_error
from sfm_cli.stages.registry import PHASES

ROOT = Path(__file__).resolve().parents[1]
REFERENCE_STAGES = {"features": "extraction", "matching": "matching", "mapping": "mapping"}
# Run a command as a child and report its peak RSS: the largest process of its tree.
# Its CPU seconds (user + system, of the whole tree) are printed beside: on a shared machine
# the wall time depends on the others' load, the CPU time much less.
PEAK_RSS = ("import resource, subprocess, sys; rc = subprocess.call(sys.argv[1:]); "
            "u = resource.getrusage(resource.RUSAGE_CHILDREN); "
            "print(u.ru_utime + u.ru_stime, file=sys.stderr); "
            "print(u.ru_maxrss, file=sys.stderr); sys.exit(rc)")


def camera_args(entry: dict[str, Any], setting: str) -> list[str]:
    if setting == "no_intrinsics":
        return []
    if "intrinsics" in entry:
        return ["--intrinsics", str(ROOT / entry["intrinsics"]), "--camera-model", "PINHOLE"]
    return ["--camera-params", entry["camera_params"], "--camera-model", "PINHOLE"]


def variants(entry: dict[str, Any], tracker: str | None) -> dict[str, list[str]]:
    """Our systems of a data set: label -> extra arguments of `sfm run` (paths of the
    repository given relative to it)."""
    ours = entry.get("ours") or {"ours": []}
    extra = ["--tracker", tracker] if tracker else []
    return {label: [str(ROOT / a) if (ROOT / a).is_file() else str(a) for a in args] + extra
            for label, args in ours.items()}


def run_system(system: str, entry: dict[str, Any], setting: str, ws: Path,
               timeout: float, extra: list[str] | None = None) -> dict[str, Any]:
    """One run in a fresh workspace: wall time, peak memory, stage times, the model
    (``extra`` None: pycolmap; else our `sfm run` with these arguments)."""
    if ws.exists():
        shutil.rmtree(ws)
    command = "reference" if extra is None else "run"
    cmd = [sys.executable, "-c", PEAK_RSS, sys.executable, "-m", "sfm_cli", command,
           str(ROOT / entry["images"]), "-w", str(ws), *camera_args(entry, setting), "-q",
           *(extra or [])]
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - start
    lines = proc.stderr.strip().splitlines()
    result: dict[str, Any] = {"wall_s": wall, "peak_mb": int(lines[-1]) / 1024 if lines else None,
                              "cpu_s": float(lines[-2]) if len(lines) > 1 else None}
    if proc.returncode != 0:
        result["error"] = (lines[-3] if len(lines) > 2 else "no output")[:200]
        return result
    if extra is not None:
        result["stages"] = {part: sum(sum((_report(ws, s).get("timings") or {}).values())
                                      for s in stages) for part, stages in PHASES.items()}
        model = ws / "sparse" / "0"
    else:
        timings = _report(ws, "reference").get("timings", {})
        result["stages"] = {part: timings.get(key, float("nan"))
                            for part, key in REFERENCE_STAGES.items()}
        model = ws / "reference" / "sparse" / "0"
    result["model"] = str(model)
    return result


def _report(ws: Path, stage: str) -> dict[str, Any]:
    path = ws / "reports" / f"{stage}.json"
    return json.loads(path.read_text()) if path.exists() else {}


def accuracy(model: Path, entry: dict[str, Any]) -> dict[str, Any]:
    rec = read_model(model)
    out: dict[str, Any] = {"registered": len(rec.images), "points": rec.num_points,
                           "reprojection_error": mean_reprojection_error(rec)}
    if "gt" in entry:
        gt = read_gt(ROOT / entry["gt"])
        ev = evaluate_poses({im.name: (im.R, im.t) for im in rec.images.values()}, gt)
        factor = entry.get("centre_unit", ["", 1.0])[1]
        out.update(total=ev["num_gt"], rotation_deg=ev["rotation_error_deg"]["median"],
                   centre=ev["center_error"]["median"] * factor,
                   auc={str(k): v for k, v in ev["auc"].items()})
        if "trajectory_error" in ev:  # a sequence's ground truth (KITTI): RMSE after alignment
            out["trajectory"] = ev["trajectory_error"]["rmse"] * factor
    return out


def median(values: list[float]) -> float:
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.median(values)) if values else float("nan")


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in runs if "error" not in r]
    if not ok:
        return {"error": runs[-1].get("error", "failed"), "repeats": len(runs)}
    last = ok[-1]
    return {"repeats": len(ok), "failures": len(runs) - len(ok),
            "wall_s": median([r["wall_s"] for r in ok]),
            "cpu_s": median([r.get("cpu_s") for r in ok]),
            "stages": {p: median([r["stages"][p] for r in ok]) for p in last["stages"]},
            "peak_mb": max(r["peak_mb"] or 0 for r in ok),
            **last["accuracy"]}


def fmt(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def systems_of(row: dict[str, Any]) -> list[str]:
    return [k for k in row if k not in ("dataset", "setting", "runs", "ratio", "ratios")]


def markdown(results: list[dict[str, Any]]) -> str:
    head = ["data set", "setting", "system", "features s", "matching s", "mapping s", "total s",
            "CPU s", "ours / pycolmap", "peak MB", "registered", "rot err deg", "centre err",
            "AUC@1/3/5/10", "trajectory err", "points", "reproj px"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        for system in systems_of(r):
            s = r[system]
            cells = [r["dataset"], r["setting"], system]
            if "error" in s:
                lines.append("| " + " | ".join(cells + [f"FAILED: {s['error']}"]
                                               + [""] * (len(head) - 4)) + " |")
                continue
            ratio = r.get("ratios", {}).get(system)
            auc = "/".join(f"{s['auc'][k]:.0f}" for k in ("1", "3", "5", "10")) \
                if "auc" in s else "-"
            registered = f"{s['registered']}/{s['total']}" if "total" in s else \
                str(s["registered"])
            cells += [fmt(s["stages"]["features"], 1), fmt(s["stages"]["matching"], 1),
                      fmt(s["stages"]["mapping"], 1), fmt(s["wall_s"], 1),
                      fmt(s.get("cpu_s"), 1), fmt(ratio, 2),
                      fmt(s["peak_mb"], 0), registered, fmt(s.get("rotation_deg"), 3),
                      "-" if s.get("centre") is None else f"{s['centre']:.3g}", auc,
                      "-" if s.get("trajectory") is None else f"{s['trajectory']:.3g}",
                      str(s["points"]), fmt(s["reprojection_error"], 3)]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--manifest", type=Path, default=ROOT / "configs" / "bench.yaml")
    parser.add_argument("--datasets", nargs="+", metavar="NAME", help="default: all")
    parser.add_argument("--settings", nargs="+", choices=["known_K", "no_intrinsics"])
    parser.add_argument("--repeat", type=int, default=3, help="alternating runs of each")
    parser.add_argument("--work", type=Path, default=Path("/tmp/sfm-bench"))
    parser.add_argument("--output", type=Path, default=ROOT / "bench")
    parser.add_argument("--timeout", type=float, default=3600.0, help="seconds per run")
    parser.add_argument("--tracker", choices=["sift", "klt"],
                        help="add --tracker T to every `sfm run` (default: the manifest's)")
    args = parser.parse_args()

    manifest = yaml.safe_load(args.manifest.read_text())
    entries = [e for e in manifest["datasets"]
               if not args.datasets or e["name"] in args.datasets]
    results = []
    for entry in entries:
        if not (ROOT / entry["images"]).is_dir():
            print(f"skipped {entry['name']}: {ROOT / entry['images']} is absent", file=sys.stderr)
            continue
        for setting in entry.get("settings", manifest["settings"]):
            if args.settings and setting not in args.settings:
                continue
            ours = variants(entry, args.tracker)
            systems = [*ours, "pycolmap"]
            runs: dict[str, list[dict[str, Any]]] = {system: [] for system in systems}
            for k in range(args.repeat):
                # Alternate the order of the systems, so drift in the machine's load is shared.
                for system in systems if k % 2 == 0 else systems[::-1]:
                    ws = args.work / f"{entry['name']}-{setting}-{system}"
                    print(f"{entry['name']} {setting} {system} #{k + 1}", file=sys.stderr,
                          flush=True)
                    run = run_system(system, entry, setting, ws, args.timeout,
                                     ours.get(system))
                    if "error" not in run:
                        run["accuracy"] = accuracy(Path(run["model"]), entry)
                        # under --work, so that the results name no folder of this machine
                        run["model"] = str(Path(run["model"]).relative_to(args.work))
                    runs[system].append(run)
            row: dict[str, Any] = {"dataset": entry["name"], "setting": setting,
                                   **{system: summarise(runs[system]) for system in systems},
                                   "runs": runs, "ratios": {}}
            for system in ours:
                if "error" not in row[system] and "error" not in row["pycolmap"]:
                    row["ratios"][system] = row[system]["wall_s"] / row["pycolmap"]["wall_s"]
            results.append(row)
            _write(args.output, results, args)
    print(markdown(results))
    return 0


def _write(output: Path, results: list[dict[str, Any]], args: argparse.Namespace) -> None:
    import pycolmap

    output.mkdir(parents=True, exist_ok=True)
    machine = {"date": time.strftime("%Y-%m-%d"), "platform": platform.platform(),
               "python": platform.python_version(), "cpus": _cpu_count(),
               "pycolmap": pycolmap.__version__, "repeat": args.repeat}
    (output / "results.json").write_text(json.dumps({"machine": machine, "results": results},
                                                    indent=1, default=str))
    (output / "results.md").write_text(
        f"Measured {machine['date']} on {machine['platform']}, {machine['cpus']} cores, "
        f"pycolmap {machine['pycolmap']}, median of {args.repeat} alternating repeats "
        f"(`python scripts/bench.py --repeat {args.repeat}`).\n\n{markdown(results)}\n")


def _cpu_count() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


if __name__ == "__main__":
    sys.exit(main())
