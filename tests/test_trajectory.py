"""Trajectories: `sfm export --format tum / kitti`, read back by the TUM and KITTI conventions,
and `sfm evaluate --gt-format tum` with its association of images and poses by time."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SAMPLE, sfm

from sfm_cli.commands.export import export_trajectory
from sfm_cli.errors import SfmError
from sfm_cli.evaluation.readers import read_gt, read_kitti_gt
from sfm_cli.geometry.rotation import angle_axis_to_rotmat
from sfm_cli.io.colmap_model import read_model
from sfm_cli.io.trajectory import associate, frame_times, read_tum, write_kitti, write_tum
from sfm_cli.scene.reconstruction import Camera, Image, Reconstruction
from sfm_cli.workspace import Workspace


def random_poses(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return angle_axis_to_rotmat(rng.normal(0, 1.0, (n, 3))), rng.normal(0, 5.0, (n, 3))


# --- times --------------------------------------------------------------------------------------
def test_frame_times_from_the_frame_rate_the_names_or_the_rank():
    times, rule = frame_times(["000000.png", "000005.png", "000012.png"], fps=10.0)
    np.testing.assert_allclose(times, [0.0, 0.5, 1.2])
    assert rule == "index / fps"
    tum = ["1305031102.175304.png", "1305031102.211214.png"]
    times, rule = frame_times(tum)
    np.testing.assert_allclose(times, [1305031102.175304, 1305031102.211214])
    assert rule == "name"
    times, rule = frame_times(["b.jpg", "a.jpg", "c.jpg"])
    np.testing.assert_array_equal(times, [1.0, 0.0, 2.0])
    assert rule == "rank"


@pytest.mark.parametrize("names, fps", [(["view00.jpg"], 10.0), (["000001.png"], 0.0),
                                        (["1.5.png"], 30.0)])
def test_frame_times_refuse_a_rate_without_frame_numbers(names, fps):
    with pytest.raises(SfmError):
        frame_times(names, fps)


# --- the files ----------------------------------------------------------------------------------
def test_tum_round_trip_and_its_quaternion_convention(tmp_path):
    R, t = random_poses(20)
    times = np.linspace(3.0, 5.0, 20)
    path = tmp_path / "traj.txt"
    write_tum(path, times, R, t)
    back_times, back_R, back_t = read_tum(path)
    np.testing.assert_allclose(back_times, times, atol=1e-9)
    np.testing.assert_allclose(back_R, R, atol=1e-8)
    np.testing.assert_allclose(back_t, t, atol=1e-7)
    # A camera at C = (1, 2, 3) turned 90 deg about the world's z: TUM holds C and the
    # camera-to-world rotation, q = (0, 0, sin 45, cos 45) written x y z w.
    R_wc = angle_axis_to_rotmat(np.array([[0, 0, np.pi / 2]]))
    C = np.array([[1.0, 2.0, 3.0]])
    R_cw = np.swapaxes(R_wc, 1, 2)
    write_tum(path, np.array([7.0]), R_cw, -np.einsum("nij,nj->ni", R_cw, C))
    row = np.loadtxt(path)
    np.testing.assert_allclose(row, [7, 1, 2, 3, 0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-9)


def test_kitti_poses_read_back_by_the_kitti_reader(tmp_path):
    R, t = random_poses(6, seed=1)
    (tmp_path / "images").mkdir()
    for k in range(6):
        (tmp_path / "images" / f"{k:06d}.png").write_bytes(b"")
    (tmp_path / "calib.txt").write_text("P0: 700 0 600 0 0 700 180 0 0 0 1 0\n")
    write_kitti(tmp_path / "poses.txt", R, t)
    gt = read_kitti_gt(tmp_path / "poses.txt")
    assert sorted(gt) == [f"{k:06d}.png" for k in range(6)]
    for k, name in enumerate(sorted(gt)):
        np.testing.assert_allclose(gt[name][1], R[k], atol=1e-8)
        np.testing.assert_allclose(gt[name][2], t[k], atol=1e-6)


def test_kitti_poses_alone_are_named_by_the_workspaces_frames(tmp_path):
    """KITTI's own layout (poses/00.txt, the images elsewhere): line k is frame k where the
    names are frame numbers, else the k-th name when the counts agree."""
    R, t = random_poses(50, seed=3)
    (tmp_path / "poses").mkdir()
    write_kitti(tmp_path / "poses" / "00.txt", R, t)
    subset = [f"{k:06d}.png" for k in range(10, 20)]
    gt = read_kitti_gt(tmp_path / "poses" / "00.txt", subset)
    assert sorted(gt) == subset and np.isnan(gt[subset[0]][0]).all()  # no calib.txt: no K
    for k, name in zip(range(10, 20), subset):
        np.testing.assert_allclose(gt[name][1], R[k], atol=1e-8)
    named = [f"frame_{k:02d}.jpg" for k in range(50)]
    gt = read_kitti_gt(tmp_path / "poses" / "00.txt", named)
    np.testing.assert_allclose(gt["frame_07.jpg"][2], t[7], atol=1e-6)
    with pytest.raises(SfmError, match="50 poses for the 49 images"):
        read_kitti_gt(tmp_path / "poses" / "00.txt", named[:49])
    with pytest.raises(SfmError, match="frames cannot be named"):
        read_kitti_gt(tmp_path / "poses" / "00.txt")


def test_a_bad_tum_line_names_the_file_and_the_line(tmp_path):
    path = tmp_path / "groundtruth.txt"
    path.write_text("# timestamp tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(SfmError, match=r"groundtruth.txt, line 3: expected 8 numbers"):
        read_tum(path)


def test_association_is_nearest_within_the_tolerance_and_one_to_one():
    reference = np.array([0.0, 1.0, 2.0, 3.0])
    times = np.array([0.01, 0.995, 1.004, 2.5, 3.019, -1.0])
    match = associate(times, reference, 0.02)
    # 0.995 and 1.004 both want 1.0: the nearer keeps it; 2.5 and -1 have no pose near
    np.testing.assert_array_equal(match, [0, -1, 1, -1, 3, -1])


# --- the commands -------------------------------------------------------------------------------
def test_export_tum_and_kitti_hold_the_models_poses(sample_ws, tmp_path):
    rec = read_model(sample_ws / "sparse" / "0")
    posed = sorted(rec.images.values(), key=lambda im: im.name)
    sfm("export", "-w", sample_ws, "--format", "tum", "-o", tmp_path / "traj.txt", "-q", code=0)
    times, R, t = read_tum(tmp_path / "traj.txt")
    # sample_data's names (view00.jpg, ...) are no numbers: the times are their ranks
    np.testing.assert_array_equal(times, np.arange(len(posed)))
    np.testing.assert_allclose(R, [im.R for im in posed], atol=1e-8)
    np.testing.assert_allclose(t, [im.t for im in posed], atol=1e-6)
    sfm("export", "-w", sample_ws, "--format", "kitti", "-o", tmp_path / "poses.txt", "-q",
        code=0)
    rows = np.loadtxt(tmp_path / "poses.txt").reshape(-1, 3, 4)
    assert len(rows) == len(posed)
    for row, im in zip(rows, posed):
        np.testing.assert_allclose(row[:, :3], im.R.T, atol=1e-8)
        np.testing.assert_allclose(row[:, 3], -im.R.T @ im.t, atol=1e-6)
    # the KITTI file as the ground truth again: its lines named by the workspace's images
    sfm("evaluate", "-w", sample_ws, "--gt", tmp_path / "poses.txt", "--gt-format", "kitti",
        "--output", tmp_path / "self.json", "-q", code=0)
    self_eval = json.loads((tmp_path / "self.json").read_text())
    assert self_eval["num_registered"] == len(posed)
    assert self_eval["rotation_error_deg"]["max"] < 1e-5 and self_eval["auc"]["1"] > 99.9
    proc = sfm("export", "-w", sample_ws, "--format", "tum", "--fps", "10",
               "-o", tmp_path / "bad.txt", code=1)
    assert "frame numbers" in proc.stderr and not (tmp_path / "bad.txt").exists()


def test_evaluate_against_a_tum_trajectory_as_against_the_same_poses_named(sample_ws,
                                                                            tmp_path):
    gt = read_gt(SAMPLE / "gt")
    names = sorted(gt)
    R = np.array([gt[n][1] for n in names])
    t = np.array([gt[n][2] for n in names])
    jitter = np.random.default_rng(2).uniform(-0.015, 0.015, len(names))
    write_tum(tmp_path / "groundtruth.txt", np.arange(len(names)) + jitter, R, t)
    sfm("evaluate", "-w", sample_ws, "--gt", tmp_path / "groundtruth.txt",
        "--output", tmp_path / "tum.json", "-q", code=0)
    sfm("evaluate", "-w", sample_ws, "--gt", SAMPLE / "gt", "--output", tmp_path / "named.json",
        "-q", code=0)
    tum, named = (json.loads((tmp_path / f).read_text()) for f in ("tum.json", "named.json"))
    assert tum["gt_format"] == "tum" and tum["num_gt"] == named["num_gt"] == len(names)
    assert tum["auc"] == pytest.approx(named["auc"])
    assert tum["rotation_error_deg"]["median"] == pytest.approx(
        named["rotation_error_deg"]["median"])
    # poses a second later than every image: nothing to compare, said so
    write_tum(tmp_path / "late.tum", np.arange(len(names)) + 0.5, R, t)
    proc = sfm("evaluate", "-w", sample_ws, "--gt", tmp_path / "late.tum", "-q", code=1)
    assert "no pose within 0.02 s" in proc.stderr


def test_frame_numbers_without_a_rate_are_written_as_seconds_with_a_warning(tmp_path, caplog,
                                                                           sample_ws):
    """A model whose images are named by frame number, in a workspace that knows no rate:
    the numbers are the times, and the export says to pass --fps; in a workspace of other
    images, their times are unknown: an error, and no file."""
    R, t = random_poses(3, seed=4)
    rec = Reconstruction()
    rec.cameras[1] = Camera(1, "PINHOLE", 64, 48, np.array([50.0, 50, 32, 24]))
    for k, (Rk, tk) in enumerate(zip(R, t), start=1):
        rec.images[k] = Image(k, f"{10 * k:06d}.png", 1, Rk, tk, np.zeros((0, 2)))
    ws = Workspace(tmp_path / "ws")
    with caplog.at_level("WARNING"):
        export_trajectory(ws, rec, "tum", tmp_path / "traj.txt")
    np.testing.assert_array_equal(read_tum(tmp_path / "traj.txt")[0], [10, 20, 30])
    assert "pass --fps" in caplog.text
    caplog.clear()
    export_trajectory(ws, rec, "tum", tmp_path / "traj.txt", fps=10.0)
    np.testing.assert_allclose(read_tum(tmp_path / "traj.txt")[0], [1, 2, 3])
    # a model of images the workspace does not have: their times are unknown, said so
    with pytest.raises(SfmError, match="000010.png.*not images of the workspace"):
        export_trajectory(Workspace(sample_ws), rec, "tum", tmp_path / "other.txt")
    assert not (tmp_path / "other.txt").exists()
    export_trajectory(ws, rec, "tum", tmp_path / "traj.txt", fps=10.0)
    np.testing.assert_allclose(read_tum(tmp_path / "traj.txt")[0], [1, 2, 3])
    assert "pass --fps" not in caplog.text
