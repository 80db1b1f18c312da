"""Robust penalties, element-wise on residual arrays: Huber (paper §3), the 5-pixel hinge (paper §4) and the
plain square (:data:`SQUARED`, Huber with no threshold: ``r^2 / 2`` everywhere).

Each penalty gives its value, its derivative, and two curvature choices for Gauss-Newton:
``irls_weight = rho'(r) / r`` (always positive, good far from the solution) and ``exact_curvature =
rho''(r)`` (0 in the linear region, right near convergence).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Robust:
    """A robust penalty: Huber with threshold ``delta`` after a dead zone ``dead`` (0 for plain Huber).

    ``rho(r) = huber_delta(max(|r| - dead, 0))`` with ``huber_delta(a) = a^2 / 2`` for ``a <= delta`` and
    ``delta (a - delta / 2)`` beyond. ``dead > 0`` is the paper's hinge: zero below ``dead`` pixels, then
    quadratic for ``delta`` and linear (L1) after. ``delta = inf``: quadratic everywhere (:data:`SQUARED`).
    """

    delta: float
    dead: float = 0.0

    def value(self, r: torch.Tensor) -> torch.Tensor:
        a = (r.abs() - self.dead).clamp_min(0.0)
        if self.delta == math.inf:  # no linear branch: inf * (a - inf) would poison autograd through torch.where
            return 0.5 * a * a
        return torch.where(a <= self.delta, 0.5 * a * a, self.delta * (a - 0.5 * self.delta))

    def derivative(self, r: torch.Tensor) -> torch.Tensor:
        a = (r.abs() - self.dead).clamp_min(0.0)
        return torch.sign(r) * a.clamp_max(self.delta)

    def irls_weight(self, r: torch.Tensor) -> torch.Tensor:
        """``rho'(r) / r``; at r = 0 its limit (1 without a dead zone, 0 with one)."""
        mag = r.abs()
        d = self.derivative(r).abs()
        safe = torch.where(mag > 0, mag, torch.ones_like(mag))
        limit = 1.0 if self.dead == 0 else 0.0
        return torch.where(mag > 0, d / safe, torch.full_like(mag, limit))

    def exact_curvature(self, r: torch.Tensor) -> torch.Tensor:
        """``rho''(r)``: 1 inside the quadratic region, 0 in the dead zone and the linear region."""
        a = r.abs() - self.dead
        return ((a > 0) & (a <= self.delta)).to(r.dtype) if self.dead > 0 else (r.abs() <= self.delta).to(r.dtype)


SQUARED = Robust(math.inf)
"""Plain least squares, ``rho(r) = r^2 / 2`` (``rho' = r``, both curvatures 1): for terms that are not robust."""
