"""`sfm export --format nerfstudio / bundler / nvm / colmap-db` and `sfm import --colmap-db`,
each read back by the other side's conventions (and pycolmap for the database)."""

from __future__ import annotations

import copy
import json
import shutil

import numpy as np
import pycolmap
import pytest
from conftest import SAMPLE, copy_workspace, sfm

from sfm_cli.geometry import camera_models as cm
from sfm_cli.io.bundler import nvm_radial, read_bundler, read_nvm, write_bundler
from sfm_cli.io.colmap_model import read_model, write_model
from sfm_cli.io.features import read_features
from sfm_cli.io.matches import read_matches
from sfm_cli.io.nerfstudio import transforms
from sfm_cli.io.ply import read_ply
from sfm_cli.scene.reconstruction import Camera
from sfm_cli.scene.statistics import observation_errors


@pytest.fixture(scope="module")
def model(sample_ws):
    return read_model(sample_ws / "sparse" / "0")


# --- nerfstudio -------------------------------------------------------------------------------
# The fields nerfstudio's dataparser (nerfstudio_dataparser.py) reads of a one-camera file.
NERFSTUDIO_FIELDS = {"w", "h", "fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2",
                     "camera_model", "frames", "applied_transform", "ply_file_path"}


def test_nerfstudio_transforms(sample_ws, model, tmp_path):
    out = tmp_path / "ns"
    sfm("export", "-w", sample_ws, "--format", "nerfstudio", "-o", out, "-q", code=0)
    data = json.loads((out / "transforms.json").read_text())
    assert NERFSTUDIO_FIELDS <= set(data)
    (cam,) = model.cameras.values()
    assert data["camera_model"] == "OPENCV" and (data["w"], data["h"]) == (cam.width, cam.height)
    assert [data["fl_x"], data["fl_y"], data["cx"], data["cy"]] == cam.params.tolist()
    A = np.array(data["applied_transform"])
    assert A.shape == (3, 4)

    frames = {f["file_path"]: f for f in data["frames"]}
    assert len(frames) == len(model.images) == 10
    for im in model.images.values():
        frame = frames[f"images/{im.name}"]
        assert (out / frame["file_path"]).read_bytes() == \
            (SAMPLE / "images" / im.name).read_bytes()
        c2w = np.array(frame["transform_matrix"])
        # The camera centre, in nerfstudio's world: applied_transform of ours.
        np.testing.assert_allclose(c2w[:3, 3], A[:, :3] @ im.center + A[:, 3], atol=1e-9)
        # OpenGL axes: the camera looks down its -z, its y is up (image y down).
        np.testing.assert_allclose(c2w[:3, :3] @ [0, 0, -1], A[:, :3] @ im.R.T @ [0, 0, 1],
                                   atol=1e-9)
        np.testing.assert_allclose(c2w[:3, :3] @ [0, 1, 0], A[:, :3] @ im.R.T @ [0, -1, 0],
                                   atol=1e-9)
        np.testing.assert_allclose(c2w[3], [0, 0, 0, 1])

    xyz, rgb = read_ply(out / data["ply_file_path"])
    np.testing.assert_allclose(xyz, model.xyz @ A[:, :3].T + A[:, 3], atol=1e-4)
    np.testing.assert_array_equal(rgb, model.rgb)


def test_nerfstudio_per_frame_cameras(sample_ws, model, tmp_path):
    """Several cameras: their intrinsics move into the frames, distortion included."""
    rec = read_model(sample_ws / "sparse" / "0")
    (cam,) = rec.cameras.values()
    rec.cameras[2] = Camera(2, "RADIAL", cam.width, cam.height, [610.0, 321.0, 239.0, -0.1,
                                                                  0.02])
    some = sorted(rec.images)[:3]
    for iid in some:
        rec.images[iid].camera_id = 2
    data = transforms(rec)
    assert "fl_x" not in data and "camera_model" not in data
    for frame in data["frames"]:
        radial = frame["colmap_im_id"] in some
        assert frame["camera_model"] == "OPENCV"
        assert frame["fl_x"] == (610.0 if radial else cam.params[0])
        assert (frame["k1"], frame["k2"], frame["p1"]) == ((-0.1, 0.02, 0.0) if radial else
                                                            (0.0, 0.0, 0.0))


# --- Bundler and NVM --------------------------------------------------------------------------
def _distorted(model):
    """The sample model with a radial lens, its keypoints moved with it: projections and
    observations still agree to the model's own errors."""
    rec = copy.deepcopy(model)
    (cam,) = rec.cameras.values()
    lens = Camera(cam.camera_id, "RADIAL", cam.width, cam.height,
                  [cam.params[0], cam.params[2], cam.params[3], -0.08, 0.01])
    for im in rec.images.values():
        uv = cm.pixel_to_normalized(cam.model, cam.params, im.keypoints)
        im.keypoints = cm.normalized_to_pixel(lens.model, lens.params, uv)
    rec.cameras = {cam.camera_id: lens}
    return rec


def _bundler_errors(views) -> np.ndarray:
    """Bundler's own projection of the file's values against the file's observations."""
    X = views.xyz[views.obs_point]
    P = np.einsum("nij,nj->ni", views.R[views.obs_camera], X) + views.t[views.obs_camera]
    p = -P[:, :2] / P[:, 2:]
    r2 = (p ** 2).sum(axis=1, keepdims=True)
    k = views.distortion[views.obs_camera]
    x = views.focal[views.obs_camera, None] * (1 + k[:, :1] * r2 + k[:, 1:] * r2 ** 2) * p
    return np.linalg.norm(x - views.obs_xy, axis=1)


@pytest.mark.parametrize("lens", ["pinhole", "radial"])
def test_bundler_round_trip(sample_ws, model, tmp_path, lens):
    rec = model if lens == "pinhole" else _distorted(model)
    if lens == "pinhole":
        sfm("export", "-w", sample_ws, "--format", "bundler", "-o", tmp_path, "-q", code=0)
    else:
        write_bundler(rec, tmp_path / "bundle.out", tmp_path / "list.txt")
    assert (tmp_path / "bundle.out").read_text().startswith("# Bundle file v0.3\n10 ")
    views = read_bundler(tmp_path / "bundle.out", tmp_path / "list.txt")
    ids = sorted(rec.images)
    assert views.names == [rec.images[i].name for i in ids]
    np.testing.assert_allclose(views.xyz, rec.xyz)
    np.testing.assert_array_equal(views.rgb, rec.rgb)
    # The observations are the model's keypoints, from the principal point with y up.
    (cam,) = rec.cameras.values()
    pp = cam.params[list(cm.principal_point_indices(cam.model))]
    image_ids = np.array(ids)[views.obs_camera]
    keypoints = np.array([rec.images[i].keypoints[k] for i, k in
                          zip(image_ids.tolist(), views.obs_key.tolist())])
    np.testing.assert_allclose(views.obs_xy * [1, -1] + pp, keypoints, atol=1e-9)
    # Bundler's projection of its cameras puts the points where the model's does.
    errors = _bundler_errors(views)
    order = np.lexsort((rec.obs_keypoint, rec.obs_image, rec.obs_point))
    np.testing.assert_allclose(errors, observation_errors(rec)[order], atol=1e-6)


def _nvm_errors(views) -> np.ndarray:
    """VisualSFM's model: f X/Z of the file's camera against m (1 + r |m|^2)."""
    X = views.xyz[views.obs_point]
    Pc = np.einsum("nij,nj->ni", views.R[views.obs_camera], X) + views.t[views.obs_camera]
    projected = views.focal[views.obs_camera, None] * Pc[:, :2] / Pc[:, 2:]
    m = views.obs_xy
    r = views.distortion[views.obs_camera, :1]
    return np.linalg.norm(projected - m * (1 + r * (m ** 2).sum(axis=1, keepdims=True)), axis=1)


def test_nvm_round_trip(sample_ws, model, tmp_path):
    path = tmp_path / "model.nvm"
    sfm("export", "-w", sample_ws, "--format", "nvm", "-o", path, "-q", code=0)
    lines = path.read_text().splitlines()
    assert lines[0] == "NVM_V3" and lines[2] == "10"
    name, *values = lines[3].split()
    assert name == model.images[min(model.images)].name and values[-1] == "0"
    views = read_nvm(path)
    (cam,) = model.cameras.values()
    ids = sorted(model.images)
    for k, iid in enumerate(ids):  # quaternion and centre are the model's
        np.testing.assert_allclose(views.R[k], model.images[iid].R, atol=1e-12)
        np.testing.assert_allclose(-views.R[k].T @ views.t[k], model.images[iid].center,
                                   atol=1e-9)
    pp = cam.params[list(cm.principal_point_indices(cam.model))]
    keypoints = np.array([model.images[ids[c]].keypoints[k] for c, k in
                          zip(views.obs_camera.tolist(), views.obs_key.tolist())])
    np.testing.assert_allclose(views.obs_xy + pp, keypoints, atol=1e-9)
    order = np.lexsort((model.obs_keypoint, model.obs_image, model.obs_point))
    np.testing.assert_allclose(_nvm_errors(views), observation_errors(model)[order], atol=1e-6)


def test_nvm_radial_fits_the_lens():
    """VisualSFM's one-coefficient undistortion fitted to a radial lens moves the pixels of
    the image to within a small fraction of a pixel of the lens's own undistortion."""
    cam = Camera(1, "SIMPLE_RADIAL", 640, 480, [600.0, 320.0, 240.0, -0.05])
    r = nvm_radial(cam)
    pixels = np.stack(np.meshgrid(np.linspace(0.5, 639.5, 9), np.linspace(0.5, 479.5, 7)),
                      -1).reshape(-1, 2)
    m = pixels - [320.0, 240.0]
    exact = 600.0 * cm.pixel_to_normalized(cam.model, cam.params, pixels)
    fitted = m * (1 + r * (m ** 2).sum(axis=1, keepdims=True))
    assert r > 0 and np.abs(fitted - exact).max() < 0.5 < np.abs(m - exact).max()


def test_bundler_refuses_tangential_distortion(sample_ws, tmp_path):
    ws = copy_workspace(sample_ws, tmp_path / "ws")
    rec = read_model(ws / "sparse" / "0")
    (cam,) = rec.cameras.values()
    rec.cameras = {cam.camera_id: Camera(cam.camera_id, "OPENCV", cam.width, cam.height,
                                         [*cam.params, 0.0, 0.0, 1e-3, 0.0])}
    write_model(rec, ws / "sparse" / "0")
    proc = sfm("export", "-w", ws, "--format", "bundler", "-o", tmp_path / "b", code=1)
    assert "tangential" in proc.stderr and "sfm undistort" in proc.stderr


# --- COLMAP database --------------------------------------------------------------------------
def test_colmap_database(sample_ws, tmp_path):
    db_path = tmp_path / "database.db"
    sfm("export", "-w", sample_ws, "--format", "colmap-db", "-o", db_path, "-q", code=0)
    features = read_features(sample_ws / "features.h5")
    pairs = read_matches(sample_ws / "matches.h5")
    db = pycolmap.Database.open(str(db_path))
    try:
        assert db.num_cameras() == len(features.cameras)
        cam = db.read_camera(1)
        assert cam.model.name == features.cameras[1].model
        np.testing.assert_array_equal(cam.params, features.cameras[1].params)
        images = {im.name: im for im in db.read_all_images()}
        assert set(images) == set(features.images)
        for name, im in images.items():
            ours = features.images[name]
            assert db.num_keypoints_for_image(im.image_id) == ours.num_keypoints
            kp = db.read_keypoints(im.image_id)
            np.testing.assert_allclose(kp[:, :2], ours.keypoints[:, :2])  # same pixels
            np.testing.assert_array_equal(db.read_descriptors(im.image_id).data,
                                          ours.descriptors)
        verified = {k: p for k, p in pairs.items() if p.verified}
        assert db.num_verified_image_pairs() == len(verified)
        for (n0, n1), pm in pairs.items():
            i0, i1 = images[n0].image_id, images[n1].image_id
            np.testing.assert_array_equal(db.read_matches(i0, i1), pm.putative)
            if pm.verified:
                geometry = db.read_two_view_geometry(i0, i1)
                np.testing.assert_array_equal(geometry.inlier_matches, pm.inliers)
                assert pycolmap.TwoViewGeometryConfiguration(geometry.config).name == \
                    pm.config.upper()
    finally:
        db.close()
    # COLMAP's own mapper on our features and matches reconstructs the sample.
    models = pycolmap.incremental_mapping(str(db_path), str(SAMPLE / "images"),
                                          str(tmp_path / "colmap"))
    assert max(m.num_reg_images() for m in models.values()) == 10


def test_import_colmap_database(tmp_path):
    """A database made by pycolmap's own extraction and matching goes through our mapper."""
    db_path = tmp_path / "database.db"
    pycolmap.extract_features(str(db_path), str(SAMPLE / "images"))
    pycolmap.match_exhaustive(str(db_path))
    ws = tmp_path / "ws"
    sfm("import", "-w", ws, "--colmap-db", db_path, "--images", SAMPLE / "images", "-q", code=0)

    db = pycolmap.Database.open(str(db_path))
    try:
        features = read_features(ws / "features.h5")
        pairs = read_matches(ws / "matches.h5")
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for name, im in features.images.items():
            np.testing.assert_allclose(im.keypoints[:, :2],
                                       db.read_keypoints(ids[name])[:, :2], atol=1e-4)
        assert sum(p.verified for p in pairs.values()) == db.num_verified_image_pairs()
        for (n0, n1), pm in pairs.items():
            if pm.verified:
                # pycolmap gives the pair in the order asked for (ours: by name).
                inliers = db.read_two_view_geometry(ids[n0], ids[n1]).inlier_matches
                np.testing.assert_array_equal(pm.inliers, inliers)
    finally:
        db.close()
    for stage in ("bootstrap", "triangulate", "register", "bundle-adjust"):
        sfm(stage, "-w", ws, "-q", code=0)
    rec = read_model(ws / "sparse" / "0")
    assert len(rec.images) == 10
    assert np.nanmean(observation_errors(rec)) < 1.0
    # The image folder was recorded: undistort finds it.
    sfm("undistort", "-w", ws, "-o", tmp_path / "dense", "-q", code=0)
    assert len(list((tmp_path / "dense" / "images").iterdir())) == 10
    shutil.rmtree(tmp_path / "dense")
