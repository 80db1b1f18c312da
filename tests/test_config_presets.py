"""config.py: the paper's presets, term letters, settings files."""

from __future__ import annotations

from dataclasses import replace

import pytest

from bundlebody.config import PRESETS, EnergyWeights, SolverConfig, load_settings, preset
from bundlebody.errors import BundleBodyError



def test_with_terms_rejects_bad_letters() -> None:
    for bad in ("RX", "Q", "", " , "):
        with pytest.raises(BundleBodyError, match="R, P, T"):
            EnergyWeights().with_terms(bad)


def test_presets_have_the_papers_numbers() -> None:
    """Paper appendix, table of bundle-adjustment hyperparameters; §4 for the robust changes."""
    h = PRESETS["h36m"]
    assert (h.lambda_R, h.lambda_I, h.lambda_beta, h.lambda_J) == (1e-3, 10.0, 0.2, 1e-4)
    assert (h.lambda_1, h.lambda_2, h.lambda_3) == (5.0, 1e-4, 2.0)
    assert h.tau_R is None and h.tau_I is None and not h.robust
    assert h.reprojection == "huber" and h.penalise_camera_scale and h.camera_translation_cap is None
    k = PRESETS["kinetics"]
    assert (k.lambda_R, k.lambda_I, k.lambda_beta, k.lambda_J) == (1e-3, 0.2, 0.05, 1e-4)
    assert (k.lambda_1, k.lambda_2, k.lambda_3) == (0.2, 1e-3, 20.0)
    assert (k.tau_R, k.tau_I) == (50.0, 2e-2) and k.robust
    assert k.reprojection == "hinge" and k.hinge_px == 5.0  # "0 if the error is less than 5 pixels"
    assert k.camera_translation_cap == 0.1  # 10 % of the image width
    assert k.penalise_camera_scale is False  # "we do not penalise camera scaling"
    assert h.use_reprojection and h.use_prior and h.use_temporal
    assert preset("kinetics") == k
    with pytest.raises(BundleBodyError, match="unknown preset"):
        preset("coco")


def test_load_settings_applies_overrides(tmp_path) -> None:
    path = tmp_path / "fit.toml"
    path.write_text('preset = "kinetics"\n[energy]\nlambda_R = 0.5\nhuber_2d = 7.0\n[solver]\nmax_iterations = 7\n')
    weights, solver = load_settings(path, PRESETS["h36m"], SolverConfig())
    assert weights == replace(PRESETS["kinetics"], lambda_R=0.5, huber_2d=7.0)
    assert solver == replace(SolverConfig(), max_iterations=7)
    # without a preset the given weights are the base
    path.write_text("[energy]\nlambda_3 = 3.0\n")
    weights, solver = load_settings(path, PRESETS["h36m"], SolverConfig(max_iterations=3))
    assert weights == replace(PRESETS["h36m"], lambda_3=3.0) and solver.max_iterations == 3


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("[energy]\nlamda_R = 0.5\n", "lamda_R"),
        ("[solver]\nmax_iters = 5\n", "max_iters"),
        ("[energyy]\nlambda_R = 0.5\n", "energyy"),
        ('preset = "coco"\n', "coco"),
        ("[energy\nlambda_R = ", "TOML"),
    ],
)
def test_load_settings_rejects_unknown_keys(tmp_path, text: str, fragment: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(BundleBodyError) as info:
        load_settings(path, PRESETS["h36m"], SolverConfig())
    message = str(info.value)
    assert fragment in message
    if fragment != "coco":
        assert str(path) in message


def test_load_settings_missing_file(tmp_path) -> None:
    path = tmp_path / "absent.toml"
    with pytest.raises(BundleBodyError) as info:
        load_settings(path, PRESETS["h36m"], SolverConfig())
    assert str(path) in str(info.value)
