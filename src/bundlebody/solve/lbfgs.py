"""The paper-faithful reference solver: L-BFGS with a strong-Wolfe line search over all unknowns jointly.

The paper minimised eq. 1 this way (in TensorFlow). Here the same ``problem.energy`` is differentiated by
torch autograd through a rig that keeps its graph to the shape, and SciPy's L-BFGS-B (no bounds: plain
L-BFGS; its Moré-Thuente line search enforces the strong Wolfe conditions) takes the steps. Used by tests
(LM and L-BFGS must reach the same minimum) and by the speed benchmark (the ratio).
"""

from __future__ import annotations

import time

import numpy as np
import scipy.optimize
import torch

from bundlebody.config import SolverConfig
from bundlebody.solve.allocator import keep_freed_memory
from bundlebody.solve.levenberg_marquardt import IterationRecord, SolveReport
from bundlebody.solve.problem import BodyParams, Problem, energy


def solve_lbfgs(
    problem: Problem, start: BodyParams | None = None, config: SolverConfig = SolverConfig(), history: int = 10
) -> tuple[BodyParams, SolveReport]:
    """Minimise the problem's energy with L-BFGS from ``start`` (default: its initialisation).

    Stops when an iteration changes the energy by less than ``config.relative_tolerance`` (relative), the
    projected gradient max-norm falls below ``config.gradient_tolerance``, or after ``config.max_iterations``.
    The camera is optimised in normalised units (the same variables up to a constant factor), as the
    paper's HMR camera was, so that all unknowns are of order one.
    """
    torch.set_num_threads(config.threads)
    keep_freed_memory()
    t_start = time.perf_counter()
    p0 = (start or problem.init).to(torch.float64)
    T, B = p0.pose.shape[:2]
    S = p0.shape.shape[0]
    unit = problem.camera_unit

    def unpack(v: torch.Tensor) -> BodyParams:
        return BodyParams(v[:S], v[S : S + 3 * B * T].reshape(T, B, 3), v[S + 3 * B * T :].reshape(T, 3) * unit)

    x0 = torch.cat([p0.shape, p0.pose.reshape(-1), (p0.camera / unit).reshape(-1)]).numpy()
    report = SolveReport(solver="lbfgs")
    evaluations = 0

    def value_and_gradient(x: np.ndarray) -> tuple[float, np.ndarray]:
        nonlocal evaluations
        evaluations += 1
        v = torch.from_numpy(x).requires_grad_(True)
        params = unpack(v)
        rig = problem.body.keypoint_rig(params.shape, "coco17", differentiable=True)
        e = energy(problem, params, rig).total
        (g,) = torch.autograd.grad(e, v)
        return float(e.detach()), g.numpy().copy()


    def record(intermediate_result: scipy.optimize.OptimizeResult) -> None:
        report.iterations.append(
            IterationRecord(len(report.iterations) + 1, float(intermediate_result.fun), True, 0.0, "lbfgs", 0, 0, 0, 0)
        )

    report.initial_energy = value_and_gradient(x0)[0]
    result = scipy.optimize.minimize(
        value_and_gradient,
        x0,
        jac=True,
        method="L-BFGS-B",
        callback=record,
        options={
            "maxiter": config.max_iterations,
            "maxfun": 50 * config.max_iterations,
            "maxcor": history,
            "ftol": config.relative_tolerance,
            "gtol": config.gradient_tolerance,
        },
    )
    report.stop_reason = str(result.message)
    report.final_energy = float(result.fun)
    report.evaluations = evaluations
    report.seconds = time.perf_counter() - t_start
    params = unpack(torch.from_numpy(result.x))
    return BodyParams(params.shape.clone(), params.pose.clone(), params.camera.clone()), report
