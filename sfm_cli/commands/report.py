"""`sfm report`: one self-contained HTML page (``WS/report.html``) describing a reconstruction.

    report.run(ws)                       # the final model -> WS/report.html
    report.run(ws, model=Path("m"), output=Path("r.html"))

The figures are PNGs made with matplotlib (Agg) and embedded as base64 data URIs, so the page
opens in any browser without a server and can be mailed: a top and a side view of the cameras
(as frusta) and points, the reprojection-error and track-length histograms, the observations
per image, and, where ``WS/evaluation.json`` or ``WS/compare.json`` exist, per-image rotation
and centre errors. Tables: a summary of the model and the wall time of each stage report.

The camera frusta and the viewing frame come from ``sfm_cli.scene.view_geometry``, as in
``sfm view``.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..io.files import atomic_path
from ..scene.reconstruction import Reconstruction
from ..scene.statistics import mean_reprojection_error, observation_errors
from ..scene.view_geometry import camera_frusta, view_basis
from ..stages.registry import STAGES
from ..workspace import Workspace

MAX_FIGURE_POINTS = 50_000
# Our stages in pipeline order (``run`` is their sum and ``reference`` is pycolmap's).
PIPELINE_STAGES = tuple(stage.report for stage in STAGES)


# --- reading the workspace defensively ----------------------------------------------------
def _read_json(path: Path) -> dict[str, Any] | None:
    """A JSON object, or None if the file is absent, unreadable or not an object."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def stage_times(ws: Workspace) -> list[tuple[str, float]]:
    """(stage, seconds) per report of WS/reports: our stages in order, then the others."""
    times = {}
    for path in sorted(ws.reports_dir.glob("*.json")) if ws.reports_dir.is_dir() else []:
        data = _read_json(path)
        timings = data.get("timings") if data else None
        if isinstance(timings, Mapping):
            times[path.stem] = sum(float(v) for v in timings.values()
                                   if isinstance(v, int | float) and not isinstance(v, bool))
    order = [s for s in PIPELINE_STAGES if s in times]
    return [(s, times[s]) for s in order + sorted(set(times) - set(order))]


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value)


def _pick(record: Mapping[str, Any], words: tuple[str, ...], avoid: tuple[str, ...] = ()
          ) -> float | None:
    """The first numeric field whose key contains one of ``words`` and none of ``avoid``."""
    for word in words:
        for key, value in record.items():
            low = str(key).lower()
            if word in low and not any(a in low for a in avoid) and _number(value) is not None:
                return _number(value)
    return None


def _per_image_errors(per_image: Any) -> dict[str, tuple[float | None, float | None]]:
    """``{name: (rotation deg, centre error)}`` of a mapping ``{name: {...}}`` or of a list of
    records naming their image; fields that are absent are None."""
    if isinstance(per_image, Mapping):
        items = [(str(k), v) for k, v in per_image.items()]
    elif isinstance(per_image, list):
        items = []
        for rec in per_image:
            if isinstance(rec, Mapping):
                name = next((rec[k] for k in ("name", "image", "image_name") if k in rec), None)
                items.append((str(name if name is not None else len(items)), rec))
    else:
        return {}
    out = {}
    for name, rec in items:
        if not isinstance(rec, Mapping):
            continue
        rot = _pick(rec, ("rotation", "rot"))
        ctr = _pick(rec, ("center", "centre"), avoid=("rel", "norm", "frac"))
        if ctr is None:
            ctr = _pick(rec, ("center", "centre"))
        if rot is not None or ctr is not None:
            out[name] = (rot, ctr)
    return out


def error_series(data: Mapping[str, Any] | None, default_label: str
                 ) -> dict[str, dict[str, tuple[float | None, float | None]]]:
    """Per-image errors of every ``per_image`` in a result: at the top level (``default_label``)
    and one level down (labelled by its key, e.g. ``{"ours": {...}, "reference": {...}}``)."""
    series: dict[str, dict[str, tuple[float | None, float | None]]] = {}
    if not data:
        return series
    if "per_image" in data:
        errors = _per_image_errors(data["per_image"])
        if errors:
            series[default_label] = errors
    for key, value in data.items():
        if isinstance(value, Mapping) and "per_image" in value:
            errors = _per_image_errors(value["per_image"])
            if errors:
                series[str(key)] = errors
    return series


# --- figures --------------------------------------------------------------------------------
def _png(fig: Any) -> str:
    """The figure as a base64 PNG data URI (the figure is closed)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _views(rec: Reconstruction, rng: np.random.Generator) -> str:
    """Top view (looking down the up axis) and side view of points and camera frusta."""
    import matplotlib.pyplot as plt

    basis = view_basis(rec)
    _, centers, corners = camera_frusta(rec)
    sel = np.arange(rec.num_points)
    if len(sel) > MAX_FIGURE_POINTS:
        sel = np.sort(rng.choice(len(sel), MAX_FIGURE_POINTS, replace=False))
    xyz, rgb = rec.xyz[sel] @ basis.T, rec.rgb[sel] / 255.0
    c, k = centers @ basis.T, corners @ basis.T
    size = float(np.clip(20_000 / max(len(sel), 1), 0.5, 4.0))  # marker area, pt^2
    fig, axes = plt.subplots(1, 2, figsize=(14, 6.5))
    for ax, (a, b), title, ylabel in (
            (axes[0], (0, 1), "top view (looking down)", "horizontal axis 2"),
            (axes[1], (0, 2), "side view", "up")):
        ax.scatter(xyz[:, a], xyz[:, b], c=rgb, s=size, linewidths=0, rasterized=True)
        for ci, ki in zip(c, k):
            for j in range(4):
                ax.plot([ci[a], ki[j, a]], [ci[b], ki[j, b]], color="crimson", lw=0.8)
            ring = np.r_[ki, ki[:1]]
            ax.plot(ring[:, a], ring[:, b], color="crimson", lw=0.8)
        ax.scatter(c[:, a], c[:, b], color="crimson", s=8, zorder=3, label="cameras")
        # Robust limits: the 1-99 % box of the points, widened to hold every camera.
        pts, cams = xyz[:, [a, b]], np.r_[c[:, [a, b]], k[:, :, [a, b]].reshape(-1, 2)]
        box = [np.percentile(pts, [1, 99], axis=0)] if len(pts) > 10 else \
            [np.array([pts.min(axis=0), pts.max(axis=0)])] if len(pts) else []
        box += [np.array([cams.min(axis=0), cams.max(axis=0)])] if len(cams) else []
        box = np.concatenate(box) if box else np.array([[-1.0, -1.0], [1.0, 1.0]])
        lo, hi = box.min(axis=0), box.max(axis=0)
        pad = 0.05 * float(np.max(hi - lo)) or 1.0
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_aspect("equal", adjustable="box")
        ax.set_title(title)
        ax.set_xlabel("horizontal axis 1 (model units)")
        ax.set_ylabel(f"{ylabel} (model units)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    shown = f"{len(sel):,} of {rec.num_points:,} points" if len(sel) < rec.num_points else \
        f"{rec.num_points:,} points"
    fig.suptitle(f"{len(rec.images)} cameras, {shown}")
    return _png(fig)


def _histogram(values: np.ndarray, title: str, xlabel: str, integer: bool = False) -> str:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    if len(values):
        if integer:
            bins = np.arange(values.min(), values.max() + 2) - 0.5
        else:
            bins = np.linspace(0, max(float(np.percentile(values, 99.5)), 1e-9), 60)
        ax.hist(np.clip(values, bins[0], bins[-1]), bins=bins, color="steelblue")
        ax.axvline(float(np.mean(values)), color="crimson", ls="--",
                   label=f"mean {np.mean(values):.3g}")
        ax.axvline(float(np.median(values)), color="orange", ls=":",
                   label=f"median {np.median(values):.3g}")
        ax.legend()
    else:
        ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("count")
    ax.grid(alpha=0.3)
    return _png(fig)


def _bars(names: list[str], groups: dict[str, list[float]], title: str, ylabel: str,
          ax: Any = None, legend: bool = False) -> Any:
    """Grouped bars, one group per image; NaN values leave a gap."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(min(max(6.0, 0.3 * len(names) + 2), 24), 4))
    x = np.arange(len(names))
    width = 0.8 / max(len(groups), 1)
    for i, (label, values) in enumerate(groups.items()):
        ax.bar(x + (i - (len(groups) - 1) / 2) * width, values, width, label=label)
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=90, fontsize=7 if len(names) > 30 else 9)
    if len(names) > 120:
        ax.set_xticks([])
    ax.set_title(title)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, axis="y")
    if legend or len(groups) > 1:
        ax.legend()
    return ax


def _observation_counts(rec: Reconstruction) -> str:
    images = sorted(rec.images.values(), key=lambda im: im.name)
    counts = np.bincount(rec.obs_image, minlength=max(rec.images, default=0) + 1) \
        if rec.num_observations else np.zeros(max(rec.images, default=0) + 1, int)
    ax = _bars([im.name for im in images], {"observations": [counts[im.image_id] for im in images]},
               "observations per image", "3D points observed")
    return _png(ax.figure)


def _error_bars(series: dict[str, dict[str, tuple[float | None, float | None]]],
                title: str, kind: str, unit: str) -> str:
    """Two panels (rotation, centre) of grouped per-image bars, one colour per series."""
    import matplotlib.pyplot as plt

    names = sorted(set().union(*series.values()))
    fig, axes = plt.subplots(2, 1, figsize=(min(max(7.0, 0.3 * len(names) + 2), 24), 8),
                             sharex=True)

    def values(errors: dict[str, tuple[float | None, float | None]], i: int) -> list[float]:
        out = []
        for n in names:
            v = errors.get(n, (None, None))[i]
            out.append(v if v is not None and math.isfinite(v) else math.nan)
        return out

    for i, (ax, what, ylabel) in enumerate(((axes[0], f"rotation {kind}", "degrees"),
                                            (axes[1], f"camera-centre {kind}", unit))):
        _bars(names, {label: values(errors, i) for label, errors in series.items()},
              what, ylabel, ax=ax, legend=True)
    fig.suptitle(title)
    return _png(fig)


# --- the page -------------------------------------------------------------------------------
_CSS = """body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;
color:#222}h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:.3em .8em;text-align:left}
td.n{text-align:right;font-variant-numeric:tabular-nums}img{max-width:100%}
figure{margin:1em 0}figcaption{color:#555;font-size:.9em}.muted{color:#777}"""


def _table(rows: list[tuple[str, str]], head: tuple[str, str] | None = None) -> str:
    th = f"<tr><th>{html.escape(head[0])}</th><th>{html.escape(head[1])}</th></tr>" \
        if head else ""
    body = "".join(f"<tr><th>{html.escape(a)}</th><td class=n>{html.escape(b)}</td></tr>"
                   for a, b in rows)
    return f"<table>{th}{body}</table>"


def _figure(fig_id: str, uri: str, caption: str) -> str:
    return (f'<figure id="{fig_id}"><img src="{uri}" alt="{html.escape(caption)}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _summary(ws: Workspace, model: Path, rec: Reconstruction) -> str:
    """The table of counts, mean errors and cameras."""
    total = None
    if ws.features_path.exists():
        from ..io.features import read_image_names

        total = len(read_image_names(ws.features_path))
    error = mean_reprojection_error(rec)
    rows = [("model", str(model)),
            ("images registered", f"{len(rec.images)}" + (f" / {total}" if total else "")),
            ("points", f"{rec.num_points:,}"), ("observations", f"{rec.num_observations:,}"),
            ("mean track length", f"{rec.mean_track_length():.2f}"),
            ("mean reprojection error", f"{error:.3f} px" if math.isfinite(error) else "n/a")]
    rows += [(f"camera {cam.camera_id}", f"{cam.model} {cam.width}x{cam.height} "
              + ", ".join(f"{p:.6g}" for p in cam.params)) for cam in rec.cameras.values()]
    return f'<h2 id="summary">Summary</h2>{_table(rows)}'


def _stage_times(ws: Workspace) -> str:
    """The table of each stage report's wall time; empty without reports."""
    times = stage_times(ws)
    if not times:
        return ""
    ours = [(s, t) for s, t in times if s in PIPELINE_STAGES]
    rows = [(s, f"{t:.2f} s") for s, t in times]
    if ours:
        rows.append(("total of our stages", f"{sum(t for _, t in ours):.2f} s"))
    return (f'<h2 id="stage-times">Stage times</h2>{_table(rows, ("stage", "time"))}'
            "<p class=muted>Sum of the <code>timings</code> of each "
            "<code>reports/&lt;stage&gt;.json</code>; <code>run</code> is the sum of "
            "the stages it ran.</p>")


def _model_figures(rec: Reconstruction, errors: np.ndarray, finite: np.ndarray) -> str:
    """The views of cameras and points, then the error, track-length and observation plots."""
    rng = np.random.default_rng(0)
    views = '<h2 id="views">Cameras and points</h2>' + _figure(
        "fig-views", _views(rec, rng),
        "Cameras as frusta (red) and points in their colours; 'up' is the mean image-up "
        "direction of the cameras.")
    return views + '<h2 id="statistics">Statistics</h2>' + _figure(
        "fig-reprojection-errors",
        _histogram(finite, "reprojection error per observation", "pixels"),
        f"{len(finite):,} observations ({len(errors) - len(finite)} behind their camera); "
        "the last bin holds everything above the 99.5th percentile.") \
        + _figure("fig-track-lengths",
                  _histogram(rec.track_lengths(), "track length per point",
                             "images observing the point", integer=True),
                  f"{rec.num_points:,} points") \
        + _figure("fig-observations", _observation_counts(rec),
                  "3D points observed by each registered image")


def _accuracy_figures(ws: Workspace) -> list[str]:
    """Per-image error bars of ``evaluation.json`` and ``compare.json``, where they exist."""
    figures = []
    for path, label, title, kind, unit in (
            (ws.evaluation_path, "ours", "errors against the ground truth", "error",
             "ground-truth units"),
            (ws.compare_path, "ours vs reference", "differences from the reference",
             "difference", "reference units")):
        series = error_series(_read_json(path), label)
        if series:
            figures.append(_figure(f"fig-{path.stem}-errors",
                                   _error_bars(series, title, kind, unit),
                                   f"per-image {title} ({path.name}, after similarity "
                                   "alignment)"))
    return figures


def _page(ws: Workspace, model: Path, sections: list[str]) -> str:
    return (f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8>"
            f"<title>sfm report: {html.escape(str(ws.root))}</title><style>{_CSS}</style></head>"
            f"<body><h1>sfm report: {html.escape(str(ws.root))}</h1>"
            f"<p class=muted>written {time.strftime('%Y-%m-%d %H:%M:%S')} from "
            f"<code>{html.escape(str(model))}</code></p>" + "".join(sections)
            + "</body></html>\n")


def run(ws: Workspace, model: Path | None = None, output: Path | None = None) -> dict[str, Any]:
    """Write the HTML report of ``model`` (default: the final model) to ``output``
    (default ``WS/report.html``); returns counts for the CLI summary."""
    import matplotlib

    matplotlib.use("Agg")

    from ..io.colmap_model import read_model

    model = ws.final_model(model)
    output = Path(output) if output is not None else ws.report_html_path
    rec = read_model(model)
    errors = observation_errors(rec)
    finite = errors[np.isfinite(errors)]
    sections = [_summary(ws, model, rec), _stage_times(ws),
                _model_figures(rec, errors, finite)]
    accuracy = _accuracy_figures(ws)
    if accuracy:
        sections.append('<h2 id="per-image-errors">Per-image errors</h2>' + "".join(accuracy))
    with atomic_path(output) as tmp:
        tmp.write_text(_page(ws, model, sections), encoding="utf-8")
    return {"counts": {"figures": 3 + len(accuracy), "images": len(rec.images),
                       "points": rec.num_points, "report": str(output)}}
