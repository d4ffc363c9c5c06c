"""`sfm info`: a summary table of a model and of the time each stage took.

    rows = run(ws)              # [("images registered", "16 / 16"), ("camera 1", ...), ...]
    print_table(rows, Console())
"""

from __future__ import annotations

from pathlib import Path

from rich.console import Console
from rich.table import Table

from ..io.colmap_model import read_model
from ..io.features import read_image_names
from ..scene.statistics import mean_reprojection_error
from ..stages.registry import STAGES
from ..workspace import Workspace


def run(ws: Workspace, model: Path | None = None) -> tuple[Path, list[tuple[str, str]]]:
    """The model's folder and the rows of its table (the final model unless ``model``)."""
    path = ws.final_model(model)
    rec = read_model(path)
    total = len(read_image_names(ws.features_path)) if ws.features_path.exists() else None
    rows = [("images registered", f"{len(rec.images)}" + (f" / {total}" if total else ""))]
    rows += [(f"camera {cam.camera_id}", f"{cam.model} {cam.width}x{cam.height} "
              + ", ".join(f"{p:.6g}" for p in cam.params)) for cam in rec.cameras.values()]
    rows += [("points", f"{rec.num_points:,}"),
             ("observations", f"{rec.num_observations:,}"),
             ("mean track length", f"{rec.mean_track_length():.2f}"),
             ("mean reprojection error", f"{mean_reprojection_error(rec):.3f} px")]
    for stage in STAGES:
        report = ws.read_report(stage.report)
        if report:
            rows.append((f"time: {stage.report}",
                         f"{sum(report.get('timings', {}).values()):.2f} s"))
    return path, rows


def print_table(result: tuple[Path, list[tuple[str, str]]], console: Console) -> None:
    path, rows = result
    table = Table(title=f"model {path}", show_header=False, title_justify="left")
    table.add_column("what", style="cyan")
    table.add_column("value", justify="right")
    for row in rows:
        table.add_row(*row)
    console.print(table)
