"""Hostile settings files (``--config``, issue 14): one-line errors naming the file, the table and the field."""

from __future__ import annotations

import math
import os
from dataclasses import replace

import pytest

from bundlebody.config import PRESETS, EnergyWeights, SolverConfig, load_settings
from bundlebody.errors import BundleBodyError


def _load(path):
    return load_settings(path, PRESETS["h36m"], SolverConfig())


def _error(path) -> str:
    with pytest.raises(BundleBodyError) as info:
        _load(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message, message
    return message


@pytest.mark.parametrize(
    "text, fragments",
    [
        ("energy = 3\n", ["[energy]", "must be a table", "3"]),
        ("solver = \"fast\"\n", ["[solver]", "must be a table"]),
        ('[solver]\nmax_iterations = "many"\n', ["[solver]", "max_iterations", "'many'"]),
        ("[solver]\nmax_iterations = -1\n", ["max_iterations", "-1"]),
        ("[solver]\nmax_iterations = 0\n", ["max_iterations", "0"]),
        ("[solver]\nmax_iterations = 2.5\n", ["max_iterations", "2.5"]),
        ("[solver]\nthreads = 0\n", ["threads"]),
        ("[solver]\nrelative_tolerance = nan\n", ["relative_tolerance", "nan"]),
        ("[solver]\ninitial_damping = -1e-3\n", ["initial_damping"]),
        ("[solver]\nexact_curvature_floor = 1.5\n", ["exact_curvature_floor", "from 0 to 1", "1.5"]),
        ("[solver]\nexact_curvature_floor = -0.1\n", ["exact_curvature_floor", "-0.1"]),
        ("[energy]\nlambda_R = nan\n", ["[energy]", "lambda_R", "nan"]),
        ("[energy]\nlambda_J = inf\n", ["lambda_J", "inf"]),
        ("[energy]\nlambda_1 = -5\n", ["lambda_1", "-5"]),
        ("[energy]\ntau_R = nan\n", ["tau_R"]),
        ("[energy]\nhuber_2d = 0\n", ["huber_2d", "positive"]),
        ("[energy]\nreference_image_size = 0.0\n", ["reference_image_size", "positive"]),
        ("[energy]\ninit_trust_m = 0\n", ["init_trust_m", "positive"]),
        ("[energy]\ninit_trust_m = -0.03\n", ["init_trust_m", "positive"]),
        ("[energy]\ninit_trust_m = nan\n", ["init_trust_m", "nan"]),
        ('[energy]\nreprojection = "l2"\n', ["reprojection", "'huber' or 'hinge'"]),
        ("[energy]\nuse_prior = 1\n", ["use_prior", "true or false"]),
        ('[energy]\nlambda_R = "0.5"\n', ["lambda_R", "'0.5'"]),
        ("[energy]\nlambda_R = " + "1" * 400 + "\n", ["lambda_R"]),
        ("[energy]\nlambda_R = " + "1" * 5000 + "\n", ["4300 digits"]),
        # A hex literal has no digit limit in tomllib; its repr past 4300 digits raised ValueError (found by the long fuzz).
        ("[solver]\nrelative_tolerance = 0x" + "9" * 5000 + "\n", ["relative_tolerance", "an integer of 20000 bits"]),
        ("[energy]\nlambda_R = 0x" + "f" * 5000 + "\n", ["lambda_R", "bits"]),
        ("[solver]\nthreads = 0x" + "f" * 5000 + "\n", ["threads", "bits"]),
        ('[energy]\nreprojection = "' + "x" * 5000 + '"\n', ["reprojection", "..."]),
        ("preset = 3\n", ["preset", "3"]),
        ('preset = "coco"\n', ["preset", "coco"]),
    ],
)
def test_bad_values_name_file_table_and_field(tmp_path, text, fragments):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    message = _error(path)
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def test_binary_file(tmp_path):
    path = tmp_path / "settings.toml"
    path.write_bytes(bytes(range(256)) * 4)
    assert "not UTF-8" in _error(path)


def test_folder_fifo_and_device(tmp_path):
    assert "is a folder" in _error(tmp_path)
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    assert "not a regular file" in _error(fifo)  # reading it would block forever
    link = tmp_path / "zero.toml"
    link.symlink_to("/dev/zero")
    assert "not a regular file" in _error(link)


def test_oversized_file(tmp_path):
    path = tmp_path / "huge.toml"
    with open(path, "wb") as f:
        f.truncate(2_000_000)
    assert "at most 1,000,000" in _error(path)


def test_valid_settings_still_apply(tmp_path):
    path = tmp_path / "ok.toml"
    path.write_text('preset = "kinetics"\n[energy]\nlambda_R = 1\ntau_R = 40.0\ninit_trust_m = 0.03\n[solver]\nmax_iterations = 7\nthreads = 2\n')
    weights, solver = _load(path)
    assert weights == replace(PRESETS["kinetics"], lambda_R=1, tau_R=40.0, init_trust_m=0.03)
    assert PRESETS["h36m"].init_trust_m is None and PRESETS["kinetics"].init_trust_m is None
    assert solver == replace(SolverConfig(), max_iterations=7, threads=2)


def test_dataclasses_check_their_fields():
    with pytest.raises(BundleBodyError, match="max_iterations"):
        SolverConfig(max_iterations=-1)
    with pytest.raises(BundleBodyError, match="max_iterations"):
        SolverConfig(max_iterations=True)
    with pytest.raises(BundleBodyError, match="lambda_R"):
        EnergyWeights(lambda_R=math.nan)
    assert EnergyWeights(tau_R=None, camera_translation_cap=None).tau_R is None


def test_fit_settings_layers_preset_terms_file_and_iteration_cap(tmp_path):
    from bundlebody.config import PRESETS, SolverConfig, fit_settings

    weights, solver = fit_settings("h36m")
    assert weights == PRESETS["h36m"] and solver == SolverConfig()
    toml = tmp_path / "s.toml"
    toml.write_text("[energy]\nlambda_I = 3.0\n[solver]\nmax_iterations = 40\n")
    weights, solver = fit_settings("kinetics", "R,P", toml, 7)
    assert weights.lambda_I == 3.0 and not weights.use_temporal and weights.use_reprojection
    assert solver.max_iterations == 7  # the cap is applied last, over the file's 40
    assert fit_settings("kinetics", None, toml)[1].max_iterations == 40
    with pytest.raises(BundleBodyError, match="--preset"):
        fit_settings("nope")
