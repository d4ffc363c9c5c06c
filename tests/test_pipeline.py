"""End to end, through the real `sfm` entry point: sample_data and the Middlebury temple."""

import json
import os
import shutil
import subprocess
import time

import numpy as np
import pycolmap
import pytest
from conftest import ROOT, SAMPLE, TEMPLE, copy_workspace, sfm, sfm_command

from sfm_cli.evaluation.metrics import evaluate_poses
from sfm_cli.evaluation.readers import read_gt
from sfm_cli.io.colmap_model import read_model
from sfm_cli.scene.correspondence_graph import GraphCache, load_correspondence_graph
from sfm_cli.workspace import Workspace


def poses(rec):
    return {im.name: (im.R, im.t) for im in rec.images.values()}


def test_sample_data_reconstructs_every_image_accurately(sample_ws):
    rec = read_model(sample_ws / "sparse" / "0")
    gt = read_gt(SAMPLE / "gt")
    result = evaluate_poses(poses(rec), gt)
    assert result["num_registered"] == len(gt) == 10
    assert result["rotation_error_deg"]["median"] < 0.05
    assert result["rotation_error_deg"]["max"] < 0.2
    assert rec.num_points > 2000
    assert rec.errors.mean() < 1.0
    # The known K stays as given.
    cam = next(iter(rec.cameras.values()))
    assert cam.model == "PINHOLE"
    np.testing.assert_allclose(cam.params, [600, 600, 320, 240])


def test_every_stage_writes_its_files_and_report(sample_ws):
    for path in ["features.h5", "matches.h5", "stages/bootstrap/images.bin",
                 "stages/triangulated/points3D.bin", "stages/registered/0/cameras.bin",
                 "sparse/0/points3D.bin", "points.ply", "config.yaml"]:
        assert (sample_ws / path).stat().st_size > 0, path
    for stage in ["detect", "match", "bootstrap", "triangulate", "register", "bundle_adjust"]:
        report = json.loads((sample_ws / "reports" / f"{stage}.json").read_text())
        assert report["timings"] and report["options"], stage
    boot = read_model(sample_ws / "stages" / "bootstrap")
    assert len(boot.images) == 2 and boot.num_points > 100
    # No temporary names are left behind.
    assert not list(sample_ws.rglob(".tmp-*"))


def test_pycolmap_reads_our_final_model(sample_ws):
    ours = read_model(sample_ws / "sparse" / "0")
    theirs = pycolmap.Reconstruction(str(sample_ws / "sparse" / "0"))
    assert theirs.num_reg_images() == len(ours.images)
    assert theirs.num_points3D() == ours.num_points
    for image in theirs.images.values():
        mine = ours.images[image.image_id]
        np.testing.assert_allclose(image.cam_from_world().rotation.matrix(), mine.R, atol=1e-9)


def test_a_second_run_skips_every_stage(sample_ws, tmp_path):
    ws = copy_workspace(sample_ws, tmp_path / "ws")  # the second run writes its run.json
    before = (ws / "sparse" / "0" / "images.bin").stat().st_mtime_ns
    proc = sfm("run", SAMPLE / "images", "-w", ws, "--intrinsics", SAMPLE / "K.txt", code=0)
    report = json.loads((ws / "reports" / "run.json").read_text())
    assert report["ran"] == [], proc.stderr
    assert (ws / "sparse" / "0" / "images.bin").stat().st_mtime_ns == before


def test_a_graph_cache_reads_the_graph_once_until_a_file_changes(sample_ws, tmp_path):
    """What `sfm run` passes to its four mapper stages; without a cache every load reads."""
    for name in ("features.h5", "matches.h5"):
        shutil.copy2(sample_ws / name, tmp_path / name)
    ws = Workspace(tmp_path)
    graphs = GraphCache()
    graph = load_correspondence_graph(ws, graphs)
    assert load_correspondence_graph(ws, graphs) is graph
    assert not graph.keypoints[0].flags.writeable  # shared by the stages: read-only
    uncached = load_correspondence_graph(ws)
    assert uncached is not graph and len(uncached.pairs) == len(graph.pairs)
    stat = ws.matches_path.stat()
    os.utime(ws.matches_path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000))
    reread = load_correspondence_graph(ws, graphs)
    assert reread is not graph and len(reread.pairs) == len(graph.pairs)


def test_register_progress_counts_images_of_all_with_the_time_per_image(sample_ws, tmp_path):
    """The register bar's total is the number of images, it ends at the registered count,
    and its description gives the time per image."""
    from sfm_cli.options import load_config
    from sfm_cli.stages import register
    from sfm_cli.stages.common import StageContext

    class Progress:  # the part of rich's Progress that stages use
        def __init__(self):
            self.total, self.done, self.description = None, 0, ""

        def add_task(self, description, total):
            self.total, self.description = total, description
            return 0

        def update(self, task, description):
            self.description = description

        def advance(self, task, n=1):
            self.done += n

    ws = Workspace(copy_workspace(sample_ws, tmp_path / "ws"))
    progress = Progress()
    register.run(ws, load_config(ws.config_path), StageContext(progress=progress))
    assert progress.total == 10 and progress.done == 10
    assert progress.description.endswith(" s per image)")


def test_info_and_export(sample_ws, tmp_path):
    proc = sfm("info", "-w", sample_ws, code=0)
    assert "10 / 10" in proc.stdout and "PINHOLE" in proc.stdout
    sfm("export", "-w", sample_ws, "--format", "colmap-text", "-o", tmp_path / "text", code=0)
    text = read_model(tmp_path / "text")
    binary = read_model(sample_ws / "sparse" / "0")
    assert (tmp_path / "text" / "images.txt").exists()
    np.testing.assert_allclose(text.xyz, binary.xyz, atol=1e-9)
    sfm("export", "-w", sample_ws, "--format", "ply", "-o", tmp_path / "p.ply", code=0)
    assert (tmp_path / "p.ply").read_bytes().startswith(b"ply\n")


def test_same_seed_gives_byte_identical_models(sample_ws, tmp_path):
    ws = tmp_path / "again"
    sfm("run", SAMPLE / "images", "-w", ws, "--intrinsics", SAMPLE / "K.txt", "-q", code=0)
    for name in ["cameras.bin", "images.bin", "points3D.bin"]:
        assert (ws / "sparse" / "0" / name).read_bytes() == \
            (sample_ws / "sparse" / "0" / name).read_bytes(), name


def test_pipeline_makefile_runs_stages_by_their_dependencies(tmp_path):
    if shutil.which("make") is None:
        pytest.skip("GNU make is not installed")
    ws = tmp_path / "mk"
    sfm_cmd = " ".join(sfm_command())
    args = ["make", "-f", str(ROOT / "scripts" / "pipeline.mk"), f"IMAGES={SAMPLE / 'images'}",
            f"WS={ws}", f"SFM={sfm_cmd}", f"CAMERA=--intrinsics {SAMPLE / 'K.txt'}"]
    first = subprocess.run(args, capture_output=True, text=True, cwd=ROOT)
    assert first.returncode == 0, first.stderr
    assert (ws / "sparse" / "0" / "images.bin").exists()
    second = subprocess.run(args, capture_output=True, text=True, cwd=ROOT)
    assert "Nothing to be done" in second.stdout or "is up to date" in second.stdout
    # Touching matches.h5 re-runs the stages after it, and not detect or match.
    time.sleep(0.01)
    os.utime(ws / "matches.h5")
    third = subprocess.run(args, capture_output=True, text=True, cwd=ROOT)
    assert third.returncode == 0, third.stderr
    assert "sfm_cli bootstrap" in third.stdout and "sfm_cli bundle-adjust" in third.stdout
    assert "sfm_cli detect" not in third.stdout and "sfm_cli match" not in third.stdout


def test_stage_without_its_input_names_the_stage_to_run(tmp_path):
    proc = sfm("match", "-w", tmp_path / "empty")
    assert proc.returncode != 0
    assert "features.h5" in proc.stderr and "sfm detect" in proc.stderr
    proc = sfm("register", "-w", tmp_path / "empty")
    assert proc.returncode != 0 and "sfm triangulate" in proc.stderr


def test_bad_camera_params_and_folders_are_clear_errors(tmp_path):
    proc = sfm("detect", SAMPLE / "images", "-w", tmp_path / "ws", "--camera-model", "PINHOLE",
               "--camera-params", "600,320,240")
    assert proc.returncode != 0 and "3 values" in proc.stderr and "PINHOLE" in proc.stderr
    proc = sfm("detect", tmp_path / "missing", "-w", tmp_path / "ws")
    assert proc.returncode != 0 and "missing" in proc.stderr
    (tmp_path / "empty").mkdir()
    proc = sfm("detect", tmp_path / "empty", "-w", tmp_path / "ws")
    assert proc.returncode != 0 and "empty" in proc.stderr
    assert not (tmp_path / "ws" / "features.h5").exists()


@pytest.mark.skipif(not TEMPLE.exists(), reason=f"{TEMPLE} is not present")
def test_middlebury_temple_with_known_intrinsics(tmp_path):
    gt = read_gt(TEMPLE / "templeSR_par.txt")
    K = next(iter(gt.values()))[0]
    params = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
    ws = tmp_path / "temple"
    sfm("run", TEMPLE / "images", "-w", ws, "--camera-model", "PINHOLE",
        "--camera-params", params, "-q", code=0)
    rec = read_model(ws / "sparse" / "0")
    result = evaluate_poses(poses(rec), gt)
    assert result["num_registered"] >= 15
    assert result["rotation_error_deg"]["median"] <= 0.3
    assert rec.errors.mean() < 1.0
