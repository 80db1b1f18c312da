"""The project's one Levenberg-Marquardt loop (bundlebody.solve.levenberg_marquardt) on small problems whose
answers are known: a chain of Rosenbrock valleys tied to a shared unknown, and a linear least squares."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from bundlebody.config import SolverConfig
from bundlebody.solve.blocks import ArrowSystem
from bundlebody.solve.levenberg_marquardt import levenberg_marquardt

T, N = 6, 2  # frames, unknowns per frame; one shared unknown


def _blocks(H: torch.Tensor, g: torch.Tensor) -> ArrowSystem:
    """A dense ``(T N + 1)`` system cut into the arrow's blocks."""
    D = torch.stack([H[t * N : (t + 1) * N, t * N : (t + 1) * N] for t in range(T)])
    L = torch.stack([H[(t + 1) * N : (t + 2) * N, t * N : (t + 1) * N] for t in range(T - 1)])
    C = torch.stack([H[t * N : (t + 1) * N, T * N :] for t in range(T)])
    return ArrowSystem(D, L, C, H[T * N :, T * N :], g[: T * N].reshape(T, N), g[T * N :])


@dataclass(frozen=True)
class _Energy:
    total: float


class _SumOfSquares:
    """``E(x) = sum r(x)^2`` over ``x = (z (T, N), b (1,))``, its Gauss-Newton system from autograd's Jacobian
    (``H = 2 J^T J``, ``g = 2 J^T r``); records every curvature it is asked for."""

    def __init__(self, residuals) -> None:
        self.residuals = residuals
        self.curvatures: list[str] = []
        self.linearisations = 0

    def _flat(self, x) -> torch.Tensor:
        return torch.cat([x[0].reshape(-1), x[1]])

    def _r(self, flat: torch.Tensor) -> torch.Tensor:
        return self.residuals(flat[: T * N].reshape(T, N), flat[T * N :])

    def evaluate(self, x) -> _Energy:
        return _Energy(float((self._r(self._flat(x)) ** 2).sum()))

    def linearise(self, x, curvature, current):
        self.curvatures.append(curvature)
        self.linearisations += 1
        flat = self._flat(x)
        J = torch.autograd.functional.jacobian(self._r, flat)
        r = self._r(flat)
        return _blocks(2 * J.T @ J, 2 * J.T @ r), current or self.evaluate(x), {"jacobian_s": 0.0, "assembly_s": 0.0}

    def retract(self, x, dz, db):
        return x[0] + dz, x[1] + db


def _rosenbrock_chain(z: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Zero only at ``z_t = (1, 1)`` for every t and ``b = 1``: each frame a Rosenbrock valley, neighbours
    pulled together, the shared unknown tied to every frame's second coordinate."""
    valley = torch.cat([10 * (z[:, 1] - z[:, 0] ** 2), 1 - z[:, 0]])
    pairs = 0.5 * (z[1:, 0] - z[:-1, 0])
    shared = z[:, 1] - b
    return torch.cat([valley, pairs, shared])


def _start() -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    z = torch.tensor([-1.2, 1.0], dtype=torch.float64) + 0.3 * torch.randn(T, N, generator=g, dtype=torch.float64)
    return z, torch.tensor([0.2], dtype=torch.float64)


def test_reaches_the_known_minimum_through_curved_valleys() -> None:
    problem = _SumOfSquares(_rosenbrock_chain)
    (z, b), report = levenberg_marquardt(problem, _start(), SolverConfig(max_iterations=500, relative_tolerance=1e-14), robust=False)
    torch.testing.assert_close(z, torch.ones(T, N, dtype=torch.float64), rtol=0, atol=1e-6)
    torch.testing.assert_close(b, torch.ones(1, dtype=torch.float64), rtol=0, atol=1e-6)
    assert report.final_energy < 1e-12 < report.initial_energy
    energies = [r.energy for r in report.iterations]
    assert all(later <= earlier for earlier, later in zip(energies, energies[1:]))  # never rises
    assert report.accepted + report.rejected == len(report.iterations)
    # Exactly one linearisation per accepted step (and the first): a rejected step reuses the system.
    assert problem.linearisations == report.accepted + 1
    assert set(problem.curvatures) == {"exact"}  # robust=False: one curvature throughout


def test_a_quadratic_is_solved_by_its_first_step() -> None:
    """Linear residuals: the model is exact, so with negligible damping the first step lands on the
    least-squares solution (checks that the loop reads the system as E's own Hessian and gradient)."""
    g = torch.Generator().manual_seed(1)
    A = torch.randn(T, 3, N, generator=g, dtype=torch.float64)  # each frame's rows see its own unknowns,
    a = torch.randn(T, 3, generator=g, dtype=torch.float64)  # the shared one,
    P = torch.randn(2, N, generator=g, dtype=torch.float64)  # and a pair term its neighbour's
    y = torch.randn(T, 3, generator=g, dtype=torch.float64)

    def residuals(z, b):
        return torch.cat([(torch.einsum("tij,tj->ti", A, z) + a * b - y).reshape(-1), ((z[1:] - z[:-1]) @ P.T).reshape(-1)])

    problem = _SumOfSquares(residuals)
    config = SolverConfig(max_iterations=1, initial_damping=1e-12, min_diagonal=1e-12, isotropic_damping=0.0)
    zeros = (torch.zeros(T, N, dtype=torch.float64), torch.zeros(1, dtype=torch.float64))
    (z, b), report = levenberg_marquardt(problem, zeros, config)
    J = torch.autograd.functional.jacobian(lambda f: residuals(f[: T * N].reshape(T, N), f[T * N :]), torch.zeros(T * N + 1, dtype=torch.float64))
    expected = torch.linalg.lstsq(J, -residuals(*zeros)).solution  # the dense least-squares answer
    torch.testing.assert_close(torch.cat([z.reshape(-1), b]), expected, rtol=1e-8, atol=1e-8)
    assert report.iterations[0].accepted
    assert problem.curvatures == ["irls"]  # robust=True (the default) starts from IRLS curvature


def test_stops_are_reported() -> None:
    capped = levenberg_marquardt(_SumOfSquares(_rosenbrock_chain), _start(), SolverConfig(max_iterations=3), robust=False)[1]
    assert capped.stop_reason == "iteration cap 3" and len(capped.iterations) == 3
    ones = (torch.ones(T, N, dtype=torch.float64), torch.ones(1, dtype=torch.float64))
    at_minimum = levenberg_marquardt(_SumOfSquares(_rosenbrock_chain), ones, SolverConfig(), robust=False)[1]
    assert at_minimum.stop_reason.startswith("gradient max-norm") and not at_minimum.iterations
    converged = levenberg_marquardt(_SumOfSquares(_rosenbrock_chain), _start(), SolverConfig(max_iterations=500), robust=False)[1]
    assert "on two accepted steps" in converged.stop_reason


def test_a_step_whose_energy_is_not_finite_is_rejected() -> None:
    """A trial point whose energy is NaN is never taken: the step is rejected, the damping rises, the loop goes on."""

    class FirstTrialNan(_SumOfSquares):
        calls = 0

        def evaluate(self, x):
            self.calls += 1
            return _Energy(float("nan")) if self.calls == 2 else super().evaluate(x)  # call 1: the start's energy

    problem = FirstTrialNan(_rosenbrock_chain)
    (z, b), report = levenberg_marquardt(problem, _start(), SolverConfig(max_iterations=500, relative_tolerance=1e-14), robust=False)
    first, second = report.iterations[:2]
    assert not first.accepted and first.energy == report.initial_energy
    assert second.damping > first.damping
    torch.testing.assert_close(z, torch.ones(T, N, dtype=torch.float64), rtol=0, atol=1e-6)


def test_progress_sees_every_record() -> None:
    seen = []
    _, report = levenberg_marquardt(_SumOfSquares(_rosenbrock_chain), _start(), SolverConfig(max_iterations=20), seen.append, robust=False)
    assert seen == report.iterations
