"""energy/robust.py: Huber and the paper's hinge, their derivatives against autograd, continuity."""

from __future__ import annotations

import pytest
import torch

from bundlebody.energy.robust import SQUARED, Robust

f64 = torch.float64


def t(x) -> torch.Tensor:
    return torch.tensor(x, dtype=f64)


def test_huber_values_both_regions() -> None:
    rho = Robust(2.0)
    r = t([0.0, 0.5, -1.5, 2.0, 3.0, -5.0])
    torch.testing.assert_close(rho.value(r), t([0.0, 0.125, 1.125, 2.0, 4.0, 8.0]))  # 2 (|r| - 1) beyond 2
    torch.testing.assert_close(rho.derivative(r), t([0.0, 0.5, -1.5, 2.0, 2.0, -2.0]))
    torch.testing.assert_close(rho.irls_weight(r), t([1.0, 1.0, 1.0, 1.0, 2 / 3, 0.4]))
    torch.testing.assert_close(rho.exact_curvature(r), t([1.0, 1.0, 1.0, 1.0, 0.0, 0.0]))


def test_hinge_dead_zone_then_huber() -> None:
    rho = Robust(2.0, dead=5.0)
    r = t([0.0, 3.0, -5.0, 6.0, -8.0, 10.0])
    # a = max(|r| - 5, 0) = 0, 0, 0, 1, 3, 5
    torch.testing.assert_close(rho.value(r), t([0.0, 0.0, 0.0, 0.5, 4.0, 8.0]))
    torch.testing.assert_close(rho.derivative(r), t([0.0, 0.0, 0.0, 1.0, -2.0, 2.0]))
    torch.testing.assert_close(rho.irls_weight(r), t([0.0, 0.0, 0.0, 1 / 6, 2 / 8, 2 / 10]))
    torch.testing.assert_close(rho.exact_curvature(r), t([0.0, 0.0, 0.0, 1.0, 0.0, 0.0]))


def test_squared_is_half_the_square_everywhere_and_autograd_stays_finite() -> None:
    """SQUARED (Huber with no threshold) is plain least squares: r^2 / 2, rho' = r, both curvatures 1; its
    autograd gradient is finite (a linear branch at delta = inf would give 0 * inf = NaN through torch.where)."""
    r = t([0.0, 0.5, -3.0, 1e6, -1e-300])
    torch.testing.assert_close(SQUARED.value(r), 0.5 * r * r, rtol=0, atol=0)
    torch.testing.assert_close(SQUARED.derivative(r), r, rtol=0, atol=0)
    torch.testing.assert_close(SQUARED.irls_weight(r), torch.ones_like(r), rtol=0, atol=0)
    torch.testing.assert_close(SQUARED.exact_curvature(r), torch.ones_like(r), rtol=0, atol=0)
    x = r.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(SQUARED.value(x).sum(), x)
    torch.testing.assert_close(grad, r, rtol=0, atol=0)


@pytest.mark.parametrize("delta, dead", [(2.0, 0.0), (0.05, 0.0), (2.0, 5.0)])
def test_robust_derivative_matches_autograd(delta: float, dead: float) -> None:
    rho = Robust(delta, dead)
    g = torch.Generator().manual_seed(0)
    r = (torch.rand(400, generator=g, dtype=f64) - 0.5) * 4 * (delta + dead)
    kinks = torch.tensor([dead, dead + delta], dtype=f64)
    r = r[((r.abs()[:, None] - kinks).abs() > 1e-6).all(1) & (r.abs() > 1e-6)]  # away from the kinks
    r.requires_grad_(True)
    (grad,) = torch.autograd.grad(rho.value(r).sum(), r)
    torch.testing.assert_close(rho.derivative(r.detach()), grad, rtol=1e-14, atol=1e-14)
    # rho'(r) = w(r) r, and both curvature choices are non-negative and at most 1
    w = rho.irls_weight(r.detach())
    torch.testing.assert_close(w * r.detach(), rho.derivative(r.detach()), rtol=1e-14, atol=1e-14)
    c = rho.exact_curvature(r.detach())
    assert ((w >= 0) & (w <= 1)).all() and ((c == 0) | (c == 1)).all()
    # exact curvature = autograd second derivative (piecewise)
    (second,) = torch.autograd.grad(torch.autograd.grad(rho.value(r).sum(), r, create_graph=True)[0].sum(), r)
    torch.testing.assert_close(c, second, rtol=0, atol=0)


def test_robust_is_continuous_at_the_threshold() -> None:
    rho = Robust(0.1, dead=0.0)
    eps = 1e-9
    below, above = rho.value(t([0.1 - eps])), rho.value(t([0.1 + eps]))
    torch.testing.assert_close(below, above, rtol=0, atol=1e-9)
