"""`sfm report` (a self-contained HTML page with PNG figures) and `sfm view` without a display."""

import base64
import io
import json
import os
import re

import matplotlib.image
import numpy as np
import pytest
from conftest import copy_workspace, sfm

from sfm_cli.commands.report import error_series
from sfm_cli.io.colmap_model import read_model
from sfm_cli.scene.view_geometry import camera_frusta, up_axis, view_basis

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SECTIONS = ["summary", "stage-times", "views", "fig-views", "statistics",
            "fig-reprojection-errors", "fig-track-lengths", "fig-observations"]


@pytest.fixture(scope="module")
def ws(sample_ws, tmp_path_factory):
    """A copy of the sample run, which the reports below write into."""
    return copy_workspace(sample_ws, tmp_path_factory.mktemp("report") / "ws")


def figures(page: str) -> list[np.ndarray]:
    """Every embedded image of the page, decoded; each must be a real PNG."""
    uris = re.findall(r'<img src="data:image/png;base64,([^"]+)"', page)
    images = []
    for uri in uris:
        data = base64.b64decode(uri, validate=True)
        assert data.startswith(PNG_SIGNATURE)
        img = matplotlib.image.imread(io.BytesIO(data), format="png")
        assert img.shape[0] > 200 and img.shape[1] > 300
        assert img[..., :3].std() > 0.01  # not a single flat colour
        images.append(img)
    assert len(images) == page.count("<img ")
    return images


def test_report_embeds_valid_figures_and_error_bars_only_with_evaluation(ws):
    (ws / "evaluation.json").unlink(missing_ok=True)
    proc = sfm("report", "-w", ws)
    assert proc.returncode == 0, proc.stderr
    page = (ws / "report.html").read_text()
    for section in SECTIONS:
        assert f'id="{section}"' in page
    assert "images registered" in page and "10 / 10" in page
    assert "bundle_adjust" in page  # a row of the stage-time table
    assert len(figures(page)) == 4  # the two views count as one figure
    assert 'id="per-image-errors"' not in page and "fig-evaluation-errors" not in page

    rec = read_model(ws / "sparse" / "0")
    per_image = {im.name: {"rotation_error_deg": 0.01 * i, "center_error": 0.001 * i}
                 for i, im in enumerate(rec.images.values())}
    (ws / "evaluation.json").write_text(json.dumps({"num_registered": len(per_image),
                                                    "per_image": per_image}))
    out = ws / "elsewhere" / "r.html"
    proc = sfm("report", "-w", ws, "-o", out, "-q")
    assert proc.returncode == 0, proc.stderr
    page = out.read_text()
    assert 'id="per-image-errors"' in page and 'id="fig-evaluation-errors"' in page
    assert len(figures(page)) == 5
    assert not list(out.parent.glob(".tmp-*"))  # written atomically


def test_report_reads_unknown_or_partial_json_without_crashing(ws):
    (ws / "evaluation.json").write_text(json.dumps({"per_image": "not a mapping",
                                                    "auc": {"1": 0.5}}))
    (ws / "compare.json").write_text(json.dumps({"per_image": [
        {"name": "view00.jpg", "rotation_diff_deg": 0.2, "center_diff": 0.01},
        {"name": "view01.jpg", "rotation_diff_deg": float("inf")},
        {"name": "view02.jpg", "only_in": "reference"}, 7]}))
    try:
        proc = sfm("report", "-w", ws, "-o", ws / "partial.html", "-q")
        assert proc.returncode == 0, proc.stderr
        page = (ws / "partial.html").read_text()
        assert "fig-compare-errors" in page and "fig-evaluation-errors" not in page
        figures(page)
    finally:
        (ws / "evaluation.json").unlink()
        (ws / "compare.json").unlink()


def test_error_series_layouts():
    nested = {"ours": {"per_image": {"a": {"rotation_error_deg": 1.0, "center_error": 2.0}}},
              "reference": {"per_image": {"a": {"rotation_error_deg": 3.0}}}}
    assert error_series(nested, "x") == {"ours": {"a": (1.0, 2.0)},
                                         "reference": {"a": (3.0, None)}}
    listed = {"per_image": [{"image": "b", "rotation_deg": 1, "center_relative": 0.1,
                             "center_difference": 0.5}]}
    assert error_series(listed, "x") == {"x": {"b": (1.0, 0.5)}}
    assert error_series(None, "x") == {} and error_series({"per_image": 3}, "x") == {}


def test_up_axis_and_frusta(ws):
    rec = read_model(ws / "sparse" / "0")
    up = up_axis(rec)
    basis = view_basis(rec)
    np.testing.assert_allclose(basis @ basis.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(basis) > 0 and np.allclose(basis[2], up)
    # Every camera's image-up axis points roughly along the chosen up.
    assert all(-im.R[1] @ up > 0.5 for im in rec.images.values())
    names, centers, corners = camera_frusta(rec, depth=1.0)
    assert len(names) == len(rec.images) and corners.shape == (len(names), 4, 3)
    for im, c, k in zip(sorted(rec.images.values(), key=lambda im: im.name), centers, corners):
        in_cam = (k - c) @ im.R.T  # the corners lie in front of the camera, at distance 1
        assert np.all(in_cam[:, 2] > 0)
        np.testing.assert_allclose(np.linalg.norm(k - c, axis=1), 1.0)


def test_view_without_display_points_to_report(ws):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = sfm("view", "-w", ws, env=env)
    assert proc.returncode != 0
    assert "sfm report" in " ".join(proc.stderr.split())
