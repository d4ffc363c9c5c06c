"""Accuracy of our pipeline and of pycolmap's against ground truth: the acceptance table.

    python scripts/accuracy.py                                  # every data set, both systems
    python scripts/accuracy.py --datasets sample_data middlebury-templeSparseRing --skip-ours
    python scripts/accuracy.py --json /tmp/accuracy.json

Per data set and camera setting it runs (a) ``sfm run IMAGES -w WORK/<run>/ours ...`` (the
model is ``ours/sparse/0``) and (b) pycolmap's SIFT, exhaustive matching and incremental
mapping through ``sfm_cli.reference`` (the code of ``sfm reference``) with the same camera
settings into ``WORK/<run>/ref`` (model ``ref/reference/sparse/0``, the largest),
times both, evaluates the poses with ``sfm_cli.evaluation`` and prints a markdown table.
Work folders are recreated on every run. A failing system is a row with its error, not a crash.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sfm_cli.evaluation import evaluate_poses, read_gt, read_k

ROOT = Path(__file__).resolve().parents[1]
DATASETS = ROOT.parent / "shared" / "datasets"


@dataclass
class Run:
    """One data set with one camera setting."""

    dataset: str
    setting: str
    images: Path
    gt: Path
    gt_format: str
    camera_model: str = "SIMPLE_RADIAL"
    camera_params: str = ""  # COLMAP order, comma-separated; "" = self-calibration
    intrinsics: Path | None = None  # a K.txt for ours (pycolmap gets its params)
    gt_unit: tuple[str, float] = ("", 1.0)  # name and factor of the centre-error unit
    ours_args: list[str] = field(default_factory=list)

    @property
    def key(self) -> str:
        return f"{self.dataset}-{self.setting}".replace(" ", "_").replace("/", "_")


def pinhole_params(K: np.ndarray) -> str:
    return ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))


def k_file_run(dataset: str, folder: Path, gt: Path, fmt: str, unit: tuple[str, float]) -> Run:
    """A run with the known K of ``folder/K.txt`` (PINHOLE, fixed)."""
    k_txt = folder / "K.txt"
    return Run(dataset, "known K", folder / "images", gt, fmt, "PINHOLE",
               pinhole_params(read_k(k_txt)), k_txt, unit, ["--intrinsics", str(k_txt)])


def make_runs(data_root: Path) -> list[Run]:
    runs = [k_file_run("sample_data", ROOT / "sample_data", ROOT / "sample_data" / "gt",
                       "colmap", ("m", 1.0))]
    temple = data_root / "middlebury-templeSparseRing"
    par = temple / "templeSR_par.txt"
    if par.is_file():
        K = next(iter(read_gt(par, "middlebury").values()))[0]
        params = pinhole_params(K)
        runs.append(Run(temple.name, "known K", temple / "images", par, "middlebury",
                        "PINHOLE", params, None, ("m", 1.0),
                        ["--camera-params", params, "--camera-model", "PINHOLE"]))
    mm = ("mm", 1000.0)
    for name in ("strecha-fountain-P11", "strecha-Herz-Jesus-P8", "strecha-entry-P10"):
        folder = data_root / name
        if (folder / "K.txt").is_file():
            runs.append(k_file_run(name, folder, folder / "gt", "strecha", mm))
    fountain = data_root / "strecha-fountain-P11"
    runs.append(Run(fountain.name, "self-calibrated", fountain / "images", fountain / "gt",
                    "strecha", gt_unit=mm))
    return runs


# --- the two systems ------------------------------------------------------------------------
def run_ours(run: Run, ws: Path, timeout: float) -> dict[str, Any]:
    """``sfm run`` by subprocess; returns poses, points, mean reprojection error."""
    from sfm_cli.io.colmap_model import read_model

    cmd = ["sfm", "run", str(run.images), "-w", str(ws), *run.ours_args, "--quiet"]
    if run.setting == "self-calibrated":
        cmd += ["--camera-model", run.camera_model]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        lines = (proc.stderr or proc.stdout).strip().splitlines() or ["(no output)"]
        raise RuntimeError(f"sfm run exited {proc.returncode}: {lines[-1]} (command: "
                           f"{' '.join(cmd)})")
    rec = read_model(ws / "sparse" / "0")
    lengths = rec.track_lengths()
    reproj = float(rec.errors @ lengths / lengths.sum()) if lengths.sum() else float("nan")
    return {"poses": {im.name: (im.R, im.t) for im in rec.images.values()},
            "points": rec.num_points, "reprojection_error": reproj, "command": " ".join(cmd)}


def run_pycolmap(run: Run, ws: Path, max_image_size: int) -> dict[str, Any]:
    """pycolmap's pipeline through ``sfm_cli.reference`` (as `sfm reference`), with our camera
    settings (one camera, known intrinsics fixed); the model is ``ws/reference/sparse/0``."""
    from sfm_cli import reference
    from sfm_cli.io.colmap_model import read_model
    from sfm_cli.options import default_options
    from sfm_cli.workspace import Workspace

    opts = default_options()
    opts["camera"].camera_model = run.camera_model
    opts["camera"].camera_params = run.camera_params
    opts["camera"].single_camera = True
    opts["detect"].max_image_size = max_image_size
    report = reference.run(Workspace(ws), run.images, opts)
    if report["failed"]:
        raise RuntimeError(report["message"])
    rec = read_model(reference.model_dir(Workspace(ws)))
    return {"poses": {im.name: (im.R, im.t) for im in rec.images.values()},
            "points": rec.num_points,
            "reprojection_error": report["counts"]["mean_reprojection_error"]}


# --- the table ------------------------------------------------------------------------------
def measure(run: Run, system: str, work: Path, args: argparse.Namespace) -> dict[str, Any]:
    row: dict[str, Any] = {"dataset": run.dataset, "setting": run.setting, "system": system}
    ws = work / run.key / ("ours" if system == "ours" else "ref")
    if ws.exists():
        shutil.rmtree(ws)
    ws.parent.mkdir(parents=True, exist_ok=True)
    if system != "ours":
        ws.mkdir()
    start = time.perf_counter()
    try:
        if not run.images.is_dir():
            raise RuntimeError(f"{run.images} does not exist")
        out = run_ours(run, ws, args.timeout) if system == "ours" else run_pycolmap(
            run, ws, args.max_image_size)
    except Exception as exc:  # a failure is a result, not a crash
        row.update(error=f"{type(exc).__name__}: {exc}", time_s=time.perf_counter() - start)
        if args.verbose:
            traceback.print_exc()
        return row
    row["time_s"] = time.perf_counter() - start
    gt = read_gt(run.gt, run.gt_format)
    res = evaluate_poses(out.pop("poses"), gt)
    row.update(out, evaluation=res, unit=run.gt_unit[0], unit_factor=run.gt_unit[1])
    return row


def fmt(v: float | None, digits: int = 2, spec: str = "f") -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v:.{digits}{spec}}"


def table(rows: list[dict[str, Any]]) -> str:
    head = ["data set", "setting", "system", "registered", "median rot err (deg)",
            "median centre err", "AUC@3", "mean reproj err (px)", "points", "time (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["dataset"], r["setting"], r["system"]]
        if "error" in r:
            cells += [f"FAILED: {r['error']}"[:160].replace("|", "/")] + [""] * 5
        else:
            e = r["evaluation"]
            centre = e["center_error"]["median"] * r["unit_factor"]
            cells += [f"{e['num_registered']}/{e['num_gt']}",
                      fmt(e["rotation_error_deg"]["median"], 3),
                      f"{fmt(centre, 3, 'g')} {r['unit']}".strip(), fmt(e["auc"][3], 1),
                      fmt(r["reprojection_error"], 3), str(r["points"])]
        cells.append(fmt(r["time_s"], 1))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--datasets", nargs="+", metavar="NAME",
                        help="data set names (folder names, or sample_data); default: all")
    parser.add_argument("--work", type=Path, default=Path("/tmp/sfm-accuracy"))
    parser.add_argument("--data-root", type=Path, default=DATASETS)
    parser.add_argument("--skip-reference", action="store_true", help="do not run pycolmap")
    parser.add_argument("--skip-ours", action="store_true", help="do not run `sfm run`")
    parser.add_argument("--json", type=Path, help="write every row (with per-image errors)")
    parser.add_argument("--max-image-size", type=int, default=3200,
                        help="pycolmap's SIFT image size limit (ours: its own default 3200)")
    parser.add_argument("--timeout", type=float, default=3600, help="seconds per `sfm run`")
    parser.add_argument("--verbose", action="store_true", help="print tracebacks of failures")
    args = parser.parse_args()

    runs = make_runs(args.data_root)
    if args.datasets:
        unknown = set(args.datasets) - {r.dataset for r in runs}
        if unknown:
            parser.error(f"unknown data sets {sorted(unknown)}; known: "
                         f"{sorted({r.dataset for r in runs})}")
        runs = [r for r in runs if r.dataset in args.datasets]
    systems = [s for s, skip in (("ours", args.skip_ours), ("pycolmap", args.skip_reference))
               if not skip]
    rows = []
    for run in runs:
        for system in systems:
            print(f"{run.dataset} ({run.setting}): {system} ...", file=sys.stderr, flush=True)
            rows.append(measure(run, system, args.work, args))
            if args.json:
                args.json.write_text(json.dumps(rows, indent=1, default=float))
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
