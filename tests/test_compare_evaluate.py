"""`sfm evaluate`, `sfm compare` and `sfm reference` through the real CLI entry point.

Models are built from the ground truth of sample_data (poses moved by a known similarity,
or with a known rotation error), written with our COLMAP writer, and read back by the CLI.
"""

from __future__ import annotations

import copy
import json
import time

import numpy as np
import pytest
from conftest import K_FILE, SAMPLE
from typer.testing import CliRunner

from sfm_cli.cli import app
from sfm_cli.geometry.camera_models import project
from sfm_cli.io.colmap_model import read_model, write_model
from sfm_cli.scene.reconstruction import Reconstruction

GT = SAMPLE / "gt"


def sfm(*args: object, code: int = 0) -> str:
    """`sfm ARGS` in this process, not in conftest's fresh interpreter, whose start-up would
    take most of the 3 s that a cached `sfm reference` is given; its output on one line."""
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == code, result.output
    return " ".join(result.output.split())  # rich wraps long lines


def rot(axis: list[float], deg: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    x = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.radians(deg)
    return np.eye(3) + np.sin(th) * x + (1 - np.cos(th)) * x @ x


def transformed(rec: Reconstruction, s: float, R: np.ndarray, t: np.ndarray) -> Reconstruction:
    """The model in the world X' = s R X + t (camera frames scaled by s: same images)."""
    out = copy.deepcopy(rec)
    for im in out.images.values():
        im.R = im.R @ R.T
        im.t = s * im.t - im.R @ t
    out.xyz = s * rec.xyz @ R.T + t
    return out


def with_points(rec: Reconstruction, n: int = 400, seed: int = 0) -> Reconstruction:
    """The model with random points on the boxes' region, observed exactly (error 0)."""
    rec = copy.deepcopy(rec)
    X = np.random.default_rng(seed).uniform([-2, -2, 0], [2, 2, 2], (n, 3))
    obs_point, obs_image, obs_kp = [], [], []
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        uv = project(cam.model, cam.params, X @ im.R.T + im.t)
        seen = np.flatnonzero((uv >= 0).all(1) & (uv[:, 0] < cam.width) & (uv[:, 1] < cam.height))
        im.keypoints = uv[seen]
        obs_point.append(seen)
        obs_image.append(np.full(len(seen), im.image_id))
        obs_kp.append(np.arange(len(seen)))
    rec.add_points(X, np.zeros((n, 3), np.uint8), np.zeros(n), np.concatenate(obs_point),
                   np.concatenate(obs_image), np.concatenate(obs_kp))
    return rec


@pytest.fixture(scope="module")
def gt_rec() -> Reconstruction:
    return read_model(GT)


def test_evaluate_model_equal_to_gt_up_to_similarity(tmp_path, gt_rec):
    ws = tmp_path / "ws"
    write_model(transformed(gt_rec, 2.5, rot([1, 2, 3], 40), np.array([3.0, -1, 7])),
                ws / "sparse" / "0")
    sfm("evaluate", "-w", ws, "--gt", GT, "-q")
    res = json.loads((ws / "evaluation.json").read_text())
    assert (res["num_registered"], res["num_gt"], res["num_inliers"]) == (10, 10, 10)
    assert res["scale"] == pytest.approx(1 / 2.5)
    for key in ("rotation_error_deg", "center_error"):
        assert res[key]["max"] < 1e-6
    assert all(v > 99.999 for v in res["auc"].values())
    assert set(res["auc"]) == {"1", "3", "5", "10"}


def test_evaluate_finds_one_known_rotation_error(tmp_path, gt_rec):
    rec = copy.deepcopy(gt_rec)
    bad = next(im for im in rec.images.values() if im.name == "view04.jpg")
    centre = bad.center
    bad.R = rot([0, 1, 0.3], 2.0) @ bad.R  # turn the camera about its own centre
    bad.t = -bad.R @ centre
    ws = tmp_path / "ws"
    write_model(rec, ws / "sparse" / "0")
    out = tmp_path / "eval.json"
    res = json.loads(sfm("evaluate", "-w", ws, "--gt", GT, "--gt-format", "colmap",
                         "--output", out, "--json"))
    assert json.loads(out.read_text()) == res
    errors = {n: e["rotation_error_deg"] for n, e in res["per_image"].items()}
    assert errors.pop("view04.jpg") == pytest.approx(2.0, abs=1e-6)
    assert max(errors.values()) < 1e-6
    assert res["center_error"]["max"] < 1e-6


def test_evaluate_unknown_format_lists_the_formats(tmp_path, gt_rec):
    write_model(gt_rec, tmp_path / "ws" / "sparse" / "0")
    out = sfm("evaluate", "-w", tmp_path / "ws", "--gt", GT, "--gt-format", "nvm", code=1)
    assert "nvm" in out
    assert all(f in out for f in ("auto", "colmap", "strecha", "middlebury", "bundler"))


def test_evaluate_gt_naming_images_not_in_the_workspace(tmp_path, gt_rec):
    write_model(gt_rec, tmp_path / "ws" / "sparse" / "0")
    gt = copy.deepcopy(gt_rec)
    for i, name in ((101, "ghost.jpg"), (102, "phantom.jpg")):
        gt.images[i] = copy.deepcopy(gt.images[1])
        gt.images[i].image_id, gt.images[i].name = i, name
    write_model(gt, tmp_path / "gt", text=True)
    out = sfm("evaluate", "-w", tmp_path / "ws", "--gt", tmp_path / "gt", code=1)
    assert "ghost.jpg" in out and "phantom.jpg" in out and "view00.jpg" not in out


def test_compare_model_with_itself_is_all_zeros(tmp_path, gt_rec):
    ws = tmp_path / "ws"
    rec = with_points(gt_rec)
    write_model(rec, ws / "sparse" / "0")
    write_model(rec, tmp_path / "ref", text=True)
    sfm("compare", "-w", ws, "--reference", tmp_path / "ref")
    res = json.loads((ws / "compare.json").read_text())
    for key in ("images_registered", "points", "observations", "mean_track_length"):
        assert res["ours"][key] == res["reference"][key]
    assert res["ours"]["images_registered"] == 10 and res["ours"]["points"] == 400
    assert res["ours"]["mean_reprojection_error"] < 1e-9
    assert res["alignment"]["inliers"] == 10
    assert res["alignment"]["scale"] == pytest.approx(1.0)
    assert len(res["per_image"]) == 10 and not res["only_ours"] and not res["only_reference"]
    for d in res["per_image"].values():
        assert d["rotation_diff_deg"] < 1e-6
        assert d["center_diff"] < 1e-9 and d["center_diff_relative"] < 1e-9


def test_compare_without_a_model_says_what_to_run(tmp_path):
    out = sfm("compare", "-w", tmp_path / "ws", code=1)
    assert "sparse/0" in out and "sfm run" in out


def test_reference_registers_sample_data_and_is_cached(tmp_path):
    """Slow-ish: runs pycolmap's pipeline on the 10 sample images."""
    K = np.loadtxt(K_FILE)
    params = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
    ws = tmp_path / "ws"
    args = ("reference", SAMPLE / "images", "-w", ws, "--camera-model", "PINHOLE",
            "--camera-params", params, "-q")
    sfm(*args)
    report = json.loads((ws / "reports" / "reference.json").read_text())
    assert not report["failed"] and not report["cached"]
    assert report["counts"]["registered"] == report["counts"]["images"] == 10
    assert set(report["timings"]) == {"extraction", "matching", "mapping"}
    assert (ws / "reference" / "database.db").is_file()
    rec = read_model(ws / "reference" / "sparse" / "0")
    assert len(rec.images) == 10
    cam = next(iter(rec.cameras.values()))
    assert cam.model == "PINHOLE" and np.allclose(cam.params, [600, 600, 320, 240])  # fixed

    start = time.perf_counter()
    sfm(*args)
    assert time.perf_counter() - start < 3
    again = json.loads((ws / "reports" / "reference.json").read_text())
    assert again["cached"] and again["inputs_hash"] == report["inputs_hash"]
