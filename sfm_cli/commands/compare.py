"""Our final model side by side with the reference (pycolmap's, or any COLMAP model).

    sfm compare -w WS [--reference MODEL]

    result = run(ws, None)           # WS/sparse/0 against WS/reference/sparse/0
    result["alignment"]["inliers"], result["per_image"]["view03.jpg"]["rotation_diff_deg"]
    print_tables(result, Console())

Our camera centres are aligned to the reference's by a robust similarity (RANSAC + Umeyama,
``sfm_cli.geometry.similarity.robust_align``) on the images both registered. Per image: the
rotation difference (deg) and the camera-centre difference, in the reference's units and
relative to the scene size (the median distance of the reference's centres to their
centroid). Counts and statistics come from the models themselves (the same code for both);
wall times from ``WS/reports/<stage>.json`` and ``WS/reports/reference.json``. Writes
``WS/compare.json`` (non-finite numbers as null).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from ..errors import SfmError
from ..evaluation.metrics import error_statistics
from ..geometry.rotation import rotation_angle_deg
from ..geometry.similarity import robust_align
from ..io.colmap_model import read_model
from ..io.files import write_json
from ..scene.reconstruction import Reconstruction
from ..scene.statistics import mean_reprojection_error
from ..stages.registry import PHASES, STAGES
from ..workspace import Workspace
from .reference import STAGE as REFERENCE_STAGE

OUR_STAGES = tuple(stage.report for stage in STAGES)
# Rows of the time table: (label, our stages, the reference's stages).
TIME_ROWS = (("features", PHASES["features"], ("extraction",)),
             ("matching", PHASES["matching"], ("matching",)),
             ("mapping", PHASES["mapping"], ("mapping",)))


def model_summary(rec: Reconstruction) -> dict[str, Any]:
    return {"images_registered": len(rec.images), "points": rec.num_points,
            "observations": rec.num_observations, "mean_track_length": rec.mean_track_length(),
            "mean_reprojection_error": mean_reprojection_error(rec)}


def _seconds(report: dict[str, Any] | None) -> float | None:
    if not report:
        return None
    return float(report.get("seconds_total") or sum(report.get("timings", {}).values()))


def our_timings(ws: Workspace) -> dict[str, float]:
    times = {s: _seconds(ws.read_report(s)) for s in OUR_STAGES}
    return {s: t for s, t in times.items() if t is not None}


def differences(ours: Reconstruction, ref: Reconstruction) -> dict[str, Any]:
    """Alignment of our centres onto the reference's, and the per-image differences."""
    mine = {im.name: im for im in ours.images.values()}
    theirs = {im.name: im for im in ref.images.values()}
    common = sorted(set(mine) & set(theirs))
    c_ref = np.array([im.center for im in theirs.values()]).reshape(-1, 3)
    scene = float(np.median(np.linalg.norm(c_ref - c_ref.mean(0), axis=1))) if len(c_ref) \
        else math.nan
    out: dict[str, Any] = {
        "scene_size": scene, "common_images": len(common),
        "only_ours": sorted(set(mine) - set(theirs)),
        "only_reference": sorted(set(theirs) - set(mine)),
        "alignment": {"common_images": len(common), "inliers": 0, "scale": math.nan},
        "per_image": {}, "rotation_diff_deg": error_statistics(np.zeros(0)),
        "center_diff": error_statistics(np.zeros(0)),
        "center_diff_relative": error_statistics(np.zeros(0)),
    }
    if len(common) < 3:  # a similarity needs three centres
        return out
    R_o = np.stack([mine[n].R for n in common])
    R_r = np.stack([theirs[n].R for n in common])
    C_o = np.stack([mine[n].center for n in common])
    C_r = np.stack([theirs[n].center for n in common])
    s, Ra, ta, inl = robust_align(C_o, C_r)
    d_center = np.linalg.norm(s * C_o @ Ra.T + ta - C_r, axis=1)
    d_rot = rotation_angle_deg(R_o @ Ra.T, R_r)
    rel = d_center / scene if scene > 0 else np.full(len(common), math.nan)
    out["alignment"] = {"common_images": len(common), "inliers": int(inl.sum()), "scale": s,
                        "rotation": Ra, "translation": ta}
    out["per_image"] = {n: {"rotation_diff_deg": float(r), "center_diff": float(c),
                            "center_diff_relative": float(q), "inlier": bool(i)}
                        for n, r, c, q, i in zip(common, d_rot, d_center, rel, inl)}
    out.update(rotation_diff_deg=error_statistics(d_rot), center_diff=error_statistics(d_center),
               center_diff_relative=error_statistics(rel))
    return out


def run(ws: Workspace, reference: Path | None = None) -> dict[str, Any]:
    """Compare ``WS/sparse/0`` with the reference model; writes and returns ``compare.json``."""
    ours_path = ws.sparse_dir(0)
    if not ours_path.is_dir():
        raise SfmError(f"{ours_path} does not exist: run `sfm run IMAGES -w {ws.root}` first")
    ref_path = Path(reference) if reference is not None else ws.reference_model_dir
    if not ref_path.is_dir():
        raise SfmError(f"{ref_path} does not exist: run `sfm reference IMAGES -w {ws.root}` "
                       "first, or pass --reference MODEL (any COLMAP model, text or binary)")
    ours, ref = read_model(ours_path), read_model(ref_path)
    ref_report = ws.read_report(REFERENCE_STAGE)
    same_ref = ref_report is not None and ref_path.resolve() == ws.reference_model_dir.resolve()
    ref_times = {k: float(v) for k, v in ref_report["timings"].items()} if same_ref else {}
    result = {
        "ours": {"model": str(ours_path), **model_summary(ours), "timings": our_timings(ws)},
        "reference": {"model": str(ref_path), **model_summary(ref), "timings": ref_times,
                      "mapper": ref_report.get("mapper") if same_ref else None},
        **differences(ours, ref),
    }
    for side in ("ours", "reference"):
        t = result[side]["timings"]
        result[side]["total_seconds"] = sum(t.values()) if t else math.nan
    write_json(ws.compare_path, result)
    return result


# --- printing --------------------------------------------------------------------------------
def _num(v: Any, spec: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def print_tables(result: dict[str, Any], console: Console) -> None:
    ours, ref = result["ours"], result["reference"]
    side = Table(title=f"ours ({ours['model']}) vs reference ({ref['model']})",
                 title_justify="left")
    for col, justify in (("", "left"), ("ours", "right"), ("reference", "right")):
        side.add_column(col, justify=justify, style="cyan" if not col else None)
    for key, label, spec in (("images_registered", "images registered", ","),
                             ("points", "points", ","), ("observations", "observations", ","),
                             ("mean_track_length", "mean track length", ".2f"),
                             ("mean_reprojection_error", "mean reprojection error (px)",
                              ".3f")):
        side.add_row(label, _num(ours[key], spec), _num(ref[key], spec))

    def secs(times: dict[str, float], stages: tuple[str, ...]) -> float | None:
        have = [times[s] for s in stages if s in times]
        return sum(have) if have else None

    for label, mine, theirs in TIME_ROWS:
        stages = mine[0] if len(mine) == 1 else f"{mine[0]}..{mine[-1]}"
        side.add_row(f"time: {label} ({stages} | {'+'.join(theirs)})",
                     _num(secs(ours["timings"], mine), ".2f") + " s",
                     _num(secs(ref["timings"], theirs), ".2f") + " s")
    side.add_row("time: total", _num(ours["total_seconds"], ".2f") + " s",
                 _num(ref["total_seconds"], ".2f") + " s")
    al = result["alignment"]
    side.add_row("alignment inliers", f"{al['inliers']} of {al['common_images']} common", "")
    side.add_row("scale (reference units per ours)", _num(al["scale"], ".6g"), "")
    console.print(side)

    per = Table(title=f"per image (scene size {_num(result['scene_size'], '.4g')} reference "
                      "units)", title_justify="left")
    for col in ("image", "rotation diff (deg)", "centre diff", "centre diff / scene", "inlier"):
        per.add_column(col, justify="left" if col == "image" else "right")
    for name, d in result["per_image"].items():
        per.add_row(name, f"{d['rotation_diff_deg']:.4f}", f"{d['center_diff']:.4g}",
                    _num(d["center_diff_relative"], ".3%"), "yes" if d["inlier"] else "no")
    for key, who in (("only_ours", "only ours"), ("only_reference", "only the reference")):
        for name in result[key]:
            per.add_row(name, "-", "-", "-", f"registered by {who}")
    rot, ctr = result["rotation_diff_deg"], result["center_diff_relative"]
    per.add_row("median / max", f"{_num(rot['median'], '.4f')} / {_num(rot['max'], '.4f')}",
                "", f"{_num(ctr['median'], '.3%')} / {_num(ctr['max'], '.3%')}", "",
                style="bold")
    console.print(per)
