"""Tests of sfm_cli.evaluation: metrics on synthetic poses (with the similarity alignment they
use), and the ground-truth readers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import DATASETS
from PIL import Image

from sfm_cli.errors import SfmError
from sfm_cli.evaluation.metrics import evaluate_poses, pose_auc
from sfm_cli.evaluation.readers import read_gt
from sfm_cli.geometry import similarity
from sfm_cli.geometry.rotation import rotation_angle_deg
from sfm_cli.geometry.similarity import align_similarity, robust_align
from sfm_cli.io.colmap_model import read_model, write_model

K = np.array([[500.0, 0, 32], [0, 500, 24], [0, 0, 1]])
W, H = 64, 48


def rot(axis: np.ndarray, deg: float) -> np.ndarray:
    """Rodrigues: rotation by ``deg`` about ``axis``."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    x = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.radians(deg)
    return np.eye(3) + np.sin(th) * x + (1 - np.cos(th)) * x @ x


def look_at(c: np.ndarray, target: np.ndarray) -> np.ndarray:
    f = (target - c) / np.linalg.norm(target - c)
    r = np.cross(f, [0, 0, 1.0])
    r /= np.linalg.norm(r)
    return np.stack([r, np.cross(f, r), f])


@pytest.fixture
def gt() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(1)
    poses = {}
    for i in range(10):
        az = np.radians(20 * i)
        c = np.array([5 * np.cos(az), 5 * np.sin(az), 2 + 0.3 * rng.standard_normal()])
        R = look_at(c, rng.normal(0, 0.2, 3))
        poses[f"img{i:02d}.png"] = (R, -R @ c)
    return poses


def transform(poses: dict, s: float, Rs: np.ndarray, ts: np.ndarray) -> dict:
    """The same cameras in a world X' = s Rs X + ts."""
    out = {}
    for n, (R, t) in poses.items():
        R2 = R @ Rs.T
        c2 = s * Rs @ (-R.T @ t) + ts
        out[n] = (R2, -R2 @ c2)
    return out


SIM = (2.5, rot([1, 2, 3], 70), np.array([3.0, -1.0, 7.0]))


def test_align_similarity_recovers_transform() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 3))
    s, R, t = SIM
    y = s * x @ R.T + t
    s2, R2, t2 = align_similarity(x, y)
    assert s2 == pytest.approx(s)
    assert np.allclose(R2, R) and np.allclose(t2, t)
    y[3] += 10  # an outlier
    s3, R3, t3, inl = robust_align(x, y)
    assert inl.sum() == 19 and not inl[3]
    assert s3 == pytest.approx(s) and np.allclose(R3, R)


def test_robust_align_samples_until_confident(monkeypatch) -> None:
    # 300 points (more triplets than are ever tried), 30% gross outliers, 1% noise: random
    # triplets until one of inliers only is found with 0.9999 confidence (~30 at 70%
    # inliers), far fewer than the 2000 allowed.
    rng = np.random.default_rng(3)
    x = rng.normal(size=(300, 3))
    s, R, t = SIM
    y = s * x @ R.T + t + rng.normal(scale=0.01, size=x.shape)
    outliers = rng.choice(300, 90, replace=False)
    y[outliers] += rng.normal(scale=5.0, size=(90, 3))
    tried = []
    batched = similarity._similarities
    monkeypatch.setattr(similarity, "_similarities",
                        lambda a, b: tried.append(len(a)) or batched(a, b))
    s2, R2, t2, inl = robust_align(x, y)
    assert sum(tried) < 200
    assert s2 == pytest.approx(s, rel=1e-3) and rotation_angle_deg(R2, R) < 0.1
    expected = np.ones(300, bool)
    expected[outliers] = False
    assert np.array_equal(inl, expected)


def test_perfect_estimate(gt: dict) -> None:
    est = transform(gt, *SIM)
    res = evaluate_poses(est, gt)
    assert res["num_gt"] == res["num_registered"] == res["num_inliers"] == 10
    assert res["rotation_error_deg"]["max"] < 1e-5
    assert res["center_error"]["max"] < 1e-6
    assert res["scale"] == pytest.approx(1 / SIM[0])
    assert all(v == pytest.approx(100) for v in res["auc"].values())


def test_one_rotation_perturbed(gt: dict) -> None:
    est = transform(gt, *SIM)
    R, t = est["img04.png"]
    c = -R.T @ t
    R = rot([0.3, 1, 0.2], 2.0) @ R
    est["img04.png"] = (R, -R @ c)  # same centre, rotated by 2 degrees
    res = evaluate_poses(est, gt)
    errs = {n: v["rotation_error_deg"] for n, v in res["per_image"].items()}
    assert errs.pop("img04.png") == pytest.approx(2.0, abs=1e-6)
    assert max(errs.values()) < 1e-5
    assert res["center_error"]["max"] < 1e-6
    assert res["auc"][1] < 100 and res["auc"][10] > 80  # 9 of 45 pairs have a 2 deg error


def test_one_image_missing(gt: dict) -> None:
    est = transform(gt, *SIM)
    del est["img07.png"]
    res = evaluate_poses(est, gt)
    assert res["num_gt"] == 10 and res["num_registered"] == 9
    assert "img07.png" not in res["per_image"]
    assert res["rotation_error_deg"]["max"] < 1e-5
    assert res["auc"][10] == pytest.approx(100 * 36 / 45)  # 9 of 45 pairs failed


def test_too_few_registered_images_have_no_statistics(gt: dict) -> None:
    est = {n: p for n, p in transform(gt, *SIM).items() if n in ("img00.png", "img01.png")}
    res = evaluate_poses(est, gt)
    assert res["num_registered"] == 2 and res["per_image"] == {}
    for key in ("rotation_error_deg", "center_error"):
        assert all(np.isnan(v) for v in res[key].values())  # NaN: written as null


def test_pose_auc() -> None:
    assert pose_auc([0.0, 0.0])[3] == pytest.approx(100)
    assert pose_auc([float("inf")] * 3)[3] == 0
    assert 0 < pose_auc([1.0, 2.0, 4.0])[3] < 100
    assert pose_auc([])[1] == 0


# --- writers of each ground-truth format (fixtures) -------------------------------------------
def fmt(v: np.ndarray) -> str:
    return " ".join(repr(float(x)) for x in np.ravel(v))


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    w = np.sqrt(max(0.0, 1 + np.trace(R))) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return np.array([w, x, y, z])


def write_strecha(poses: dict, folder: Path) -> Path:
    folder.mkdir()
    for n, (R, t) in poses.items():
        lines = [fmt(K[0]), fmt(K[1]), fmt(K[2]), "0 0 0", *(fmt(r) for r in R.T),
                 fmt(-R.T @ t), f"{W} {H}"]
        (folder / f"{n}.camera").write_text("\n".join(lines) + "\n")
    return folder


def write_middlebury(poses: dict, folder: Path) -> Path:
    folder.mkdir()
    lines = [str(len(poses))] + [f"{n} {fmt(K)} {fmt(R)} {fmt(t)}" for n, (R, t) in poses.items()]
    (folder / "scene_par.txt").write_text("\n".join(lines) + "\n")
    return folder


def write_bundler(poses: dict, folder: Path) -> Path:
    (folder / "images").mkdir(parents=True)
    flip = np.diag([1.0, -1.0, -1.0])
    lines = ["# Bundle file v0.3", f"{len(poses) + 1} 0"]
    names = sorted(poses)
    for n in names:
        Image.new("RGB", (W, H)).save(folder / "images" / n)
        R, t = poses[n]
        lines += [f"{fmt(K[0, 0])} 0 0", *(fmt(r) for r in flip @ R), fmt(flip @ t)]
    Image.new("RGB", (W, H)).save(folder / "images" / "zz_unregistered.png")
    lines += ["0 0 0", "0 0 0", "0 0 0", "0 0 0", "0 0 0"]  # f = 0: not reconstructed
    (folder / "bundle.out").write_text("\n".join(lines) + "\n")
    return folder


def write_kitti(poses: dict, folder: Path) -> Path:
    """poses.txt (camera-to-world rows, frames in name order), calib.txt, images/."""
    (folder / "images").mkdir(parents=True)
    lines = []
    for n in sorted(poses):
        Image.new("RGB", (W, H)).save(folder / "images" / n)
        R, t = poses[n]
        lines.append(fmt(np.column_stack([R.T, -R.T @ t])))
    (folder / "poses.txt").write_text("\n".join(lines) + "\n")
    P0 = np.column_stack([K, np.zeros(3)])
    (folder / "calib.txt").write_text(f"P0: {fmt(P0)}\nP1: {fmt(P0)}\n")
    return folder


def write_colmap_text(poses: dict, folder: Path) -> Path:
    folder.mkdir()
    (folder / "cameras.txt").write_text(
        f"# Camera list\n1 PINHOLE {W} {H} {fmt(K[[0, 1, 0, 1], [0, 1, 2, 2]])}\n")
    lines = ["# Image list", "# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", "# POINTS2D"]
    for i, (n, (R, t)) in enumerate(poses.items(), start=1):
        lines += [f"{i} {fmt(rotmat_to_quat(R))} {fmt(t)} 1 {n}", ""]
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text("")
    return folder


def write_colmap_binary(poses: dict, folder: Path) -> Path:
    write_model(read_model(write_colmap_text(poses, folder.with_name("text"))), folder)
    return folder


@pytest.mark.parametrize("name,writer", [
    ("strecha", write_strecha), ("middlebury", write_middlebury),
    ("bundler", write_bundler), ("kitti", write_kitti), ("colmap", write_colmap_text),
    ("colmap", write_colmap_binary),
])
def test_readers_agree(gt: dict, tmp_path: Path, name: str, writer) -> None:
    folder = writer(gt, tmp_path / name)
    for fmt_arg in (name, "auto"):
        got = read_gt(folder, fmt_arg)
        assert sorted(got) == sorted(gt)
        for n, (R, t) in gt.items():
            Kg, Rg, tg = got[n]
            assert np.allclose(Kg, K) and np.allclose(Rg, R, atol=1e-9)
            assert np.allclose(tg, t, atol=1e-9)


def test_unknown_format(tmp_path: Path) -> None:
    with pytest.raises(SfmError, match="strecha"):
        read_gt(tmp_path, "nope")
    with pytest.raises(SfmError):
        read_gt(tmp_path)  # an empty folder: undetectable


def test_real_kitti_sequence() -> None:
    poses = DATASETS / "kitti-vo-seq1" / "poses.txt"
    if not poses.is_file():
        pytest.skip(f"{poses} is absent")
    gt = read_gt(poses)
    assert len(gt) == 51 and "000000.png" in gt
    K0, R0, t0 = gt["000000.png"]
    assert K0[0, 0] == pytest.approx(707.0912) and K0[1, 2] == pytest.approx(183.1104)
    assert np.allclose(R0, np.eye(3), atol=1e-6) and np.allclose(t0, 0, atol=1e-6)
    # The car drives forward: the last frame's centre is ahead (+z) of the first.
    _, R, t = gt["000050.png"]
    assert (-R.T @ t)[2] > 5.0


def test_real_strecha_fountain() -> None:
    folder = DATASETS / "strecha-fountain-P11" / "gt"
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent")
    gt = read_gt(folder)
    assert len(gt) == 11 and "0000.jpg" in gt
    for Kg, R, t in gt.values():
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-4)
        assert np.linalg.det(R) == pytest.approx(1, abs=1e-4)
        assert Kg[0, 0] > 2000 and t.shape == (3,)
    res = evaluate_poses(gt, gt)
    assert res["rotation_error_deg"]["max"] < 1e-6 and res["auc"][1] == pytest.approx(100)
