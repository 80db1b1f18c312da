"""``bundlebody benchmark mocap``: its options checked with one-line errors, its settings file applied whole."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from bundlebody.cli import app


def test_benchmark_mocap_bad_focal_is_a_one_line_error(shared_data):
    seq = shared_data / "mocap" / "npz" / "hdm05" / "HDM_dg_squat1Reps_027_120.npz"
    result = CliRunner().invoke(app, ["benchmark", "mocap", str(seq), "--focal", "wide", "--quiet"])
    assert result.exit_code == 2 and "--focal" in result.output and "wide" in result.output


def test_benchmark_mocap_config_sets_the_solver_too(shared_data, tmp_path):
    """``benchmark mocap --config`` applies the file's [solver] table as well as [energy] (it used to drop it)."""
    seq = shared_data / "mocap" / "npz" / "hdm05" / "HDM_dg_squat1Reps_027_120.npz"
    cfg = tmp_path / "s.toml"
    cfg.write_text("[energy]\nhuber_2d = 4.0\n[solver]\nmax_iterations = 2\n")
    out = tmp_path / "b.json"
    result = CliRunner().invoke(app, ["benchmark", "mocap", str(seq), "--rows", "init,E_R+E_P+E_T", "--max-frames", "10",
                                      "--config", str(cfg), "--json", str(out), "--quiet"])  # fmt: skip
    assert result.exit_code == 0, result.output
    settings = json.loads(out.read_text())["settings"]
    assert settings["solver"]["max_iterations"] == 2 and settings["energy"]["huber_2d"] == 4.0


@pytest.mark.parametrize("frames", ["0", "-5"])
def test_benchmark_mocap_max_frames_must_be_positive(shared_data, frames):
    seq = shared_data / "mocap" / "npz" / "hdm05" / "HDM_dg_squat1Reps_027_120.npz"
    result = CliRunner().invoke(app, ["benchmark", "mocap", str(seq), "--max-frames", frames, "--quiet"])
    assert result.exit_code == 2 and "--max-frames" in result.output and "positive" in result.output
