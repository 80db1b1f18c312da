"""The pose prior's health check (bundlebody.prior.health) and the shipped priors against it (issue 18)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from bundlebody.energy.gmm import GaussianMixture, fit_gaussian_mixture
from bundlebody.prior.files import PRIOR_FILES, default_prior_path, load_pose_prior
from bundlebody.prior.health import (
    ComponentFigures,
    check_figures,
    component_figures,
    held_out_figures_from_provenance,
    prior_health,
    single_gaussian,
    training_frames_from_provenance,
)

# The shipped pose_prior_cmu.npz of retarget version rt1 (commit 3a6b586), per component: weight,
# largest bone rotation of the mean (rad), largest covariance eigenvalue (rad^2); fitted on 11369 frames.
RT1_CMU = (
    ComponentFigures(0.6113, 0.7486, 0.7021),
    ComponentFigures(0.0001759, 20.89, 489.3),
    ComponentFigures(0.0002639, 15.8, 374.0),
    ComponentFigures(0.0001759, 17.22, 331.7),
    ComponentFigures(0.3226, 0.7536, 1.538),
    ComponentFigures(0.06413, 1.527, 28.64),
    ComponentFigures(0.001231, 6.249, 295.0),
    ComponentFigures(8.796e-05, 12.56, 0.1225),
)
RT1_CMU_FRAMES = 11369
# The same for pose_prior_cmu_hdm05.npz (13579 frames).
RT1_CMU_HDM05 = (
    ComponentFigures(0.0604, 0.9827, 46.82),
    ComponentFigures(0.0004419, 12.16, 315.1),
    ComponentFigures(0.001694, 12.25, 258.4),
    ComponentFigures(0.8479, 0.657, 0.7275),
    ComponentFigures(0.08791, 0.878, 3.987),
    ComponentFigures(7.364e-05, 29.87, 0.1225),
    ComponentFigures(0.0002209, 11.18, 540.1),
    ComponentFigures(0.001399, 5.001, 239.7),
)
RT1_CMU_HDM05_FRAMES = 13579

SHARED_TOOL = Path(__file__).resolve().parents[2].parent / "shared" / "tools" / "prior_health.py"


def _mixture(figures: tuple[ComponentFigures, ...], dim: int = 45) -> GaussianMixture:
    """A mixture with exactly these figures: the mean's largest bone rotation on bone 10, the largest
    covariance eigenvalue on dimension 0, every other variance 0.01 rad^2."""
    G = len(figures)
    w = torch.tensor([f.weight for f in figures], dtype=torch.float64)
    means = torch.zeros(G, dim, dtype=torch.float64)
    prec_chol = torch.zeros(G, dim, dim, dtype=torch.float64)
    for g, f in enumerate(figures):
        means[g, 30] = f.max_mean_rotation
        var = torch.full((dim,), 0.01, dtype=torch.float64)
        var[0] = max(f.max_variance, 0.01)
        prec_chol[g] = torch.diag(var.rsqrt())
    return GaussianMixture((w / w.sum()).log(), means, prec_chol)


@pytest.mark.parametrize("figures, frames", [(RT1_CMU, RT1_CMU_FRAMES), (RT1_CMU_HDM05, RT1_CMU_HDM05_FRAMES)])
def test_the_rt1_priors_fail_every_structural_check(figures, frames):
    health = check_figures(figures, frames)
    assert not health.healthy
    text = " | ".join(health.problems)
    assert "weight" in text and "training frames" in text and "bone rotation" in text and "eigenvalue" in text
    # Built as a mixture, the same figures come back, and the verdict is the same.
    rebuilt = component_figures(_mixture(figures))
    for a, b in zip(rebuilt, figures):
        assert a.weight == pytest.approx(b.weight / sum(f.weight for f in figures), rel=1e-9)
        assert a.max_mean_rotation == pytest.approx(b.max_mean_rotation, rel=1e-9)
        assert a.max_variance == pytest.approx(max(b.max_variance, 0.01), rel=1e-9)
    assert not prior_health(_mixture(figures), frames).healthy


def test_each_check_alone():
    good = ComponentFigures(0.5, 1.0, 1.0)
    assert check_figures((good, good), 1000).healthy
    assert not check_figures((good, ComponentFigures(0.01, 1.0, 1.0)), 100_000).healthy  # weight under 2%
    assert not check_figures((good, ComponentFigures(0.04, 1.0, 1.0)), 1000).healthy  # 40 frames < 50
    assert check_figures((good, ComponentFigures(0.04, 1.0, 1.0)), 2000).healthy
    assert not check_figures((good, ComponentFigures(0.5, math.pi + 1e-6, 1.0)), 1000).healthy
    assert not check_figures((good, ComponentFigures(0.5, 1.0, math.pi**2 + 1e-6)), 1000).healthy
    assert not check_figures((good,), 1000, held_out_nll=float("nan")).healthy
    assert not check_figures((good,), 1000, held_out_nll=-10.0, single_gaussian_nll=-12.0).healthy
    assert check_figures((good,), 1000, held_out_nll=-12.0, single_gaussian_nll=-10.0).healthy


def test_held_out_check_against_one_gaussian():
    """Two clusters: an 2-component mixture beats one Gaussian on held-out draws; a mixture whose
    components sit elsewhere does not."""
    g = torch.Generator().manual_seed(0)

    def draw(n):
        centre = torch.where(torch.rand(n, 1, generator=g) < 0.5, -1.0, 1.0).double()
        return centre * torch.ones(n, 6, dtype=torch.float64) + 0.1 * torch.randn(n, 6, generator=g, dtype=torch.float64)

    train, held = draw(2000), draw(500)
    mix = fit_gaussian_mixture(train, components=2, seed=0, regularisation=1e-4)
    one = single_gaussian(train, 1e-4)
    health = prior_health(mix, len(train), held, one)
    assert health.healthy, health.problems
    assert health.held_out_nll < health.single_gaussian_nll - 1.0
    wrong = GaussianMixture(mix.log_weights, mix.means + 3.0, mix.precision_cholesky)
    assert not prior_health(wrong, len(train), held, one).healthy


def test_provenance_figures_are_read_back():
    text = "...\nTraining frames used: 12345.\nHealth: ... held-out NLL -21.37 (one Gaussian 3.50); healthy\n"
    assert training_frames_from_provenance(text) == 12345
    assert held_out_figures_from_provenance(text) == (-21.37, 3.5)
    assert training_frames_from_provenance("nothing") is None and held_out_figures_from_provenance("") is None


@pytest.mark.parametrize("name", sorted(PRIOR_FILES))
def test_shipped_priors_are_healthy(name):
    """Fails on the rt1 priors (see RT1_CMU): every component supported, within one turn, bounded, and
    on the held-out split better than one Gaussian (the figures training.prior measured and wrote down)."""
    mix = load_pose_prior(name)
    health = prior_health(mix)
    assert health.training_frames is not None and health.training_frames > 5000
    assert health.healthy, health.summary()
    held = held_out_figures_from_provenance(mix.provenance)
    assert held is not None, "the provenance must record the held-out check"
    nll, one = held
    assert math.isfinite(nll) and nll <= one, held


@pytest.mark.parametrize("name", sorted(PRIOR_FILES))
def test_shared_health_tool_passes_the_shipped_priors(name):
    if not SHARED_TOOL.is_file():
        pytest.skip("shared/tools/prior_health.py not found")
    run = subprocess.run([sys.executable, str(SHARED_TOOL), str(default_prior_path(name))], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
