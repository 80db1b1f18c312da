"""The shape prior over Anny's sliders: plausible bodies score better than implausible ones; gradients."""

from __future__ import annotations

import torch

from bundlebody.prior.shape import AnnyShapePrior


def test_samples_score_better_than_implausible_bodies(anny64):
    prior = AnnyShapePrior(anny64)
    samples = prior.sample(200, seed=0)
    assert samples.shape == (200, 6) and torch.isfinite(samples).all()
    plausible = prior.negative_log_likelihood(samples)
    i = {n: k for k, n in enumerate(anny64.shape_names)}
    weird = samples.clone()
    weird[:, i["age"]] = -4.0  # a baby...
    weird[:, i["height"]] = 4.0  # ...at the tallest height slider
    implausible = prior.negative_log_likelihood(weird)
    assert plausible.median() + 5 < implausible.median()


def test_gradient_is_finite_and_matches_finite_differences(anny64):
    prior = AnnyShapePrior(anny64)
    shape = torch.tensor([0.3, 0.5, -0.2, 0.1, 0.4, -0.3], dtype=torch.float64, requires_grad=True)
    prior.negative_log_likelihood(shape).backward()
    assert torch.isfinite(shape.grad).all()
    eps = 1e-6
    for k in range(6):
        e = torch.zeros(6, dtype=torch.float64)
        e[k] = eps
        fd = (prior.negative_log_likelihood(shape.detach() + e) - prior.negative_log_likelihood(shape.detach() - e)) / (2 * eps)
        assert abs(fd - shape.grad[k]) < 1e-5 * max(1.0, abs(float(fd)))
