"""What every stage shares: the context it runs in and the timer of its parts.

    def run(ws: Workspace, opts: Options, ctx: StageContext = DEFAULT_CONTEXT) -> dict:
        timer = Timer()
        with timer("load"):
            ...
        return {"timings": timer.seconds, "counts": {...}, ...}
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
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


DEFAULT_CONTEXT = StageContext()  # the workspace's own paths, binary models, no progress


class Timer:
    """Collects wall times of the named parts of a stage: ``with timer("match"): ...``."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, part: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[part] = self.seconds.get(part, 0.0) + time.perf_counter() - start
