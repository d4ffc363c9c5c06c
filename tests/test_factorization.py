"""Tomasi-Kanade factorization: exact on orthographic data up to the affine-metric ambiguity,
degenerate input answered with a clear error, and `sfm factorize` as the initializer that
`sfm register --input` continues from."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from synthetic_video import poses, render_sequence, write_frames, write_k

from sfm_cli.commands import factorize as factorize_command
from sfm_cli.errors import SfmError
from sfm_cli.geometry.factorization import DegenerateInput, factorize, mirrored
from sfm_cli.geometry.rotation import angle_axis_to_rotmat, rotation_angle_deg
from sfm_cli.io.colmap_model import read_model
from sfm_cli.options import Options
from sfm_cli.stages import register, track
from sfm_cli.stages.common import StageContext
from sfm_cli.workspace import Workspace


def orthographic(frames: int = 8, points: int = 200, noise: float = 0.0, planar=False,
                 seed: int = 1):
    """W (2F, P) of scaled orthographic cameras in pixels, and the true rotations."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (points, 3))
    if planar:
        X[:, 2] = 0.0
    R = [angle_axis_to_rotmat(rng.normal(0, 0.3, 3)) for _ in range(frames)]
    scale = 300 * rng.uniform(0.9, 1.1, frames)
    W = np.vstack([scale[f] * (R[f][:2] @ X.T) + rng.uniform(100, 500, (2, 1))
                   + rng.normal(0, noise, (2, points)) if noise else
                   scale[f] * (R[f][:2] @ X.T) + rng.uniform(100, 500, (2, 1))
                   for f in range(frames)])
    return W, R, X


def rotation_errors(fac, R_true) -> float:
    """The largest rotation error (deg) after the gauge (first camera) and the better of
    the two reflections."""
    worst = []
    for candidate in (fac, mirrored(fac)):
        worst.append(max(rotation_angle_deg(candidate.R[f], R_true[f] @ R_true[0].T)
                         for f in range(len(R_true))))
    return min(worst)


def test_noiseless_orthographic_data_is_recovered_exactly():
    W, R, X = orthographic()
    fac = factorize(W)
    assert rotation_errors(fac, R) < 1e-6
    assert fac.rmse < 1e-8
    assert np.allclose(fac.R[0], np.eye(3))
    # the structure up to the similarity of the gauge: distances between points scale alike
    d_est = np.linalg.norm(fac.points[1:] - fac.points[:-1], axis=1)
    d_true = np.linalg.norm(X[1:] - X[:-1], axis=1)
    assert np.allclose(d_est / d_true, (d_est / d_true)[0], rtol=1e-6)


def test_half_pixel_noise_keeps_rotations_within_a_tenth_of_a_degree():
    W, R, _ = orthographic(noise=0.5)
    fac = factorize(W)
    assert rotation_errors(fac, R) < 0.1
    assert 0.3 < fac.rmse < 0.7


@pytest.mark.parametrize("frames,points", [(3, 200), (8, 3)])
def test_too_few_frames_or_points(frames, points):
    W, _, _ = orthographic(frames=frames, points=points)
    with pytest.raises(DegenerateInput, match="at least 4 frames and 4 points"):
        factorize(W)


@pytest.mark.parametrize("noise", [0.0, 0.5])
def test_a_planar_scene_is_rank_deficient(noise):
    W, _, _ = orthographic(planar=True, noise=noise)
    with pytest.raises(DegenerateInput, match="less than three dimensions"):
        factorize(W)


def test_factorize_initializes_a_model_that_register_continues(tmp_path):
    frames, _ = render_sequence(20)
    write_frames(tmp_path / "frames", frames)
    opts = Options()
    opts.camera.intrinsics = str(write_k(tmp_path / "K.txt"))
    # keyframes every few frames: over a window of 4 keyframes 8 px apart, the tracks that the
    # affine alignment keeps across all of them see enough perspective to be no rank-3 affine
    # structure (s3/s4 < 3)
    opts.track = dataclasses.replace(opts.track, keyframe_parallax=4.0)
    ws = Workspace(tmp_path / "ws")
    track.run(ws, opts, StageContext(images=tmp_path / "frames"))
    with pytest.raises(SfmError, match="at least 4"):
        factorize_command.run(ws, opts, "0:3", tmp_path / "few")
    report = factorize_command.run(ws, opts, "", tmp_path / "factorized")
    counts = report["counts"]
    assert counts["frames"] >= 4 and counts["points"] >= 50
    assert counts["affine_rmse_px"] > 0 and counts["perspective_rmse_px"] > 0
    keyframes = ws.read_report("track")["keyframes"]
    assert set(report["images"]) <= set(keyframes)  # the frames between them have no tracks
    reg = register.run(ws, opts, StageContext(input=tmp_path / "factorized",
                                              output=tmp_path / "registered"))
    assert reg["counts"]["registered"] == len(keyframes)
    gt = {f"{k:06d}.png": p for k, p in enumerate(poses(20))}
    images = sorted(read_model(tmp_path / "registered" / "0").images.values(),
                    key=lambda im: im.name)
    errors = [rotation_angle_deg(im.R @ images[0].R.T,
                                 gt[im.name][0] @ gt[images[0].name][0].T) for im in images]
    assert max(errors) < 0.2
