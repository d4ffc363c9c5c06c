"""COLMAP model and PLY I/O: our own round trips, and pycolmap as the independent reader/writer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from sfm_cli.errors import SfmError
from sfm_cli.io.colmap_model import read_model, write_model
from sfm_cli.io.ply import read_ply, write_ply
from sfm_cli.scene.reconstruction import Camera, Image, Reconstruction


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def synthetic_reconstruction(seed: int = 0) -> Reconstruction:
    """2 cameras, 4 images (non-contiguous ids), 50 points with gaps in their ids."""
    rng = np.random.default_rng(seed)
    cameras = {
        1: Camera(1, "SIMPLE_RADIAL", 640, 480, [500.0, 320.5, 240.25, -0.031]),
        3: Camera(3, "OPENCV", 1024, 768, [800.1, 801.7, 512.3, 383.9, 0.01, -0.002, 1e-4, -3e-5]),
    }
    num_kp = {2: 80, 5: 70, 6: 90, 9: 75}
    images = {
        iid: Image(iid, f"img_{iid:03d}.jpg", 1 if iid < 6 else 3, random_rotation(rng),
                   rng.normal(size=3) * 3, rng.uniform(0, 600, size=(n, 2)))
        for iid, n in num_kp.items()
    }
    rec = Reconstruction(cameras=cameras, images=images)
    free = {iid: list(rng.permutation(n)) for iid, n in num_kp.items()}  # unused keypoints
    obs_point, obs_image, obs_kp = [], [], []
    for p in range(60):
        for iid in rng.choice(list(num_kp), size=rng.integers(2, 5), replace=False):
            obs_point.append(p)
            obs_image.append(int(iid))
            obs_kp.append(int(free[iid].pop()))
    rec.add_points(rng.normal(size=(60, 3)) * 10, rng.integers(0, 256, (60, 3)),
                   rng.uniform(0.1, 2, 60), obs_point, obs_image, obs_kp)
    keep = np.ones(60, bool)
    keep[rng.choice(60, 10, replace=False)] = False
    rec.keep_points(keep)  # leaves 50 points whose ids are not 1..50
    return rec


def tracks(rec: Reconstruction) -> set[tuple[int, int, int]]:
    return set(zip(rec.point_ids[rec.obs_point].tolist(), rec.obs_image.tolist(),
                   rec.obs_keypoint.tolist(), strict=True))


def by_id(rec: Reconstruction, values: np.ndarray) -> np.ndarray:
    return values[np.argsort(rec.point_ids)]


def assert_same(a: Reconstruction, b: Reconstruction, tol: float) -> None:
    assert a.cameras.keys() == b.cameras.keys()
    for cid, cam in a.cameras.items():
        other = b.cameras[cid]
        assert (cam.model, cam.width, cam.height) == (other.model, other.width, other.height)
        np.testing.assert_allclose(other.params, cam.params, rtol=tol, atol=0)
    assert a.images.keys() == b.images.keys()
    for iid, img in a.images.items():
        other = b.images[iid]
        assert (img.name, img.camera_id) == (other.name, other.camera_id)
        np.testing.assert_allclose(other.R, img.R, atol=tol)
        np.testing.assert_allclose(other.t, img.t, atol=tol)
        np.testing.assert_allclose(other.keypoints, img.keypoints, atol=tol)
        np.testing.assert_array_equal(b.point3d_ids_of(iid), a.point3d_ids_of(iid))
    np.testing.assert_array_equal(np.sort(b.point_ids), np.sort(a.point_ids))
    np.testing.assert_allclose(by_id(b, b.xyz), by_id(a, a.xyz), atol=tol)
    np.testing.assert_array_equal(by_id(b, b.rgb), by_id(a, a.rgb))
    np.testing.assert_allclose(by_id(b, b.errors), by_id(a, a.errors), atol=tol)
    assert tracks(b) == tracks(a)


def test_synthetic_reconstruction_is_what_the_tests_claim() -> None:
    rec = synthetic_reconstruction()
    assert rec.num_points == 50 and rec.point_ids.max() > 50
    assert set(rec.track_lengths()) <= {2, 3, 4}
    for iid, img in rec.images.items():
        assert 0 < (rec.point3d_ids_of(iid) >= 0).sum() < len(img.keypoints)


def test_binary_round_trip_is_exact(tmp_path: Path) -> None:
    rec = synthetic_reconstruction()
    write_model(rec, tmp_path / "0")
    assert sorted(p.name for p in (tmp_path / "0").iterdir()) == [
        "cameras.bin", "images.bin", "points3D.bin"]
    assert_same(rec, read_model(tmp_path / "0"), tol=1e-12)


def test_text_round_trip(tmp_path: Path) -> None:
    rec = synthetic_reconstruction()
    write_model(rec, tmp_path / "0", text=True)
    folder = tmp_path / "0"
    assert sorted(p.name for p in folder.iterdir()) == ["cameras.txt", "images.txt",
                                                        "points3D.txt"]
    assert (folder / "cameras.txt").read_text().startswith(
        "# Camera list with one line of data per camera:\n")
    assert "# Number of images: 4, mean observations per image:" in (
        folder / "images.txt").read_text()
    assert "# Number of points: 50, mean track length:" in (folder / "points3D.txt").read_text()
    assert_same(rec, read_model(folder), tol=1e-9)


@pytest.mark.parametrize("text", [False, True])
def test_empty_model_and_image_without_keypoints(tmp_path: Path, text: bool) -> None:
    write_model(Reconstruction(), tmp_path / "empty", text=text)
    empty = read_model(tmp_path / "empty")
    assert not empty.cameras and not empty.images and empty.num_points == 0
    rec = Reconstruction(cameras={1: Camera(1, "PINHOLE", 10, 10, [9.0, 9.5, 5.0, 5.0])},
                         images={4: Image(4, "a.jpg", 1, np.eye(3), [1, 2, 3], np.zeros((0, 2)))})
    write_model(rec, tmp_path / "one", text=text)
    assert_same(rec, read_model(tmp_path / "one"), tol=0)


def test_binary_preferred_and_rewrite_replaces_the_model(tmp_path: Path) -> None:
    rec = synthetic_reconstruction()
    folder = tmp_path / "0"
    write_model(rec, folder, text=True)
    write_model(rec, folder)  # the old text files are gone: the folder was swapped whole
    assert not list(folder.glob("*.txt"))
    other = synthetic_reconstruction(seed=5)
    write_model(other, tmp_path / "t", text=True)
    for p in (tmp_path / "t").iterdir():
        p.rename(folder / p.name)  # both formats, different content: binary wins
    assert_same(rec, read_model(folder), tol=1e-12)


def test_failed_write_leaves_the_old_model(tmp_path: Path) -> None:
    rec = synthetic_reconstruction()
    write_model(rec, tmp_path / "0")
    bad = synthetic_reconstruction()
    bad.cameras[3].model = "NO_SUCH_MODEL"
    with pytest.raises(SfmError, match="NO_SUCH_MODEL"):
        write_model(bad, tmp_path / "0")
    assert_same(rec, read_model(tmp_path / "0"), tol=1e-12)
    assert [p.name for p in tmp_path.iterdir()] == ["0"]  # no temporary left behind


@pytest.mark.parametrize("text", [False, True])
def test_pycolmap_reads_what_we_write(tmp_path: Path, text: bool) -> None:
    rec = synthetic_reconstruction()
    write_model(rec, tmp_path / "0", text=text)
    ref = pycolmap.Reconstruction(tmp_path / "0")
    assert ref.num_cameras() == 2 and ref.num_reg_images() == 4
    for cid, cam in rec.cameras.items():
        assert ref.camera(cid).model.name == cam.model
        assert (ref.camera(cid).width, ref.camera(cid).height) == (cam.width, cam.height)
        np.testing.assert_allclose(ref.camera(cid).params, cam.params, rtol=1e-15)
    for iid, img in rec.images.items():
        image = ref.image(iid)
        assert image.has_pose and image.name == img.name and image.camera_id == img.camera_id
        pose = image.cam_from_world()
        np.testing.assert_allclose(pose.rotation.matrix(), img.R, atol=1e-12)
        np.testing.assert_allclose(pose.translation, img.t, atol=1e-12)
        np.testing.assert_allclose([p.xy for p in image.points2D], img.keypoints, atol=1e-12)
        ids = [p.point3D_id if p.has_point3D() else -1 for p in image.points2D]
        np.testing.assert_array_equal(ids, rec.point3d_ids_of(iid))
    assert set(ref.point3D_ids()) == set(rec.point_ids.tolist())
    ref_tracks = set()
    for row, pid in enumerate(rec.point_ids.tolist()):
        point = ref.point3D(pid)
        np.testing.assert_allclose(point.xyz, rec.xyz[row], atol=1e-12)
        np.testing.assert_array_equal(point.color, rec.rgb[row])
        assert point.error == pytest.approx(rec.errors[row], abs=1e-12)
        ref_tracks |= {(pid, el.image_id, el.point2D_idx) for el in point.track.elements}
    assert ref_tracks == tracks(rec)


def pycolmap_model(seed: int) -> pycolmap.Reconstruction:
    """A synthetic pycolmap model with 2-camera rigs, one frame (2 images) deregistered."""
    pycolmap.set_random_seed(seed)
    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=2, num_cameras_per_rig=2, num_frames_per_rig=3, num_points3D=50)
    ref = pycolmap.synthesize_dataset(options)
    ref.deregister_frame(sorted(ref.reg_frame_ids())[0])
    rng = np.random.default_rng(seed)
    for point in ref.points3D.values():  # synthetic colours and errors are all zero
        point.color = rng.integers(0, 256, 3).astype(np.uint8)
        point.error = rng.uniform(0.1, 2)
    return ref


@pytest.mark.parametrize("text", [False, True])
def test_we_read_what_pycolmap_writes(tmp_path: Path, text: bool) -> None:
    ref = pycolmap_model(seed=3)
    assert ref.num_images() == 12 and ref.num_reg_images() == 10
    (tmp_path / "0").mkdir()
    (ref.write_text if text else ref.write_binary)(tmp_path / "0")
    assert (tmp_path / "0" / ("frames.txt" if text else "frames.bin")).exists()
    rec = read_model(tmp_path / "0")

    # Only registered images are in the files; poses compose rig and sensor poses.
    assert set(rec.images) == set(ref.reg_image_ids())
    for iid, img in rec.images.items():
        image = ref.image(iid)
        pose = image.cam_from_world()
        np.testing.assert_allclose(img.R, pose.rotation.matrix(), atol=1e-12)
        np.testing.assert_allclose(img.t, pose.translation, atol=1e-12)
        assert (img.name, img.camera_id) == (image.name, image.camera_id)
        np.testing.assert_allclose(img.keypoints, [p.xy for p in image.points2D], atol=1e-12)
    for cid, cam in ref.cameras.items():
        assert rec.cameras[cid].model == cam.model.name
        np.testing.assert_allclose(rec.cameras[cid].params, cam.params, rtol=1e-15)
    assert set(rec.point_ids.tolist()) == set(ref.point3D_ids())
    for row, pid in enumerate(rec.point_ids.tolist()):
        point = ref.point3D(pid)
        np.testing.assert_allclose(rec.xyz[row], point.xyz, atol=1e-12)
        np.testing.assert_array_equal(rec.rgb[row], point.color)
        assert rec.errors[row] == pytest.approx(point.error, abs=1e-12)
    ref_tracks = {(pid, el.image_id, el.point2D_idx)
                  for pid, point in ref.points3D.items() for el in point.track.elements}
    assert tracks(rec) == ref_tracks and len(ref_tracks) > 100


def test_missing_model_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(SfmError, match="does not exist"):
        read_model(tmp_path / "nope")
    write_model(synthetic_reconstruction(), tmp_path / "0")
    (tmp_path / "0" / "points3D.bin").unlink()
    with pytest.raises(SfmError, match=r"0/points3D\.bin: missing"):
        read_model(tmp_path / "0")


@pytest.mark.parametrize("name", ["cameras.bin", "images.bin", "points3D.bin"])
def test_truncated_binary_raises_naming_the_file(tmp_path: Path, name: str) -> None:
    write_model(synthetic_reconstruction(), tmp_path / "0")
    path = tmp_path / "0" / name
    data = path.read_bytes()
    for cut in np.unique(np.linspace(0, len(data) - 1, 40).astype(int)):
        path.write_bytes(data[:cut])
        with pytest.raises(SfmError, match=rf"{name}: truncated at byte {cut}\b"):
            read_model(tmp_path / "0")
    path.write_bytes(data + b"\0\0\0")
    with pytest.raises(SfmError, match=rf"{name}: 3 unexpected bytes"):
        read_model(tmp_path / "0")


def test_corrupted_track_raises(tmp_path: Path) -> None:
    write_model(synthetic_reconstruction(), tmp_path / "0")
    path = tmp_path / "0" / "points3D.bin"
    data = bytearray(path.read_bytes())
    # The first point's first track element: count (8), point header (51), image id (4).
    data[8 + 51 + 4:8 + 51 + 8] = (10_000).to_bytes(4, "little")  # not a keypoint
    path.write_bytes(bytes(data))
    with pytest.raises(SfmError, match=r"points3D\.bin: track element .* point2D 10000"):
        read_model(tmp_path / "0")


def test_corrupted_text_raises_with_line(tmp_path: Path) -> None:
    write_model(synthetic_reconstruction(), tmp_path / "0", text=True)
    path = tmp_path / "0" / "images.txt"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-1]) + "\n")  # the last POINTS2D line is gone
    with pytest.raises(SfmError, match=rf"images\.txt:{len(lines) - 1}: .*truncated"):
        read_model(tmp_path / "0")
    lines[4] = lines[4].replace(" ", " x", 1)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(SfmError, match=r"images\.txt:5: cannot parse"):
        read_model(tmp_path / "0")


def test_ply_round_trip_and_header(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    xyz = rng.normal(size=(123, 3)) * 50
    rgb = rng.integers(0, 256, (123, 3)).astype(np.uint8)
    path = tmp_path / "points.ply"
    write_ply(path, xyz, rgb)
    data = path.read_bytes()
    header, body = data.split(b"end_header\n", 1)
    assert header.decode().splitlines() == [
        "ply", "format binary_little_endian 1.0", "element vertex 123",
        "property float x", "property float y", "property float z",
        "property uchar red", "property uchar green", "property uchar blue"]
    assert len(body) == 123 * 15
    xyz2, rgb2 = read_ply(path)
    np.testing.assert_array_equal(xyz2, xyz.astype(np.float32))
    np.testing.assert_array_equal(rgb2, rgb)

    ref = pycolmap.Reconstruction()
    ref.import_PLY(path)  # an independent reader agrees on count, positions and colours
    points = sorted(ref.points3D.values(), key=lambda p: tuple(p.xyz))
    order = np.lexsort(xyz2.T[::-1])
    np.testing.assert_allclose([p.xyz for p in points], xyz2[order], rtol=1e-7)
    np.testing.assert_array_equal([p.color for p in points], rgb2[order])

    path.write_bytes(data[:-1])
    with pytest.raises(SfmError, match="truncated"):
        read_ply(path)


def test_read_ply_of_pycolmap_export(tmp_path: Path) -> None:
    ref = pycolmap_model(seed=4)
    ref.export_PLY(tmp_path / "ref.ply")
    xyz, rgb = read_ply(tmp_path / "ref.ply")
    ids = sorted(ref.point3D_ids())
    assert len(xyz) == len(ids)
    expect = np.array([ref.point3D(i).xyz for i in ids])
    order = np.lexsort(xyz.T[::-1])
    np.testing.assert_allclose(xyz[order], expect[np.lexsort(expect.T[::-1])], rtol=1e-6)
    colours = {tuple(ref.point3D(i).color) for i in ids}
    assert {tuple(c) for c in rgb.tolist()} == colours
