"""The structured Levenberg-Marquardt solver against autograd and the L-BFGS reference, on the real Anny model.

Unknowns are ordered as ``ArrowSystem.dense()`` orders them: frame by frame ``[pose (3B), camera (3)]``
(camera in reference px), then the clip's shape.
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from bundlebody.body.rig import rig_keypoints
from bundlebody.config import PRESETS, EnergyWeights, SolverConfig
from bundlebody.energy.gmm import fit_gaussian_mixture
from bundlebody.errors import BundleBodyError
from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence
from bundlebody.solve import lm
from bundlebody.solve.problem import TERM_NAMES, BodyParams, Problem, energy, make_problem

f64 = torch.float64


@pytest.fixture(scope="module")
def prior(anny32):
    B = len(anny32.optimised_bones)
    train = smooth_pose_sequence(2000, B, torch.Generator().manual_seed(5))[:, 1:].reshape(2000, -1)
    return fit_gaussian_mixture(train, 8, iterations=50)


def _clip(body, T: int, seed: int = 0, **kw):
    B = len(body.optimised_bones)
    return make_clip(body, smooth_pose_sequence(T, B, torch.Generator().manual_seed(seed)), seed=seed, **kw)


def _problem(body, clip, weights: EnergyWeights, prior=None) -> Problem:
    return make_problem(body, clip.keypoints_2d, clip.confidences, clip.init, weights, clip.image_size, prior=prior)


def _flat(params: BodyParams) -> torch.Tensor:
    T = params.frames
    return torch.cat([torch.cat([params.pose.reshape(T, -1), params.camera], 1).reshape(-1), params.shape])


def _unflat(z: torch.Tensor, T: int, B: int, S: int) -> BodyParams:
    frames = z[: T * (3 * B + 3)].reshape(T, 3 * B + 3)
    return BodyParams(z[T * (3 * B + 3) :], frames[:, : 3 * B].reshape(T, B, 3), frames[:, 3 * B :])


def _rig(problem: Problem, shape: torch.Tensor):
    return problem.body.keypoint_rig(shape, "coco17", shape_derivatives=False).to(f64)


def _autograd_energy_and_gradient(problem: Problem, params: BodyParams) -> tuple[torch.Tensor, torch.Tensor]:
    shape = params.shape.detach().clone().requires_grad_(True)
    pose = params.pose.detach().clone().requires_grad_(True)
    camera = params.camera.detach().clone().requires_grad_(True)
    rig = problem.body.keypoint_rig(shape, "coco17", differentiable=True).to(f64)
    total = energy(problem, BodyParams(shape, pose, camera), rig).total
    total.backward()
    T = params.frames
    grad = torch.cat([torch.cat([pose.grad.reshape(T, -1), camera.grad], 1).reshape(-1), shape.grad])
    return total.detach(), grad


def _perturb(params: BodyParams, seed: int, pose: float = 0.1, camera_px: float = 6.0, shape: float = 0.3) -> BodyParams:
    g = torch.Generator().manual_seed(seed)
    return BodyParams(
        params.shape + shape * torch.randn(params.shape.shape, generator=g, dtype=f64),
        params.pose + pose * torch.randn(params.pose.shape, generator=g, dtype=f64),
        params.camera
        + torch.randn(params.camera.shape, generator=g, dtype=f64)
        * torch.tensor([0.03 * params.camera[0, 0].item(), camera_px, camera_px], dtype=f64),
    )


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).norm() / b.norm()).item()


# ------------------------------------------------------------------------------------------- gradient


@pytest.mark.parametrize("curvature", ["irls", "exact"])
def test_gradient_matches_autograd_with_linear_huber_regions(anny32, prior, curvature: str) -> None:
    T = 5
    clip = _clip(anny32, T)
    w = replace(PRESETS["h36m"], huber_2d=1.0, huber_3d=0.005)
    problem = _problem(anny32, clip, w, prior)
    params = _perturb(problem.init, seed=3)

    system, current, timing = lm.linearise(problem, params, curvature)
    _, g = system.dense()
    total, g_auto = _autograd_energy_and_gradient(problem, params)

    # the point really is in the Huber's linear region for many residuals
    rho = problem.robust_functions()
    r2d = (current.keypoints_2d - problem.keypoints_2d)[problem.confidences > 0]
    assert (r2d.abs() > w.huber_2d).double().mean() > 0.5
    r3d = current.keypoints_3d - problem.keypoints_3d_init
    assert (r3d.abs() > w.huber_3d).double().mean() > 0.3
    dX = current.keypoints_3d[1:] - current.keypoints_3d[:-1]
    assert (dX.abs() > w.huber_3d).double().mean() > 0.3
    assert rho["2d"].delta == 1.0
    for name in TERM_NAMES:
        per_frame = current.terms[name][1:] if name.startswith("E_T") else current.terms[name]
        assert (per_frame > 0).all(), name

    assert float(current.total) == pytest.approx(float(total), rel=1e-13)
    assert _relative(g, g_auto) < 1e-9
    assert (g - g_auto).abs().max().item() < 1e-9 * g_auto.abs().max().item()
    assert timing["jacobian_s"] > 0 and timing["assembly_s"] > 0  # both stages timed


def test_gradient_matches_autograd_kinetics_with_truncation(anny32, prior) -> None:
    """The robust variant: hinge reprojection, E_R / E_I truncation, capped camera translation, no scale penalty."""
    T = 6
    clip = _clip(anny32, T, seed=1, init_pose_noise=0.01, init_shape_noise=0.0)  # tau_I = 0.02 is tight too
    w = PRESETS["kinetics"]
    problem = _problem(anny32, clip, w, prior)
    # Near the truth, so that most frames are inliers (tau_R = 50 px of unweighted hinge error is tight).
    params = _perturb(clip.truth, seed=4, pose=0.01, camera_px=1.0, shape=0.05)
    camera = params.camera.clone()
    camera[2, 1:] += 1000.0  # frame 2 far off: E_R truncated, camera translation changes 1-2 and 2-3 capped
    pose = params.pose.clone()
    pose[4, 1:] += 0.5  # frame 4 far from its initialisation: E_I truncated
    params = replace(params, camera=camera, pose=pose)

    system, current, _ = lm.linearise(problem, params)
    _, g = system.dense()
    _, g_auto = _autograd_energy_and_gradient(problem, params)

    truncated_R = current.reprojection_untruncated > w.tau_R  # paper §4: unweighted error vs tau_R
    assert truncated_R[2] and truncated_R.sum() < T
    truncated_I = current.initialisation_untruncated > w.tau_I
    assert truncated_I[4] and truncated_I.sum() < T
    # some 2D residuals in the hinge's dead zone, some beyond it
    r2d = (current.keypoints_2d - problem.keypoints_2d)[[0, 1, 3, 4, 5]].abs()
    assert (r2d < w.hinge_px).any() and (r2d > w.hinge_px).any()

    # the camera-translation cap is active on the pairs around frame 2
    cap = w.camera_translation_cap * problem.image_size[0] * problem.pixel_scale / problem.camera_unit
    dcam = (params.camera[1:] - params.camera[:-1]) / problem.camera_unit
    assert (dcam[[1, 2], 1:].abs() > cap).all()
    assert _relative(g, g_auto) < 1e-9


def test_initialisation_weights_scale_each_keypoints_pull(anny32, prior) -> None:
    """E_I's rows weighted per keypoint (``init_weights``): the gradient still matches autograd, a zero weight
    removes exactly that keypoint's pull, and bad weights are refused naming the field."""
    T = 5
    clip = _clip(anny32, T, seed=2)
    w = replace(PRESETS["h36m"], huber_3d=0.005)  # many E_I rows in the Huber's linear region
    trust = torch.rand(T, 17, generator=torch.Generator().manual_seed(7), dtype=f64)
    trust[1, 3] = 0.0
    problem = make_problem(anny32, clip.keypoints_2d, clip.confidences, clip.init, w, clip.image_size, prior=prior, init_weights=trust)
    params = _perturb(problem.init, seed=5)
    system, current, _ = lm.linearise(problem, params, "exact")
    _, g = system.dense()
    total, g_auto = _autograd_energy_and_gradient(problem, params)
    assert float(current.total) == pytest.approx(float(total), rel=1e-13)
    assert _relative(g, g_auto) < 1e-9

    plain = _problem(anny32, clip, w, prior)
    rig = _rig(problem, params.shape)
    X = rig_keypoints(rig, params.pose)
    rho = plain.robust_functions()["3d"]
    per_point = rho.value(X - plain.keypoints_3d_init).sum(-1)  # (T, K) each keypoint's unweighted pull
    shape_part = energy(plain, params, rig).terms["E_I"] - w.lambda_I * per_point.sum(1)
    expected = w.lambda_I * (trust * per_point).sum(1) + shape_part
    assert torch.allclose(energy(problem, params, rig).terms["E_I"], expected, rtol=1e-12, atol=0)
    assert not torch.allclose(expected, energy(plain, params, rig).terms["E_I"])

    for bad, message in ((trust[:, :5], "init_weights must be"), (trust * 2, "in \\[0, 1\\]"), (trust * float("nan"), "finite")):
        with pytest.raises(BundleBodyError, match=message) as error:
            make_problem(anny32, clip.keypoints_2d, clip.confidences, clip.init, w, clip.image_size, init_weights=bad)
        assert error.value.where == "init_weights"


# ----------------------------------------------------------------------------------------------- Gram


def _weighted_residuals(problem: Problem, z: torch.Tensor, T: int, B: int, S: int) -> torch.Tensor:
    """All residuals times sqrt(weight), so that E = 1/2 |r|^2 when every Huber is in its quadratic region."""
    w = problem.weights
    p = _unflat(z, T, B, S)
    rig = problem.body.keypoint_rig(p.shape, "coco17", differentiable=True).to(f64)
    X = rig_keypoints(rig, p.pose)
    x = p.camera[:, None, :1] * X[..., :2] + p.camera[:, None, 1:]
    parts = [
        (math.sqrt(w.lambda_R) * problem.confidences.sqrt()[..., None] * (x - problem.keypoints_2d)).reshape(-1),
        (math.sqrt(w.lambda_I) * (X - problem.keypoints_3d_init)).reshape(-1),
        # the shape part is counted once per frame
        (math.sqrt(w.lambda_I * w.lambda_beta) * (p.shape - problem.init.shape)).repeat(T),
        (math.sqrt(w.lambda_1) * (X[1:] - X[:-1])).reshape(-1),
        (math.sqrt(w.lambda_2) * (x[1:] - x[:-1])).reshape(-1),
        (math.sqrt(w.lambda_3) * (p.camera[1:] - p.camera[:-1]) / problem.camera_unit).reshape(-1),
    ]
    return torch.cat(parts)


def test_gram_matches_dense_jacobian(anny32) -> None:
    """All Hubers quadratic (thresholds 1e9), no GMM: the assembled H is exactly J^T J of the weighted residuals,
    with either curvature choice (both are 1 in the quadratic region)."""
    T = 4
    clip = _clip(anny32, T, seed=2)
    huge = 1e9
    w = replace(PRESETS["h36m"], huber_2d=huge, huber_3d=huge, huber_camera=huge, huber_shape=huge)
    problem = _problem(anny32, clip, w, prior=None)
    params = _perturb(problem.init, seed=5)
    B, S = params.pose.shape[1], params.shape.shape[0]
    z = _flat(params)

    r = _weighted_residuals(problem, z, T, B, S)
    # roma's procrustes backward has no vmap rule, so the rows are taken one by one
    J = torch.autograd.functional.jacobian(lambda v: _weighted_residuals(problem, v, T, B, S), z)
    assert J.shape == (r.shape[0], z.shape[0])
    JtJ = J.T @ J
    n = 3 * B + 3
    assert JtJ[:n, 2 * n : T * n].abs().max().item() == 0.0  # nothing beyond neighbouring frames
    for curvature in ("irls", "exact"):
        system, current, _ = lm.linearise(problem, params, curvature)
        H, g = system.dense()
        assert float(0.5 * (r @ r)) == pytest.approx(float(current.total), rel=1e-12)  # the residuals are the energy's
        assert _relative(H, JtJ) < 1e-9, curvature
        assert _relative(g, J.T @ r) < 1e-9, curvature
        torch.testing.assert_close(H, H.T, rtol=0, atol=1e-12 * H.abs().max().item())


def test_prior_adds_its_curvature_to_the_pose_blocks(anny32, prior) -> None:
    T = 4
    clip = _clip(anny32, T, seed=2)
    problem = _problem(anny32, clip, PRESETS["h36m"], prior)
    params = _perturb(problem.init, seed=6)
    with_prior, _, _ = lm.linearise(problem, params)
    without, _, _ = lm.linearise(replace(problem, prior=None), params)
    B = params.pose.shape[1]
    _, grad, curv = prior.nll_gradient_curvature(params.pose[:, 1:].reshape(T, -1))
    lam = problem.weights.lambda_J
    dD = with_prior.diagonal - without.diagonal
    rounding = 1e-14 * with_prior.diagonal.abs().max().item()  # dD is a difference of two sums of that size
    torch.testing.assert_close(dD[:, 3 : 3 * B, 3 : 3 * B], lam * curv, rtol=1e-12, atol=rounding)
    dD[:, 3 : 3 * B, 3 : 3 * B] = 0
    assert dD.abs().max().item() == 0.0
    d_grad = with_prior.gradient_frames - without.gradient_frames
    torch.testing.assert_close(d_grad[:, 3 : 3 * B], lam * grad, rtol=1e-10, atol=1e-15)
    assert d_grad[:, :3].abs().max().item() == 0 and d_grad[:, 3 * B :].abs().max().item() == 0
    torch.testing.assert_close(with_prior.lower, without.lower, rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------- solves


def test_lm_decreases_monotonically_and_reports(anny32, prior) -> None:
    T = 6
    clip = _clip(anny32, T)
    problem = _problem(anny32, clip, PRESETS["h36m"], prior)
    start = _perturb(problem.init, seed=7, pose=0.15)
    params, report = lm.solve_lm(problem, start, SolverConfig(max_iterations=40))

    assert report.solver == "lm" and report.stop_reason
    assert report.iterations and len(report.iterations) <= 40
    assert report.accepted + report.rejected == len(report.iterations) and report.accepted >= 1
    e0 = float(energy(problem, start, _rig(problem, start.shape)).total)
    assert report.initial_energy == pytest.approx(e0, rel=1e-12)
    accepted = [r.energy for r in report.iterations if r.accepted]
    previous = report.initial_energy
    for r in report.iterations:
        assert math.isfinite(r.energy) and r.damping > 0 and r.curvature in ("irls", "exact")
        for key in ("jacobian_s", "assembly_s", "solve_s", "evaluate_s"):
            assert getattr(r, key) >= 0 and math.isfinite(getattr(r, key))
        if r.accepted:
            assert r.energy < previous
            previous = r.energy
        else:
            assert r.energy == previous  # a rejected step leaves the energy where it was
    assert report.final_energy == accepted[-1] < report.initial_energy
    assert report.final_energy == pytest.approx(float(energy(problem, params, _rig(problem, params.shape)).total), rel=1e-12)
    assert [r.iteration for r in report.iterations] == list(range(1, len(report.iterations) + 1))
    breakdown = report.timing_breakdown()
    assert set(breakdown) == {"jacobian_s", "assembly_s", "solve_s", "evaluate_s"}
    assert all(v >= 0 for v in breakdown.values()) and report.seconds >= sum(breakdown.values()) - 1e-6
    assert report.evaluations >= len(report.iterations)
    # the result is a stationary point
    system, _, _ = lm.linearise(problem, params)
    _, g = system.dense()
    _, g0 = lm.linearise(problem, start)[0].dense()
    assert g.abs().max().item() < 1e-3 * g0.abs().max().item()
    # and it fits better than the noisy initialisation
    X = rig_keypoints(_rig(problem, params.shape), params.pose)
    X0 = rig_keypoints(_rig(problem, start.shape), start.pose)
    truth = clip.keypoints_3d
    centre = lambda a: a - a.mean(1, keepdim=True)  # noqa: E731
    assert (centre(X) - centre(truth)).norm(dim=-1).mean() < (centre(X0) - centre(truth)).norm(dim=-1).mean()


def test_linearise_reuses_the_energy_it_is_given(anny32, prior) -> None:
    """LM hands its accepted trial's energy to the next linearisation: the system must be the one that
    linearise builds from scratch (the trial's rig has no shape derivatives; the rows are the same)."""
    clip = _clip(anny32, 5, seed=3)
    problem = _problem(anny32, clip, PRESETS["h36m"], prior)
    params = _perturb(problem.init, seed=11)
    fresh, e_fresh, _ = lm.linearise(problem, params)
    rig = anny32.keypoint_rig(params.shape, "coco17", shape_derivatives=False).to(torch.float64)
    given = energy(problem, params, rig)
    reused, e_reused, _ = lm.linearise(problem, params, current=given)
    assert e_reused is given and float(e_reused.total) == pytest.approx(float(e_fresh.total), rel=1e-13)
    H_fresh, g_fresh = fresh.dense()
    H_reused, g_reused = reused.dense()
    assert _relative(H_reused, H_fresh) < 1e-12 and _relative(g_reused, g_fresh) < 1e-12


def test_an_evaluated_trials_rig_is_reused_by_its_linearisation(anny32, prior, monkeypatch) -> None:
    """LM's trials are evaluated with the rig's shape derivatives, so the linearisation at an accepted trial builds
    no rig of its own; its system is the one built from scratch. A rig without the derivatives is rebuilt."""
    clip = _clip(anny32, 5, seed=4)
    problem = _problem(anny32, clip, PRESETS["h36m"], prior)
    params = _perturb(problem.init, seed=12)
    trial = lm.VideoLeastSquares(problem).evaluate(params)
    assert trial.rig is not None and trial.rig.d_heads is not None
    built = []
    real = type(anny32).keypoint_rig
    monkeypatch.setattr(type(anny32), "keypoint_rig", lambda self, *a, **k: built.append(k) or real(self, *a, **k))
    reused, e_reused, _ = lm.linearise(problem, params, current=trial)
    assert built == [] and e_reused is trial
    fresh, _, _ = lm.linearise(problem, params)
    assert len(built) == 1
    (H_reused, g_reused), (H_fresh, g_fresh) = reused.dense(), fresh.dense()
    assert _relative(H_reused, H_fresh) < 1e-12 and _relative(g_reused, g_fresh) < 1e-12
    plain = energy(problem, params, real(anny32, params.shape, "coco17", shape_derivatives=False).to(torch.float64))
    lm.linearise(problem, params, current=plain)
    assert built[1:] == [{"shape_derivatives": True}]  # the plain rig has no derivatives: linearise built its own


def test_lm_iteration_cap_is_reported(anny32) -> None:
    clip = _clip(anny32, 4)
    problem = _problem(anny32, clip, PRESETS["h36m"])
    _, report = lm.solve_lm(problem, config=SolverConfig(max_iterations=2))
    assert len(report.iterations) == 2 and "cap" in report.stop_reason


def test_lm_and_lbfgs_reach_the_same_minimum(anny32, prior) -> None:
    from bundlebody.solve.lbfgs import solve_lbfgs

    T = 4
    clip = _clip(anny32, T)
    problem = _problem(anny32, clip, PRESETS["h36m"], prior)
    p_lm, r_lm = lm.solve_lm(problem, config=SolverConfig(max_iterations=100, relative_tolerance=1e-10))
    p_bf, r_bf = solve_lbfgs(problem, config=SolverConfig(max_iterations=3000, relative_tolerance=1e-10))
    assert r_bf.solver == "lbfgs"
    e_lm = float(energy(problem, p_lm, _rig(problem, p_lm.shape)).total)
    e_bf = float(energy(problem, p_bf, _rig(problem, p_bf.shape)).total)
    assert e_lm == pytest.approx(r_lm.final_energy, rel=1e-12)
    assert e_bf == pytest.approx(r_bf.final_energy, rel=1e-12)
    assert abs(e_lm - e_bf) <= 1e-6 * abs(e_bf)
    assert e_lm <= e_bf * (1 + 1e-9)
    X_lm = rig_keypoints(_rig(problem, p_lm.shape), p_lm.pose)
    X_bf = rig_keypoints(_rig(problem, p_bf.shape), p_bf.pose)
    assert (X_lm - X_bf).norm(dim=-1).max().item() < 1e-3  # 1 mm
    x_lm = p_lm.camera[:, None, :1] * X_lm[..., :2] + p_lm.camera[:, None, 1:]
    x_bf = p_bf.camera[:, None, :1] * X_bf[..., :2] + p_bf.camera[:, None, 1:]
    assert (x_lm - x_bf).norm(dim=-1).max().item() < 0.5  # reference px
    # LM gets there in far fewer linearisations than L-BFGS takes gradient evaluations
    assert r_lm.evaluations < r_bf.evaluations


@pytest.mark.parametrize("floor", [0.0, 1.0])
def test_the_curvature_floor_changes_the_path_not_the_minimum(anny32, prior, floor: float) -> None:
    """``SolverConfig.exact_curvature_floor`` (the default 0.3 against exact curvature and IRLS throughout) on a
    clip with many rows in Huber's linear region: the same minimum to 1e-6 of the energy."""
    clip = _clip(anny32, 4)
    problem = _problem(anny32, clip, replace(PRESETS["h36m"], huber_2d=1.0, huber_3d=0.005), prior)
    start = _perturb(problem.init, seed=3)
    tight = SolverConfig(max_iterations=200, relative_tolerance=1e-12)
    assert tight.exact_curvature_floor == 0.3
    _, default = lm.solve_lm(problem, start, tight)
    _, other = lm.solve_lm(problem, start, replace(tight, exact_curvature_floor=floor))
    assert {r.curvature for r in default.iterations} == {"irls", "exact"}  # the switch happened
    assert [r.energy for r in default.iterations] != [r.energy for r in other.iterations]  # another path
    assert default.final_energy == pytest.approx(other.final_energy, rel=1e-6)


# ------------------------------------------------------------------------------------------ robustness


def _assert_finite(params: BodyParams, report) -> None:
    for tensor in (params.shape, params.pose, params.camera):
        assert torch.isfinite(tensor).all()
    assert math.isfinite(report.final_energy) and math.isfinite(report.initial_energy)
    assert report.final_energy <= report.initial_energy


def test_frames_without_detections_stay_finite(anny32, prior) -> None:
    T = 6
    clip = _clip(anny32, T)
    conf = clip.confidences.clone()
    conf[[1, 2, 5]] = 0.0
    kp = clip.keypoints_2d.clone()
    kp[2] = 0.0
    problem = make_problem(anny32, kp, conf, clip.init, PRESETS["h36m"], clip.image_size, prior=prior)
    e = energy(problem, problem.init, _rig(problem, problem.init.shape))
    assert (e.terms["E_R"][[1, 2, 5]] == 0).all()
    params, report = lm.solve_lm(problem, config=SolverConfig(max_iterations=30))
    _assert_finite(params, report)
    # all-zero detections everywhere: only the priors and the temporal terms are left
    problem0 = make_problem(anny32, kp, torch.zeros_like(conf), clip.init, PRESETS["kinetics"], clip.image_size, prior=prior)
    params, report = lm.solve_lm(problem0, config=SolverConfig(max_iterations=10))
    _assert_finite(params, report)


def test_one_frame_clip(anny32, prior) -> None:
    clip = _clip(anny32, 1)
    for preset in ("h36m", "kinetics"):
        problem = _problem(anny32, clip, PRESETS[preset], prior)
        system, _, _ = lm.linearise(problem, problem.init)
        assert system.lower.shape[0] == 0
        params, report = lm.solve_lm(problem, config=SolverConfig(max_iterations=30))
        _assert_finite(params, report)
        assert params.pose.shape == clip.init.pose.shape


def test_nan_keypoints_become_missing(anny32, prior) -> None:
    T = 5
    clip = _clip(anny32, T)
    kp = clip.keypoints_2d.clone()
    kp[0, 3] = float("nan")
    kp[2, :, 1] = float("nan")  # a whole frame
    kp[4, 7, 0] = float("inf")
    conf = clip.confidences.clone()
    conf[1, 2] = float("nan")
    problem = make_problem(anny32, kp, conf, clip.init, PRESETS["h36m"], clip.image_size, prior=prior)
    assert problem.confidences[0, 3] == 0 and (problem.confidences[2] == 0).all()
    assert problem.confidences[4, 7] == 0 and problem.confidences[1, 2] == 0
    assert torch.isfinite(problem.keypoints_2d).all() and torch.isfinite(problem.confidences).all()
    params, report = lm.solve_lm(problem, config=SolverConfig(max_iterations=30))
    _assert_finite(params, report)
    assert all(math.isfinite(r.energy) for r in report.iterations)


def test_canonical_chart_never_raises_the_energy_and_keeps_the_keypoints(anny32, prior) -> None:
    """Rotation vectors several turns out: the chart step wraps them where the prior agrees, leaves every
    keypoint where it was, and never raises the energy (E_J is the only term that can tell)."""
    import math

    T = 6
    clip = _clip(anny32, T, seed=4)
    problem = _problem(anny32, clip, PRESETS["h36m"], prior)
    params = _perturb(problem.init, seed=8).to(f64)
    pose = params.pose.clone()
    turns = torch.zeros(T, pose.shape[1], 1, dtype=f64)
    turns[:, [0, 10, 11, 14]] = torch.tensor([2.0, 1.0, 3.0, 1.0], dtype=f64)[None, :, None]
    pose = pose + 2 * math.pi * turns * torch.nn.functional.normalize(pose, dim=-1)  # same rotations
    far = BodyParams(params.shape, pose, params.camera)
    chart = lm.canonical_chart(problem, pose)
    near = BodyParams(params.shape, chart, params.camera)
    rig = _rig(problem, params.shape)
    e_far, e_near = energy(problem, far, rig), energy(problem, near, rig)
    torch.testing.assert_close(e_near.keypoints_3d, e_far.keypoints_3d, rtol=0, atol=1e-9)
    assert float(e_near.total) <= float(e_far.total) + 1e-12
    assert (chart[:, 0].norm(dim=-1) <= math.pi + 1e-12).all()  # the root is not in the prior: always wrapped
    nll = lambda p: prior.negative_log_likelihood(p[:, 1:].reshape(T, -1))  # noqa: E731
    assert (nll(chart) <= nll(pose)).all()  # frame by frame, the prior never scores worse
    assert torch.equal(lm.canonical_chart(problem, params.pose), params.pose)  # within a turn: untouched


# ------------------------------------------------------------------------------------------ perspective


def _perspective_problem(body, clip, weights, prior, focal_px):
    return make_problem(body, clip.keypoints_2d, clip.confidences, clip.init, weights, clip.image_size, prior=prior,
                        focal_px=focal_px)  # fmt: skip


@pytest.mark.parametrize("preset", ["h36m", "kinetics"])
def test_perspective_gradient_matches_autograd(anny32, prior, preset: str) -> None:
    """Focal 400 px on a 450 px image, the body ~2 m away: depth changes the image scale by up to ~15%."""
    T = 5
    clip = _clip(anny32, T, seed=2, focal_px=400.0)
    w = replace(PRESETS["h36m"], huber_2d=1.0, huber_3d=0.005) if preset == "h36m" else PRESETS["kinetics"]
    problem = _perspective_problem(anny32, clip, w, prior, 400.0)
    params = _perturb(problem.init, seed=3) if preset == "h36m" else _perturb(clip.truth, seed=4, pose=0.01, camera_px=1.0, shape=0.05)
    system, current, _ = lm.linearise(problem, params)
    _, g = system.dense()
    total, g_auto = _autograd_energy_and_gradient(problem, params)
    assert float(current.total) == pytest.approx(float(total), rel=1e-13)
    assert (g - g_auto).abs().max().item() < 1e-9 * g_auto.abs().max().item()
    # the projection really is perspective here: it differs from the weak one by pixels
    weak = energy(_problem(anny32, clip, w, prior), params, _rig(problem, params.shape))
    assert (current.keypoints_2d - weak.keypoints_2d).abs().max() > 2.0


def test_perspective_system_tends_to_the_weak_perspective_one(anny32, prior) -> None:
    """As f -> inf the image rows' assembly (image_terms) must give the weak-perspective system (keypoint_terms)."""
    T = 4
    clip = _clip(anny32, T, seed=6)
    w = PRESETS["h36m"]
    params = _perturb(clip.init, seed=1)
    H_weak, g_weak = lm.linearise(_problem(anny32, clip, w, prior), params)[0].dense()
    H_far, g_far = lm.linearise(_perspective_problem(anny32, clip, w, prior, 1e9), params)[0].dense()
    assert (H_far - H_weak).abs().max() < 1e-6 * H_weak.abs().max()
    assert (g_far - g_weak).abs().max() < 1e-6 * g_weak.abs().max()


def test_perspective_fit_recovers_a_close_body_that_weak_perspective_distorts(anny32, prior) -> None:
    """Detections made by a 400 px camera ~2 m away: fitting with that focal recovers the 3D keypoints
    better than the paper's weak perspective, which must bend the body to explain the foreshortening."""
    T = 8
    clip = _clip(anny32, T, seed=7, focal_px=400.0, noise_px=0.5, drop_fraction=0.0, init_pose_noise=0.05, init_shape_noise=0.1)
    w = replace(PRESETS["h36m"], lambda_I=0.1)
    errors = {}
    for name, focal in (("weak", None), ("perspective", 400.0)):
        problem = _perspective_problem(anny32, clip, w, prior, focal)
        params, _ = lm.solve_lm(problem, config=SolverConfig(max_iterations=60))
        X = rig_keypoints(_rig(problem, params.shape), params.pose)
        errors[name] = float((X - clip.keypoints_3d).norm(dim=-1).mean())
        errors[name + " px"] = float((energy(problem, params, _rig(problem, params.shape)).keypoints_2d
                                      - problem.keypoints_2d).norm(dim=-1).mean())  # fmt: skip
    # measured: 3D 20 vs 86 mm, 2D 1.2 vs 1.8 px
    assert errors["perspective px"] < 0.75 * errors["weak px"], errors
    assert errors["perspective"] < 0.4 * errors["weak"], errors
