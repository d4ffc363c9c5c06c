"""Options: the documented defaults file, config loading, validation, CLI flags."""

import subprocess
import sys

import pytest
import yaml
from conftest import ROOT
from typer.testing import CliRunner

from sfm_cli.cli import app
from sfm_cli.errors import SfmError
from sfm_cli.options import CameraOptions, default_config_text, load_config


def test_default_yaml_documents_every_option_with_its_default():
    assert (ROOT / "configs" / "default.yaml").read_text() == default_config_text()
    loaded = load_config(ROOT / "configs" / "default.yaml")
    assert loaded == load_config(None)


def test_presets_load_and_change_what_they_say():
    video = load_config(ROOT / "configs" / "video.yaml")
    assert video.match.pairs == "sequential" and video.camera.single_camera is True
    assert load_config(ROOT / "configs" / "calibrated.yaml").camera.camera_model == "PINHOLE"


def test_unknown_section_or_option_is_an_error_naming_the_file(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"match": {"ratioo": 0.7}}))
    with pytest.raises(SfmError, match="c.yaml.*match.ratioo"):
        load_config(path)
    path.write_text(yaml.safe_dump({"matcher": {}}))
    with pytest.raises(SfmError, match="unknown section"):
        load_config(path)


@pytest.mark.parametrize("model,params,message", [
    ("PINHOLE", "600,320,240", "3 values but PINHOLE takes 4"),
    ("SIMPLE_RADIAL", "-600,320,240,0", "positive"),
    ("PINHOLE", "0,600,320,240", "positive"),
    ("FISHEYE9", "1,2,3", "unknown camera model"),
    ("PINHOLE", "a,b,c,d", "not a comma-separated list"),
])
def test_camera_params_are_validated(model, params, message):
    with pytest.raises(SfmError, match=message):
        CameraOptions(camera_model=model, camera_params=params).check()


def test_the_cli_starts_without_numpy():
    """Options are parsed before numpy loads: `sfm --help` stays quick, and a Ctrl-C soon
    after the start meets the CLI's handler (tests/test_interruption.py)."""
    code = "import sys, sfm_cli.cli; sys.exit('numpy' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT).returncode == 0


def test_flags_override_the_config_file_and_are_saved(tmp_path):
    config = tmp_path / "c.yaml"
    config.write_text(yaml.safe_dump({"match": {"ratio": 0.7, "min_inliers": 20}}))
    ws = tmp_path / "ws"
    result = CliRunner().invoke(app, ["match", "-w", str(ws), "--config", str(config),
                                      "--ratio", "0.6"])
    # The stage fails (no features yet), but only after the options were resolved and saved.
    assert result.exit_code == 1
    saved = yaml.safe_load((ws / "config.yaml").read_text())
    assert saved["match"]["ratio"] == 0.6 and saved["match"]["min_inliers"] == 20


def test_help_shows_defaults():
    result = CliRunner().invoke(app, ["run", "--help"], terminal_width=200)
    assert result.exit_code == 0
    assert "--max-image-size" in result.output and "3200" in result.output
    assert "--init-min-inliers" in result.output
