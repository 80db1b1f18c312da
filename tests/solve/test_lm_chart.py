"""The LM chart step (bundlebody.solve.lm.canonical_chart) wraps every rotation vector into one turn (issue 18)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import torch

from bundlebody.body.rotations import rotvec_to_rotmat
from bundlebody.config import PRESETS
from bundlebody.energy.gmm import fit_gaussian_mixture
from bundlebody.solve import lm


def test_chart_wraps_even_where_a_prior_prefers_vectors_a_turn_out():
    """A prior fitted on vectors a whole turn out (as the rt1 priors' stray components were) scores the
    unwrapped frame better; the chart step must wrap anyway (rt1 behaviour: it kept them)."""
    g = torch.Generator().manual_seed(0)
    T, B = 40, 16
    small = 0.3 * torch.randn(T, B, 3, generator=g, dtype=torch.float64)
    far = small + 2 * math.pi * torch.nn.functional.normalize(small, dim=-1)  # the same rotations, a turn out
    prior = fit_gaussian_mixture(far[:, 1:].reshape(T, -1), components=2, iterations=20, regularisation=1e-3)
    nll = lambda p: prior.negative_log_likelihood(p[:, 1:].reshape(T, -1))  # noqa: E731
    assert (nll(far) < nll(small)).all()  # the prior prefers the unwrapped vectors
    problem = SimpleNamespace(prior=prior, weights=PRESETS["h36m"])
    chart = lm.canonical_chart(problem, far)
    assert (chart.norm(dim=-1) <= math.pi + 1e-12).all()
    torch.testing.assert_close(chart, small, rtol=0, atol=1e-12)
    torch.testing.assert_close(rotvec_to_rotmat(chart), rotvec_to_rotmat(far), rtol=0, atol=1e-12)
    assert torch.equal(lm.canonical_chart(problem, small), small)  # within a turn: untouched
