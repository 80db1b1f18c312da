"""The L-BFGS reference solver (``solve.lbfgs.solve_lbfgs``) on its own, on the real Anny model.

The agreement with Levenberg-Marquardt on a full problem is ``tests/solve/test_lm.py``'s. Here the problem
has a known minimum: noiseless detections of a synthetic clip, the initialisation term anchored at the
ground truth and the temporal terms off, so every term is zero at the truth and nowhere lower. L-BFGS
must get there from a noisy start (energy near 0, keypoints, camera and shape near the truth), stay put
when started there, honour its iteration cap, only ever lower the energy, and leave its start untouched.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from bundlebody.body.rig import rig_keypoints
from bundlebody.config import PRESETS, SolverConfig
from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence
from bundlebody.solve.lbfgs import solve_lbfgs
from bundlebody.solve.problem import BodyParams, energy, make_problem

f64 = torch.float64


@pytest.fixture(scope="module")
def known_minimum(anny32):
    """A 2-frame clip whose energy is exactly zero at its ground truth (and >= 0 everywhere)."""
    B = len(anny32.optimised_bones)
    clip = make_clip(anny32, smooth_pose_sequence(2, B, torch.Generator().manual_seed(0)), seed=0, noise_px=0.0, drop_fraction=0.0)
    weights = replace(PRESETS["h36m"], use_temporal=False)
    problem = make_problem(anny32, clip.keypoints_2d, clip.confidences, clip.truth, weights, clip.image_size)
    return clip, problem


def _energy(problem, params: BodyParams) -> float:
    rig = problem.body.keypoint_rig(params.shape, "coco17", shape_derivatives=False).to(f64)
    return float(energy(problem, params, rig).total)


def _keypoints(problem, params: BodyParams) -> torch.Tensor:
    return rig_keypoints(problem.body.keypoint_rig(params.shape, "coco17", shape_derivatives=False).to(f64), params.pose)


def test_the_energy_is_zero_at_the_truth_and_positive_at_the_noisy_start(known_minimum):
    clip, problem = known_minimum
    assert _energy(problem, clip.truth) == pytest.approx(0.0, abs=1e-20)
    assert _energy(problem, clip.init) > 1.0


def test_lbfgs_reaches_the_known_minimum_from_a_noisy_start(known_minimum):
    clip, problem = known_minimum
    params, report = solve_lbfgs(problem, start=clip.init, config=SolverConfig(max_iterations=150, relative_tolerance=1e-12))
    assert report.solver == "lbfgs"
    assert report.initial_energy == pytest.approx(_energy(problem, clip.init), rel=1e-9)
    assert report.final_energy == pytest.approx(_energy(problem, params), rel=1e-9)
    assert report.final_energy < 1e-3 and report.final_energy < 2e-4 * report.initial_energy
    # what the zero of the energy pins down: the 3D keypoints, the camera (px) and the shape
    assert (_keypoints(problem, params) - clip.keypoints_3d).norm(dim=-1).max().item() < 0.01  # 1 cm
    assert (_keypoints(problem, clip.init) - clip.keypoints_3d).norm(dim=-1).max().item() > 0.03  # the start was not
    assert (params.camera - clip.truth.camera).abs().max().item() < 0.5
    assert (params.shape - clip.truth.shape).abs().max().item() < 0.01
    assert (clip.init.shape - clip.truth.shape).abs().max().item() > 0.1


def test_lbfgs_started_at_the_minimum_stays_there(known_minimum):
    """Default start: the problem's initialisation, here the truth, where the gradient is zero."""
    clip, problem = known_minimum
    params, report = solve_lbfgs(problem)
    assert report.iterations == [] and "GRADIENT" in report.stop_reason.upper()
    assert report.final_energy == pytest.approx(0.0, abs=1e-20) and report.initial_energy == pytest.approx(0.0, abs=1e-20)
    torch.testing.assert_close(params.pose, clip.truth.pose, rtol=0, atol=1e-12)
    torch.testing.assert_close(params.camera, clip.truth.camera, rtol=0, atol=1e-9)
    torch.testing.assert_close(params.shape, clip.truth.shape, rtol=0, atol=1e-12)


def test_iteration_cap_and_a_monotone_energy_log(known_minimum):
    clip, problem = known_minimum
    params, report = solve_lbfgs(problem, start=clip.init, config=SolverConfig(max_iterations=4))
    assert [r.iteration for r in report.iterations] == [1, 2, 3, 4]
    assert "LIMIT" in report.stop_reason.upper()
    energies = [report.initial_energy] + [r.energy for r in report.iterations]
    assert all(b < a for a, b in zip(energies, energies[1:])), energies  # a strong-Wolfe step always lowers it
    assert report.final_energy == energies[-1]
    assert report.final_energy == pytest.approx(_energy(problem, params), rel=1e-9)
    assert report.evaluations >= len(report.iterations) + 1  # the start, then at least one per iteration
    assert all(r.accepted for r in report.iterations)


def test_a_looser_tolerance_stops_sooner(known_minimum):
    clip, problem = known_minimum
    _, loose = solve_lbfgs(problem, start=clip.init, config=SolverConfig(max_iterations=150, relative_tolerance=1e-2))
    _, tight = solve_lbfgs(problem, start=clip.init, config=SolverConfig(max_iterations=150, relative_tolerance=1e-12))
    assert "RELATIVE REDUCTION" in loose.stop_reason.upper()
    a, b = loose.iterations[-2].energy, loose.iterations[-1].energy  # SciPy's ftol test, on the last step
    assert (a - b) / max(abs(a), abs(b), 1.0) <= 1e-2
    assert len(loose.iterations) < len(tight.iterations)
    assert loose.final_energy > tight.final_energy


def test_the_start_is_not_modified_and_the_result_owns_its_tensors(known_minimum):
    clip, problem = known_minimum
    start = clip.init.detach()
    before = start.detach()
    params, _ = solve_lbfgs(problem, start=start, config=SolverConfig(max_iterations=3))
    for name in ("shape", "pose", "camera"):
        torch.testing.assert_close(getattr(start, name), getattr(before, name), rtol=0, atol=0)
        assert getattr(params, name).dtype == f64
    assert params.pose.shape == start.pose.shape and params.camera.shape == start.camera.shape
    assert params.shape.shape == start.shape.shape
    assert not torch.equal(params.pose, start.pose)  # it moved
    params.pose.zero_()  # the result is not a view of the problem's tensors
    torch.testing.assert_close(problem.init.pose, clip.truth.pose, rtol=0, atol=0)
