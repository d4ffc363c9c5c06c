"""Accuracy of a model against ground truth: ``sfm evaluate``.

    sfm evaluate -w WS --gt PATH [--gt-format auto|colmap|strecha|middlebury|bundler|kitti|tum]
                 [--model PATH] [--output FILE] [--json]

    result = run(ws, Path("data/gt"), "auto")          # WS/sparse/0 by default
    result["rotation_error_deg"]["median"], result["auc"]["3"]

Registered / total ground-truth images; after a robust similarity alignment of the camera
centres (``sfm_cli.evaluation.metrics.evaluate_poses``), rotation and camera-centre errors (median,
mean, max and per image, centres in ground-truth units), the trajectory error (the RMS of the
centre errors, absolute and relative to the length of the ground-truth path) and the
relative-pose AUC at 1, 3, 5 and 10 degrees (unregistered images count as failures).
``--model`` evaluates any model, e.g. the reference ``WS/reference/sparse/0``, with the same
code. Writes ``WS/evaluation.json``
(or ``--output``; non-finite numbers as null). A ground truth that names images the workspace
does not have (not in ``features.h5``, or not in the model when there is none) is an error.
A TUM trajectory names no image: each image of the workspace takes the pose nearest its time
(``image_times``) within 0.02 s, as TUM's associate.py pairs them. A KITTI poses file with no
images beside it (KITTI's own ``poses/00.txt``) is named by the workspace's images: line k is
frame k where the names are frame numbers (``readers.kitti_lines``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from ..errors import SfmError
from ..evaluation.metrics import AUC_THRESHOLDS, evaluate_poses
from ..evaluation.readers import GT_FORMATS, detect_gt_format, read_gt
from ..io.colmap_model import read_model
from ..io.files import write_json
from ..io.trajectory import TIMES_FILE, frame_times
from ..workspace import Workspace

FORMATS = ("auto", *GT_FORMATS)


def run(ws: Workspace, gt: Path, fmt: str = "auto", model: Path | None = None,
        output: Path | None = None) -> dict[str, Any]:
    """Evaluate ``model`` (default ``WS/sparse/0``) against ``gt``; writes the JSON result."""
    if fmt not in FORMATS:
        raise SfmError(f"unknown ground-truth format {fmt!r}: the formats are "
                       f"{', '.join(FORMATS)}")
    gt = Path(gt)
    if not gt.exists():
        raise SfmError(f"ground truth {gt} does not exist")
    fmt = detect_gt_format(gt) if fmt == "auto" else fmt
    model_path = Path(model) if model is not None else ws.sparse_dir(0)
    if not model_path.is_dir():
        hint = "" if model is not None else f": run `sfm run IMAGES -w {ws.root}` first"
        raise SfmError(f"{model_path} does not exist{hint}")
    rec = read_model(model_path)
    est = {im.name: (im.R, im.t) for im in rec.images.values()}
    names = workspace_images(ws, est)
    times = image_times(ws, names)[0] if fmt == "tum" else None
    truth = read_gt(gt, fmt, times, names)
    known = set(names)
    where = ws.features_path if ws.features_path.exists() else model_path
    missing = sorted(set(truth) - known)
    if missing:
        raise SfmError(f"the ground truth {gt} names {len(missing)} image(s) that are not in "
                       f"{where}: {', '.join(missing[:20])}" + (" ..." if len(missing) > 20
                                                                else ""))
    res = evaluate_poses(est, truth)
    result = {"model": str(model_path), "gt": str(gt), "gt_format": fmt,
              "unregistered": sorted(set(truth) - set(est)), **res,
              "auc": {str(t): v for t, v in res["auc"].items()}}
    result["output"] = str(Path(output) if output is not None else ws.evaluation_path)
    write_json(Path(result["output"]), result)
    return result


def workspace_images(ws: Workspace, model_names: Iterable[str] = ()) -> list[str]:
    """The images of the workspace, sorted: those of features.h5 and the frames `sfm track`
    read (keyframes or not); where there is no features.h5, ``model_names``."""
    if not ws.features_path.exists():
        return sorted(model_names)
    from ..io.features import read_image_names

    return sorted(set(read_image_names(ws.features_path)) | _tracked_frames(ws))


def image_times(ws: Workspace, names: list[str], fps: float | None = None
                ) -> tuple[dict[str, float], str]:
    """Per image of the workspace (``names``: ``workspace_images``), its time in seconds,
    and the rule: the presentation times that `sfm frames` (or `sfm run VIDEO`) recorded
    beside the frames (``TIMES_FILE``); else, or with ``fps``, ``io.trajectory.frame_times``
    (the recorded frame rate by default)."""
    recorded, path = _recorded_times(ws)
    times = recorded.get("times") or {}
    if fps is None and names and all(n in times for n in names):
        return {n: float(times[n]) for n in names}, f"the video's times ({path})"
    if fps is None:
        fps = recorded.get("fps") or None
    values, rule = frame_times(names, fps)
    return dict(zip(names, values.tolist())), rule if fps is None else f"{rule} ({fps:g})"


def _recorded_times(ws: Workspace) -> tuple[dict[str, Any], Path | None]:
    """The ``TIMES_FILE`` beside the images `sfm track` or `sfm detect` read, and its path;
    for ``ws.frames_dir`` written before there was one, the frame rate of its report;
    ({}, None) where there is neither (or it does not parse)."""
    try:
        folders = [Path(f) for f in ((ws.read_report(s) or {}).get("images_dir")
                                     for s in ("track", "detect")) if f]
        for folder in folders:
            if (folder / TIMES_FILE).is_file():
                data = json.loads((folder / TIMES_FILE).read_text())
                return (data if isinstance(data, dict) else {}), folder / TIMES_FILE
        if ws.frames_dir.is_dir() and any(f.resolve() == ws.frames_dir.resolve()
                                          for f in folders):
            video = (ws.read_report("frames") or {}).get("video_info", {})
            return {"fps": video.get("fps")}, ws.report_path("frames")
    except (SfmError, OSError, ValueError):
        pass
    return {}, None


def _tracked_frames(ws: Workspace) -> set[str]:
    """The frames `sfm track` read, keyframes or not, when it made the workspace's
    features.h5 (only keyframes are in it; the others are unregistered, not unknown)."""
    from ..io.features import FeatureFile

    try:
        report = ws.read_report("track") or {}
        with FeatureFile(ws.features_path) as ff:
            made_by_track = bool(report) and report.get("features_hash") == ff.features_hash
    except SfmError:
        return set()
    return set(report.get("frames", [])) if made_by_track else set()


def print_table(result: dict[str, Any], console: Console) -> None:
    def f(v: float, spec: str) -> str:
        return "-" if v is None or not math.isfinite(v) else format(v, spec)

    table = Table(title=f"{result['model']} against {result['gt']} ({result['gt_format']})",
                  title_justify="left")
    for col in ("", "median", "mean", "max"):
        table.add_column(col, justify="left" if not col else "right",
                         style="cyan" if not col else None)
    table.add_row("registered", f"{result['num_registered']} / {result['num_gt']}", "", "")
    table.add_row("alignment inliers", str(result["num_inliers"]), "", "")
    for key, label, spec in (("rotation_error_deg", "rotation error (deg)", ".4f"),
                             ("center_error", "centre error (gt units)", ".4g")):
        table.add_row(label, *(f(result[key][s], spec) for s in ("median", "mean", "max")))
    traj = result.get("trajectory_error", {})
    if traj.get("rmse") is not None and math.isfinite(traj["rmse"]):
        table.add_row("trajectory error (gt units)", f"rmse {traj['rmse']:.4g}",
                      f"{100 * traj['relative_to_path_length']:.3g} % of the path", "")
    table.add_row("AUC @ " + " / ".join(f"{t}" for t in AUC_THRESHOLDS) + " deg",
                  " / ".join(f"{result['auc'][str(t)]:.1f}" for t in AUC_THRESHOLDS), "", "")
    if result["unregistered"]:
        table.add_row("unregistered", ", ".join(result["unregistered"][:6])
                      + (" ..." if len(result["unregistered"]) > 6 else ""), "", "")
    console.print(table)
    per = Table(title="per image", title_justify="left")
    for col in ("image", "rotation error (deg)", "centre error"):
        per.add_column(col, justify="left" if col == "image" else "right")
    for name, e in result["per_image"].items():
        per.add_row(name, f"{e['rotation_error_deg']:.4f}", f"{e['center_error']:.4g}")
    console.print(per)
