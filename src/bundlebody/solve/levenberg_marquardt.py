"""Levenberg-Marquardt on any problem whose normal equations are an arrow (``solve.blocks.ArrowSystem``).

One loop for every least-squares fit in the project: the whole-video energy (``solve.lm.solve_lm``) and the
retargeting of mocap onto a body model (``motion.retarget``). Per iteration: the damped system solved in
O(T) (``solve_arrow``), the step retracted onto the problem's variables, the true energy evaluated, the step
accepted only when the energy decreases, and the damping updated from the gain ratio (Nielsen's rule).
The problem says what its variables, energy and Gauss-Newton system are (:class:`LeastSquares`); the loop
never looks inside them.

The system must be that of the energy as written: ``E(x + d) ~ E(x) + g^T d + 1/2 d^T H d`` (so for
``E = sum w r^2``, ``H = 2 J^T W J`` and ``g = 2 J^T W r``); the gain ratio compares the energy's true
decrease with that model's.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import torch

from bundlebody.config import SolverConfig
from bundlebody.solve.allocator import keep_freed_memory
from bundlebody.solve.blocks import ArrowSystem, damped, damping_diagonal, solve_arrow


class Evaluation(Protocol):
    """An energy evaluated at a point: ``total`` is its value (a float or a 0-d tensor)."""

    @property
    def total(self) -> Any: ...


class LeastSquares(Protocol):
    """What :func:`levenberg_marquardt` needs of a problem; ``x`` is whatever holds its variables."""

    def evaluate(self, x: Any) -> Evaluation:
        """The energy at ``x``."""
        ...

    def linearise(self, x: Any, curvature: str, current: Evaluation | None) -> tuple[ArrowSystem, Evaluation, dict[str, float]]:
        """The system at ``x`` (``curvature``: ``"irls"`` or ``"exact"``, for problems with robust terms), the
        energy there (``current`` when given: the accepted trial's, not evaluated again) and timings
        (``jacobian_s``, ``assembly_s``)."""
        ...

    def retract(self, x: Any, dz: torch.Tensor, db: torch.Tensor) -> Any:
        """``x`` moved by the step: ``dz (T, n)`` per frame, ``db (S,)`` on the shared block."""
        ...


@dataclass
class IterationRecord:
    """One LM iteration: energy after it, whether its step was taken, damping, and timings (s)."""

    iteration: int
    energy: float
    accepted: bool
    damping: float
    curvature: str
    jacobian_s: float
    assembly_s: float
    solve_s: float
    evaluate_s: float


@dataclass
class SolveReport:
    """What a solve did: the per-iteration log, the stopping reason, and totals."""

    solver: str
    iterations: list[IterationRecord] = field(default_factory=list)
    initial_energy: float = float("nan")
    final_energy: float = float("nan")
    stop_reason: str = ""
    seconds: float = 0.0
    evaluations: int = 0

    @property
    def accepted(self) -> int:
        return sum(r.accepted for r in self.iterations)

    @property
    def rejected(self) -> int:
        return sum(not r.accepted for r in self.iterations)

    def timing_breakdown(self) -> dict[str, float]:
        keys = ("jacobian_s", "assembly_s", "solve_s", "evaluate_s")
        return {k: sum(getattr(r, k) for r in self.iterations) for k in keys}


def levenberg_marquardt(
    problem: LeastSquares,
    start: Any,
    config: SolverConfig = SolverConfig(),
    progress: Callable[[IterationRecord], None] | None = None,
    robust: bool = True,
) -> tuple[Any, SolveReport]:
    """Minimise ``problem``'s energy from ``start``; returns the final point and what the solve did.

    Stops on: the gradient's max-norm below ``config.gradient_tolerance``; two accepted steps in a row each
    lowering the energy by less than ``config.relative_tolerance`` of ``max(|E|, E_start - E)``; the damping
    past 1e16; or ``config.max_iterations`` iterations (a rejected step counts as one). ``robust``: the
    problem has robust terms, so its curvature starts from IRLS weights and switches to exact once a step
    gains less than ``config.exact_switch`` (False: ``"exact"`` throughout; a plain sum of squares has one
    curvature). ``progress`` is called with each iteration's record.
    """
    keep_freed_memory()
    t_start = time.perf_counter()
    x = start
    report = SolveReport(solver="lm")
    damping = config.initial_damping
    nu = 2.0
    curvature = "irls" if robust else "exact"
    small_steps = 0
    system, current, timing = problem.linearise(x, curvature, None)
    scales = damping_diagonal(system, config.min_diagonal, config.isotropic_damping)  # once per linearisation
    e_current = float(current.total)
    report.initial_energy = e_current
    report.evaluations = 1
    for iteration in range(1, config.max_iterations + 1):
        grad_norm = float(system.gradient_frames.abs().max()) if system.gradient_frames.numel() else 0.0
        if system.gradient_shape.numel():
            grad_norm = max(grad_norm, float(system.gradient_shape.abs().max()))
        if grad_norm < config.gradient_tolerance:
            report.stop_reason = f"gradient max-norm {grad_norm:.2e} < {config.gradient_tolerance:g}"
            break
        t0 = time.perf_counter()
        try:
            dz, db = solve_arrow(damped(system, damping, config.min_diagonal, config.isotropic_damping, scales))
        except torch.linalg.LinAlgError:
            damping *= nu
            nu *= 2
            report.iterations.append(IterationRecord(iteration, e_current, False, damping, curvature, 0, 0, time.perf_counter() - t0, 0))
            continue
        t1 = time.perf_counter()
        trial = problem.retract(x, dz, db)
        trial_energy = problem.evaluate(trial)
        e_trial = float(trial_energy.total)
        report.evaluations += 1
        t2 = time.perf_counter()
        # Predicted decrease of the damped quadratic model: 1/2 delta^T (mu diag delta - g).
        step = torch.cat([dz.reshape(-1), db])
        H_diag = torch.cat([scales[0].reshape(-1), scales[1]])
        g = torch.cat([system.gradient_frames.reshape(-1), system.gradient_shape])
        predicted = 0.5 * float(step @ (damping * H_diag * step - g))
        gain = (e_current - e_trial) / predicted if predicted > 0 else -1.0
        accepted = e_trial < e_current and math.isfinite(e_trial)
        record = IterationRecord(iteration, e_trial if accepted else e_current, accepted, damping, curvature,
                                 timing["jacobian_s"], timing["assembly_s"], t1 - t0, t2 - t1)  # fmt: skip
        report.iterations.append(record)
        timing = {"jacobian_s": 0.0, "assembly_s": 0.0}  # a rejected step reuses this linearisation
        if progress is not None:
            progress(record)
        if accepted:
            decrease = e_current - e_trial
            relative = decrease / max(abs(e_current), 1e-300)
            # The stopping scale is the energy or the decrease made so far, whichever is larger: an energy
            # near zero (E_J is a negative log-likelihood; the robust preset's hinge and truncations leave
            # little else) is no scale, and a rule relative to it alone never fired there.
            stalled = decrease / max(abs(e_current), report.initial_energy - e_current, 1e-300)
            x, e_current = trial, e_trial
            damping *= max(1 / 3, 1 - (2 * gain - 1) ** 3) if gain > 0 else 1.0
            nu = 2.0
            if curvature == "irls" and relative < config.exact_switch:
                curvature = "exact"
            # Stop after two accepted steps in a row each gain less than the tolerance: a single small step
            # often just follows a rejection (high damping) and says little about convergence.
            small_steps = small_steps + 1 if stalled < config.relative_tolerance else 0
            if small_steps >= 2:
                report.stop_reason = (
                    f"energy change {stalled:.2e} of max(|E|, decrease so far) < {config.relative_tolerance:g} on two accepted steps"
                )
                break
            if iteration < config.max_iterations:  # (at the cap nothing would use it)
                system, _, timing = problem.linearise(x, curvature, trial_energy)
                scales = damping_diagonal(system, config.min_diagonal, config.isotropic_damping)
        else:
            damping *= nu
            nu *= 2
            if damping > 1e16:
                report.stop_reason = "damping grew past 1e16 (no decrease possible at this precision)"
                break
    else:
        report.stop_reason = f"iteration cap {config.max_iterations}"
    report.final_energy = e_current
    report.seconds = time.perf_counter() - t_start
    return x, report


__all__ = ["Evaluation", "IterationRecord", "LeastSquares", "SolveReport", "levenberg_marquardt"]
