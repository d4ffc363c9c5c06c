"""`sfm undistort`: the undistorted cameras against COLMAP's (pycolmap.undistort_camera), and a
workspace whose sample images were distorted with a known lens, undistorted back."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from conftest import SAMPLE, copy_workspace, sfm

from sfm_cli.geometry import camera_models as cm
from sfm_cli.geometry.undistortion import (
    UndistortOptions,
    undistort_points,
    undistorted_camera,
    warp_maps,
)
from sfm_cli.io.colmap_model import read_model, write_model
from sfm_cli.io.images import read_image
from sfm_cli.scene.reconstruction import Camera
from sfm_cli.scene.statistics import observation_errors

W, H = 640, 480
LENS = np.array([600.0, 600.0, 320.0, 240.0, -0.12, 0.03, 1e-3, -2e-3])  # OPENCV
OPTIONS = [UndistortOptions(), UndistortOptions(blank_pixels=1.0),
           UndistortOptions(blank_pixels=0.5, max_image_size=400)]


def _params(model: str) -> np.ndarray:
    """A lens of ``model``: fx != fy where it has two, a principal point off the centre, and
    distortion of a real wide lens."""
    params = cm.default_params(model, 600.0, W, H)
    focal = cm.focal_indices(model)
    params[focal[-1]] *= 1.01
    params[list(cm.principal_point_indices(model))] += (4.0, -3.0)
    distortion = cm.distortion_indices(model)
    params[list(distortion)] = [-0.12, 0.03, 1e-3, -2e-3, 0.01, 0.002, 1e-3, -1e-3][
        :len(distortion)]
    return params


@pytest.mark.parametrize("model", cm.PROJECTED_MODELS)
def test_undistorted_camera_is_colmaps(model):
    params = _params(model)
    for opts in OPTIONS:
        width, height, pinhole = undistorted_camera(model, params, W, H, opts)
        ref_opts = pycolmap.UndistortCameraOptions()
        ref_opts.blank_pixels, ref_opts.max_image_size = opts.blank_pixels, opts.max_image_size
        ref = pycolmap.undistort_camera(
            ref_opts, pycolmap.Camera(model=model, width=W, height=H, params=params))
        assert (width, height) == (ref.width, ref.height), (model, opts)
        np.testing.assert_allclose(pinhole, ref.params, atol=1e-6)


@pytest.mark.parametrize("model", cm.PROJECTED_MODELS)
def test_undistorted_points_are_the_pinhole_projections(model):
    params = _params(model)
    _, _, pinhole = undistorted_camera(model, params, W, H, UndistortOptions(blank_pixels=1.0))
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-0.5, 0.5, (200, 2)), np.ones(200)]) * \
        rng.uniform(1, 5, (200, 1))
    xy = undistort_points(model, params, pinhole, cm.project(model, params, points))
    np.testing.assert_allclose(xy, cm.project("PINHOLE", pinhole, points), atol=1e-6)


def _distorted_workspace(sample_ws: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the sample workspace as if its photos had been taken through LENS: its model's
    camera becomes that OPENCV camera with the keypoints moved accordingly, and the images are
    warped into it (written to a folder of their own)."""
    ws = copy_workspace(sample_ws, tmp_path / "ws")
    rec = read_model(ws / "sparse" / "0")
    (cam,) = rec.cameras.values()
    assert cam.model == "PINHOLE"  # the sample's known K
    for im in rec.images.values():
        uv = cm.pixel_to_normalized(cam.model, cam.params, im.keypoints)
        im.keypoints = cm.normalized_to_pixel("OPENCV", LENS, uv)
    rec.cameras = {cam.camera_id: Camera(cam.camera_id, "OPENCV", W, H, LENS)}
    write_model(rec, ws / "sparse" / "0")
    images = tmp_path / "distorted"
    images.mkdir()
    map_x, map_y = warp_maps(cam.model, cam.params, "OPENCV", LENS, W, H)
    for im in rec.images.values():
        pixels = read_image(SAMPLE / "images" / im.name)
        cv2.imwrite(str(images / im.name), cv2.cvtColor(
            cv2.remap(pixels, map_x, map_y, cv2.INTER_LINEAR), cv2.COLOR_RGB2BGR),
            [cv2.IMWRITE_JPEG_QUALITY, 100])
    return ws, images


def test_undistort_a_distorted_workspace(sample_ws, tmp_path):
    ws, images = _distorted_workspace(sample_ws, tmp_path)
    original = read_model(sample_ws / "sparse" / "0")
    dense = tmp_path / "dense"
    sfm("undistort", "-w", ws, "-o", dense, "--images", images, "-q", code=0)

    # COLMAP's own reader finds PINHOLE cameras in both model folders.
    for folder in (dense / "sparse", dense / "sparse" / "0"):
        ref = pycolmap.Reconstruction(folder)
        assert {c.model.name for c in ref.cameras.values()} == {"PINHOLE"}
        assert ref.num_reg_images() == len(original.images) == 10
        assert ref.num_points3D() == original.num_points
    assert sorted(p.name for p in (dense / "images").iterdir()) == \
        sorted(im.name for im in original.images.values())
    cfg = (dense / "stereo" / "patch-match.cfg").read_text().splitlines()
    assert cfg[:2] == ["view00.jpg", "__auto__, 20"] and len(cfg) == 20
    assert all((dense / "stereo" / d).is_dir() for d in ("depth_maps", "normal_maps",
                                                        "consistency_graphs"))

    # The points reproject into the undistorted images as well as into the originals: the
    # focal length is kept, so the errors are in the same pixels.
    undistorted = read_model(dense / "sparse")
    errors, before = observation_errors(undistorted), observation_errors(original)
    assert np.isfinite(errors).all()
    np.testing.assert_allclose(errors, before, atol=1e-6)

    # The undistorted pixels are the sample's own seen through the undistorted camera (a
    # pinhole with another principal point and size), two resamplings and a JPEG apart: the
    # images agree best as they are, not shifted by a pixel.
    (cam,) = undistorted.cameras.values()
    (pinhole,) = original.cameras.values()

    def misfit(name: str, shift: tuple[float, float]) -> float:
        params = cam.params + [0.0, 0.0, *shift]
        map_x, map_y = warp_maps("PINHOLE", pinhole.params, "PINHOLE", params, cam.width,
                                 cam.height)
        expected = cv2.remap(read_image(SAMPLE / "images" / name), map_x, map_y,
                             cv2.INTER_LINEAR).astype(float)
        got = read_image(dense / "images" / name).astype(float)
        assert got.shape == expected.shape == (cam.height, cam.width, 3)
        return float(np.abs(got - expected)[4:-4, 4:-4].mean())  # the border is blank

    for name in ("view00.jpg", "view05.jpg"):
        aligned = misfit(name, (0.0, 0.0))
        shifted = min(misfit(name, s) for s in ((1, 0), (-1, 0), (0, 1), (0, -1)))
        assert aligned < 0.85 * shifted, (name, aligned, shifted)


def test_undistort_limits_the_image_size(sample_ws, tmp_path):
    ws, images = _distorted_workspace(sample_ws, tmp_path)
    dense = tmp_path / "dense"
    sfm("undistort", "-w", ws, "-o", dense, "--images", images, "--max-image-size", 320, "-q",
        code=0)
    undistorted = read_model(dense / "sparse" / "0")
    (cam,) = undistorted.cameras.values()
    assert max(cam.width, cam.height) == 320
    assert read_image(dense / "images" / "view03.jpg").shape[:2] == (cam.height, cam.width)
    # The errors shrink with the image, by the two axes' scales (which differ by rounding).
    scale = cam.params[0] / LENS[0]
    before = observation_errors(read_model(sample_ws / "sparse" / "0"))
    np.testing.assert_allclose(observation_errors(undistorted), scale * before, rtol=4 / 320,
                               atol=1e-6)


def test_undistort_says_when_the_images_are_gone(sample_ws, tmp_path):
    ws = copy_workspace(sample_ws, tmp_path / "ws")
    report_path = ws / "reports" / "detect.json"
    report = json.loads(report_path.read_text())
    report["images_dir"] = str(tmp_path / "moved")
    report_path.write_text(json.dumps(report))
    proc = sfm("undistort", "-w", ws, "-o", tmp_path / "dense", code=1)
    message = " ".join(proc.stderr.split())
    assert "moved" in message and "does not exist" in message and "--images" in message
