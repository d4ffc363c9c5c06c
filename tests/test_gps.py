"""GPS: WGS84 -> ECEF -> ENU, EXIF GPS read at detection, and `sfm align` (--gps, --ref)."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest
from conftest import SAMPLE, copy_workspace, detect_images, sfm
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

from sfm_cli.errors import SfmError
from sfm_cli.geometry.geodesy import (
    WGS84_A,
    WGS84_B,
    WGS84_E2,
    ecef_to_geodetic,
    enu_to_geodetic,
    geodetic_to_ecef,
    geodetic_to_enu,
)
from sfm_cli.geometry.rotation import angle_axis_to_rotmat
from sfm_cli.io.colmap_model import read_model
from sfm_cli.io.features import group_name, read_features
from sfm_cli.io.images import read_exif
from sfm_cli.options import Options
from sfm_cli.workspace import Workspace

ZURICH = np.array([47.3769, 8.5417, 408.0])


# --- geodesy ---------------------------------------------------------------------------------

def test_ecef_of_known_points() -> None:
    np.testing.assert_allclose(geodetic_to_ecef([[0, 0, 0], [0, 90, 100], [90, 0, 0],
                                                 [-90, 0, -50]]),
                               [[WGS84_A, 0, 0], [0, WGS84_A + 100, 0], [0, 0, WGS84_B],
                                [0, 0, -WGS84_B + 50]], atol=1e-6)
    assert WGS84_B == pytest.approx(6356752.314245, abs=1e-6)  # the standard's polar radius


def test_enu_of_a_point_1_km_north_and_1_km_east() -> None:
    """1 km along the meridian (its radius of curvature M) is 1 km north, 7.8 cm below the
    tangent plane (d^2 / 2R); 1 km along the parallel is 1 km east, and as far below, and
    8.5 cm north of it (the parallel curves towards the pole: d^2 tan(lat) / 2N)."""
    lat = np.radians(ZURICH[0])
    w = 1.0 - WGS84_E2 * np.sin(lat) ** 2
    M = WGS84_A * (1.0 - WGS84_E2) / w**1.5 + ZURICH[2]
    N = WGS84_A / np.sqrt(w) + ZURICH[2]
    north = ZURICH + [np.degrees(1000.0 / M), 0.0, 0.0]
    east = ZURICH + [0.0, np.degrees(1000.0 / (N * np.cos(lat))), 0.0]
    e, n, u = geodetic_to_enu(north, ZURICH)[0]
    assert abs(e) < 1e-6 and n == pytest.approx(1000.0, abs=2e-3)
    assert u == pytest.approx(-1000.0**2 / (2 * M), abs=2e-3)
    e, n, u = geodetic_to_enu(east, ZURICH)[0]
    assert e == pytest.approx(1000.0, abs=2e-3)
    assert n == pytest.approx(1000.0**2 * np.tan(lat) / (2 * N), abs=2e-3)
    assert u == pytest.approx(-1000.0**2 / (2 * N), abs=2e-3)
    np.testing.assert_allclose(geodetic_to_enu(ZURICH, ZURICH), [[0, 0, 0]], atol=1e-8)


def test_geodetic_ecef_enu_round_trips() -> None:
    rng = np.random.default_rng(0)
    lla = np.column_stack([rng.uniform(-89.9, 89.9, 200), rng.uniform(-180, 180, 200),
                           rng.uniform(-400, 9000, 200)])
    back = ecef_to_geodetic(geodetic_to_ecef(lla))
    np.testing.assert_allclose(back[:, :2], lla[:, :2], atol=1e-10)  # degrees: ~0.01 mm
    np.testing.assert_allclose(back[:, 2], lla[:, 2], atol=1e-6)
    enu = rng.uniform(-5000, 5000, (50, 3))
    np.testing.assert_allclose(geodetic_to_enu(enu_to_geodetic(enu, ZURICH), ZURICH), enu,
                               atol=1e-6)


# --- EXIF GPS --------------------------------------------------------------------------------

def _rational(value: float) -> IFDRational:
    return IFDRational(round(value * 10000), 10000)


def gps_exif(lat: float, lon: float, alt: float | None) -> Image.Exif:
    """EXIF with a GPS IFD as cameras write it: degrees, minutes, seconds and refs."""
    exif = Image.Exif()
    gps = exif.get_ifd(0x8825)
    for ref_tag, tag, value, refs in ((1, 2, lat, "NS"), (3, 4, lon, "EW")):
        a = abs(value)
        d, m = int(a), int((a - int(a)) * 60)
        gps[ref_tag] = refs[value < 0]
        gps[tag] = (IFDRational(d), IFDRational(m), _rational((a - d - m / 60) * 3600))
    if alt is not None:
        gps[5] = b"\x01" if alt < 0 else b"\x00"
        gps[6] = _rational(abs(alt))
    return exif


@pytest.mark.parametrize("lat, lon, alt", [(47.3769, 8.5417, 408.25), (-33.8568, 151.2153,
                                                                         -12.5),
                                            (40.0, -105.25, None)])
def test_exif_gps_is_read_back(lat: float, lon: float, alt: float | None) -> None:
    buf = io.BytesIO()
    Image.new("RGB", (64, 48)).save(buf, "JPEG", exif=gps_exif(lat, lon, alt))
    got = read_exif(buf.getvalue(), 64, 48).gps
    assert got[0] == pytest.approx(lat, abs=1e-7) and got[1] == pytest.approx(lon, abs=1e-7)
    assert np.isnan(got[2]) if alt is None else got[2] == pytest.approx(alt, abs=1e-4)
    plain = io.BytesIO()
    Image.new("RGB", (64, 48)).save(plain, "JPEG")
    assert read_exif(plain.getvalue(), 64, 48).gps is None


def test_detect_writes_the_gps_of_each_image_into_features_h5(tmp_path: Path) -> None:
    images = tmp_path / "images"
    images.mkdir()
    for k, name in enumerate(("view00.jpg", "view01.jpg")):
        with Image.open(SAMPLE / "images" / name) as im:
            im.save(images / name, exif=gps_exif(47.0 + k * 1e-4, 8.0, 400.0 + k), quality=95)
    shutil.copy(SAMPLE / "images" / "view02.jpg", images)  # no GPS
    opts = Options()
    opts.detect.jobs = 1
    ws = Workspace(tmp_path / "ws")
    report = detect_images(ws, images, opts)
    assert report["counts"]["gps_images"] == 2
    fs = read_features(ws.features_path, descriptors=False)
    np.testing.assert_allclose(fs.images["view01.jpg"].gps, (47.0001, 8.0, 401.0), atol=1e-7)
    assert fs.images["view02.jpg"].gps is None
    again = detect_images(ws, images, opts)  # re-used images keep their position
    assert again["counts"]["reused"] == 3 and again["counts"]["gps_images"] == 2


# --- sfm align -------------------------------------------------------------------------------

TRUE_SCALE = 20.0  # metres per model unit
TRUE_R = angle_axis_to_rotmat(np.array([0.3, -0.5, 1.2]))
TRUE_T = np.array([15.0, -40.0, 3.0])


def _enu_of(centres: np.ndarray, seed: int = 0, noise: float = 0.05) -> np.ndarray:
    """Where the cameras really are (metres), measured with noise; camera 3 off by 30 m."""
    rng = np.random.default_rng(seed)
    enu = TRUE_SCALE * centres @ TRUE_R.T + TRUE_T + rng.normal(0, noise, centres.shape)
    enu[3] += [30.0, 0.0, 0.0]
    return enu


def _model_centres(folder: Path) -> dict[str, np.ndarray]:
    return {im.name: im.center for im in read_model(folder).images.values()}


def test_align_to_gps_with_noise_and_an_outlier(sample_ws: Path, tmp_path: Path) -> None:
    ws = copy_workspace(sample_ws, tmp_path / "ws")
    centres = _model_centres(ws / "sparse" / "0")
    names = sorted(centres)
    enu = _enu_of(np.array([centres[n] for n in names]))
    lla = enu_to_geodetic(enu, ZURICH)
    with h5py.File(ws / "features.h5", "r+") as f:
        for name, position in zip(names, lla):
            f["images"][group_name(name)].attrs["gps"] = position
    sfm("align", "-w", ws, "--gps", "--max-error", "2", "-q", code=0)

    report = json.loads((ws / "reports" / "align.json").read_text())
    origin = [report["origin"][k] for k in ("latitude", "longitude", "altitude")]
    np.testing.assert_allclose(origin, lla.mean(axis=0), atol=1e-9)
    assert report["scale"] == pytest.approx(TRUE_SCALE, rel=2e-3)
    assert report["counts"] == {"images": 10, "with_position": 10, "inliers": 9,
                                "outliers": 1}
    assert not report["residuals"][names[3]]["inlier"]
    assert report["residuals"][names[3]]["error"] == pytest.approx(30.0, abs=1.0)
    assert report["errors"]["inlier_rmse"] < 0.1
    # the model was replaced in place: its centres are now the GPS positions, in ENU metres
    expected = geodetic_to_enu(lla, origin)
    aligned = _model_centres(ws / "sparse" / "0")
    errors = np.linalg.norm(np.array([aligned[n] for n in names]) - expected, axis=1)
    assert np.all(np.delete(errors, 3) < 0.2) and errors[3] > 25
    rec = pycolmap.Reconstruction(ws / "sparse" / "0")  # COLMAP still reads it
    assert rec.num_reg_images() == 10
    # and the points moved with it: the reprojection errors are unchanged
    before = pycolmap.Reconstruction(sample_ws / "sparse" / "0")
    assert rec.compute_mean_reprojection_error() == pytest.approx(
        before.compute_mean_reprojection_error(), rel=1e-6)


def test_align_to_a_reference_file_into_another_folder(sample_ws: Path, tmp_path: Path
                                                       ) -> None:
    ws = copy_workspace(sample_ws, tmp_path / "ws")
    centres = _model_centres(ws / "sparse" / "0")
    names = sorted(centres)
    positions = _enu_of(np.array([centres[n] for n in names]), seed=1)
    ref = tmp_path / "ref.txt"
    ref.write_text("# name x y z\n" + "".join(f"{n} {x:.17g} {y:.17g} {z:.17g}\n" for n, (x, y, z)
                                              in zip(names, positions)))
    sfm("align", "-w", ws, "--ref", ref, "-o", tmp_path / "aligned", "--text", "-q", code=0)
    aligned = _model_centres(tmp_path / "aligned")
    assert (tmp_path / "aligned" / "images.txt").is_file()
    left = _model_centres(ws / "sparse" / "0")  # the final model is left alone
    assert all(np.allclose(left[n], centres[n], atol=1e-12) for n in names)
    errors = {n: np.linalg.norm(aligned[n] - p) for n, p in zip(names, positions)}
    assert max(e for n, e in errors.items() if n != names[3]) < 0.2
    report = json.loads((ws / "reports" / "align.json").read_text())
    assert report["source"] == "ref" and report["counts"]["outliers"] == 1


def test_align_refuses_what_it_cannot_align(sample_ws: Path, tmp_path: Path) -> None:
    from sfm_cli.commands import align

    ws = Workspace(sample_ws)
    with pytest.raises(SfmError, match="no image has an EXIF GPS position"):
        align.run(ws, gps=True, output=tmp_path / "out")
    ref = tmp_path / "ref.txt"
    ref.write_text("view00.jpg 0 0 0\nview01.jpg 1 0\n")
    with pytest.raises(SfmError, match=r"ref.txt, line 2: expected 'name x y z'"):
        align.run(ws, ref=ref, output=tmp_path / "out")
    ref.write_text("view00.jpg 0 0 0\nview01.jpg 1 0 0\nview02.jpg 2 0 0\n")
    with pytest.raises(SfmError, match="lie on a line"):
        align.run(ws, ref=ref, output=tmp_path / "out")
    ref.write_text("view00.jpg 0 0 0\nnot-an-image.jpg 1 0 0\nview02.jpg 2 1 0\n")
    with pytest.raises(SfmError, match="only 2 registered image"):
        align.run(ws, ref=ref, output=tmp_path / "out")
    assert not (tmp_path / "out").exists()


# --- --pairs spatial -------------------------------------------------------------------------

def test_spatial_pairs_are_the_nearest_neighbours() -> None:
    from sfm_cli.features.spatial_pairs import spatial_pairs

    # five cameras along a street, 10 m apart, and one without a position
    names = ["e.jpg", "a.jpg", "c.jpg", "b.jpg", "d.jpg", "nogps.jpg"]
    x = {"a.jpg": 0.0, "b.jpg": 10.0, "c.jpg": 20.0, "d.jpg": 30.0, "e.jpg": 40.0}
    positions = np.array([[x[n], 0.0, 0.0] if n in x else [np.nan] * 3 for n in names])
    assert spatial_pairs(names, positions, 1) == [("a.jpg", "b.jpg"), ("b.jpg", "c.jpg"),
                                                  ("c.jpg", "d.jpg"), ("d.jpg", "e.jpg")]
    two = spatial_pairs(names, positions, 2)
    assert ("a.jpg", "c.jpg") in two and ("a.jpg", "d.jpg") not in two
    assert len(spatial_pairs(names, positions, 10)) == 10  # every pair of the five
    assert spatial_pairs(names, positions[[5, 5, 5, 5, 5, 1]], 3) == []


def test_match_with_spatial_pairs_reads_the_gps_of_features_h5(sample_ws: Path,
                                                                tmp_path: Path) -> None:
    ws = copy_workspace(sample_ws, tmp_path / "ws")
    with h5py.File(ws / "features.h5", "r+") as f:
        names = sorted(f["images"][g].attrs["name"] for g in f["images"])
        for k, name in enumerate(names):  # along a line north, 5 m apart: by name order
            f["images"][group_name(name)].attrs["gps"] = enu_to_geodetic([0, 5.0 * k, 0],
                                                                         ZURICH)[0]
    sfm("match", "-w", ws, "--pairs", "spatial", "--num-neighbors", "2", "-q", code=0)
    report = json.loads((ws / "reports" / "match.json").read_text())
    # the two nearest of an image inside the line are the images before and after it, of the
    # ends the next two: the 9 consecutive pairs and 2 more; re-used from the exhaustive run
    assert report["counts"]["pairs"] == report["counts"]["pairs_reused"] == 9 + 2
