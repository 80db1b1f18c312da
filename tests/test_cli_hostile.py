"""The command line's own checks and texts (issue 14): option ranges, --out before any work, help strings
whose square brackets survive the help formatter, no Warp banner. Every error is one line, exit code 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bundlebody.cli import app
from cli_output import one_line_error

runner = CliRunner()
WIDE = {"COLUMNS": "400"}


def _coco(path: Path) -> Path:
    kp = []
    for k in range(17):
        kp += [200.0 + 5 * k, 100.0 + 20 * k, 0.9]
    path.write_text(json.dumps([{"image_id": t, "category_id": 1, "keypoints": kp, "score": 0.9} for t in range(3)]))
    return path



def _help(*command: str) -> str:
    result = runner.invoke(app, [*command, "--help"], env=WIDE)
    assert result.exit_code == 0, result.output
    return " ".join(result.output.replace("│", " ").split())


def test_help_keeps_square_brackets():
    assert "TOML file with [energy] and [solver] overrides" in _help("fit")
    assert "pip install 'bundlebody[yolo]'" in _help("detect")
    assert "TOML file with [energy] and [solver] overrides" in _help("benchmark", "mocap")


def test_help_texts_are_current():
    export = _help("export")
    assert "perspective fit" in export and "focal_px" in export and "own focal length" in export
    view = _help("view")
    assert "no video decoding" not in view and "NOT SUPPORTED YET" in view
    assert "1-65535" in view


@pytest.mark.parametrize("value", ["-1", "0"])
def test_max_iters_must_be_positive(tmp_path, value):
    result = runner.invoke(app, ["fit", str(_coco(tmp_path / "c.json")), "--out", str(tmp_path / "o"), "--max-iters", value])
    one_line_error(result, "--max-iters", value)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("port", ["70000", "-1", "65536"])
def test_view_port_range(tmp_path, port):
    result = runner.invoke(app, ["view", str(tmp_path / "fits.npz"), "--serve", "--port", port])
    one_line_error(result, "--port", port)


def test_fit_out_is_an_existing_file_or_under_one(tmp_path):
    coco = _coco(tmp_path / "c.json")
    blocker = tmp_path / "taken.txt"
    blocker.write_text("mine")
    one_line_error(runner.invoke(app, ["fit", str(coco), "--out", str(blocker)]), "--out", "not a folder")
    one_line_error(runner.invoke(app, ["fit", str(coco), "--out", str(blocker / "run")]), "--out", "is a file")
    assert blocker.read_text() == "mine"


def test_detect_out_is_a_folder_or_under_a_file(tmp_path):
    video = tmp_path / "v.mp4"
    video.write_bytes(b"")
    folder = tmp_path / "detections.npz"
    folder.mkdir()
    one_line_error(runner.invoke(app, ["detect", str(video), "--out", str(folder)]), "--out", "is a folder")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    one_line_error(runner.invoke(app, ["detect", str(video), "--out", str(blocker / "d.npz")]), "--out", "is a file")


def test_view_and_report_out_checked(tmp_path):
    folder = tmp_path / "page.html"
    folder.mkdir()
    one_line_error(runner.invoke(app, ["view", str(tmp_path / "fits.npz"), "--out", str(folder)]), "--out", "is a folder")
    one_line_error(runner.invoke(app, ["report", str(tmp_path), "--out", str(folder)]), "--out", "is a folder")


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into any folder")
def test_out_not_writable(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        result = runner.invoke(app, ["fit", str(_coco(tmp_path / "c.json")), "--out", str(locked / "run")])
        one_line_error(result, "--out", "permission denied")
    finally:
        locked.chmod(0o755)


def test_bad_config_and_prior_are_one_line(tmp_path):
    coco = _coco(tmp_path / "c.json")
    binary = tmp_path / "settings.toml"
    binary.write_bytes(bytes(range(256)))
    for config, fragment in ((binary, "not UTF-8"), (tmp_path, "folder")):
        result = runner.invoke(app, ["fit", str(coco), "--out", str(tmp_path / "o"), "--config", str(config), "--quiet"])
        one_line_error(result, fragment)
    energy = tmp_path / "energy.toml"
    energy.write_text("energy = 3\n")
    one_line_error(runner.invoke(app, ["fit", str(coco), "--out", str(tmp_path / "o"), "--config", str(energy)]), "[energy]")


def test_no_warp_banner(tmp_path):
    """A command that loads Anny (whose skinning initialises warp) prints nothing about CUDA."""
    out = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "bundlebody.cli", "fit", str(_coco(tmp_path / "c.json")), "--out", str(out),
         "--solver", "none", "--init", "rest", "--quiet"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "Warp" not in result.stderr and "CUDA" not in result.stderr and "Warp" not in result.stdout, result.stderr
    assert (out / "fits.npz").exists()


def test_bad_detect_every_and_a_degenerate_person_are_one_line_errors(tmp_path):
    """--detect-every out of range is refused before anything is loaded; a person whose keypoints all sit on
    one point (a multi-person file) names the file and the track."""
    video = tmp_path / "v.mp4"
    video.write_bytes(b"")
    for value in ("0", "20000"):
        for command in (["fit", str(video), "--out", str(tmp_path / "o")], ["detect", str(video), "--out", str(tmp_path / "d.npz")]):
            result = runner.invoke(app, [*command, "--detect-every", value])
            assert result.exit_code != 0 and "--detect-every" in result.output and "10,000" in result.output
            assert len(result.output.strip().splitlines()) == 1
    entries = []
    for t in range(12):
        entries.append({"image_id": t, "category_id": 1, "keypoints": [100.0 + t, 200.0, 0.9] * 17, "score": 0.9})
        entries.append({"image_id": t, "category_id": 1, "keypoints": [400.0 + t, 200.0, 0.9] * 17, "score": 0.8})
    path = tmp_path / "two.json"
    path.write_text(json.dumps(entries))
    result = runner.invoke(app, ["fit", str(path), "--out", str(tmp_path / "o2"), "--quiet"])
    assert result.exit_code != 0 and str(path) in result.output and "track 0" in result.output
    assert not (tmp_path / "o2" / "summary.json").exists()
