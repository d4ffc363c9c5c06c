"""`sfm export`: the final model in another format.

    run(ws, None, "colmap-text", Path("ws/text"))   # or "colmap-bin", "ply"
"""

from __future__ import annotations

from pathlib import Path

from ..errors import SfmError
from ..io.colmap_model import read_model, write_model
from ..io.ply import write_ply
from ..workspace import Workspace


def run(ws: Workspace, model: Path | None, format: str, output: Path) -> None:
    """Write the model (the final one unless ``model``) at ``output`` in ``format``."""
    rec = read_model(ws.final_model(model))
    if format == "ply":
        write_ply(output, rec.xyz, rec.rgb)
    elif format in ("colmap-text", "colmap-bin"):
        write_model(rec, output, text=format == "colmap-text")
    else:
        raise SfmError(f"unknown format {format!r}: colmap-text, colmap-bin or ply")
