"""The energy: robust penalties, each term of eq. 2-8 against hand computations, the assembled total,
term switches, the paper's presets, and settings files."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from bundlebody.body.rig import rig_keypoints
from bundlebody.camera import weak_perspective_project
from bundlebody.config import PRESETS, EnergyWeights, SolverConfig, load_settings, preset
from bundlebody.energy.gmm import GaussianMixture
from bundlebody.energy.robust import Robust
from bundlebody.errors import BundleBodyError
from bundlebody.fitting import trajectory_length
from bundlebody.solve.problem import TERM_NAMES, BodyParams, energy, make_problem
from bundlebody.solve.residuals import Block, PriorTerm, Term, reprojection_block

f64 = torch.float64


def t(x) -> torch.Tensor:
    return torch.tensor(x, dtype=f64)


# --------------------------------------------------------------------------------------- robust penalties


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


# ------------------------------------------------------------------------------------------- the terms


def _reprojection_case():
    projected = t([[[0.0, 0.0], [10.0, 0.0]], [[1.0, 1.0], [0.0, 0.0]]])
    detected = t([[[1.0, 0.0], [0.0, 0.0]], [[1.0, 4.0], [0.0, -0.5]]])
    confidence = t([[0.5, 1.0], [1.0, 0.0]])
    return projected, detected, confidence


def test_reprojection_energy_huber_with_confidences() -> None:
    # delta 2: frame 0: 0.5 * rho(-1) + 1 * rho(10) = 0.5 * 0.5 + 2 * (10 - 1) = 18.25
    #          frame 1: 1 * (rho(0) + rho(-3)) + 0 * rho(0.5) = 2 * (3 - 1) = 4
    e = Term("E_R", (reprojection_block(*_reprojection_case(), rho=Robust(2.0)),), 0.1).per_frame(2)
    torch.testing.assert_close(e, t([1.825, 0.4]))


def test_reprojection_energy_hinge() -> None:
    # dead 5, delta 2: only the 10 px residual counts: a = 5 -> 2 (5 - 1) = 8
    e = Term("E_R", (reprojection_block(*_reprojection_case(), rho=Robust(2.0, dead=5.0)),), 0.1).per_frame(2)
    torch.testing.assert_close(e, t([0.8, 0.0]))


def test_truncation_caps_each_frames_unweighted_sum_then_weights_it() -> None:
    """The robust variant's tau: frame 0's unweighted 18.25 is cut to 10, frame 1's 4 stays; then times 0.1;
    the truncated frame is constant (no gradient)."""
    term = Term("E_R", (reprojection_block(*_reprojection_case(), rho=Robust(2.0)),), 0.1, truncation=10.0)
    torch.testing.assert_close(term.inner(2), t([18.25, 4.0]))
    torch.testing.assert_close(term.per_frame(2), t([1.0, 0.4]))
    torch.testing.assert_close(term.active(2), t([0.0, 1.0]))


@pytest.mark.parametrize("rho", [Robust(0.5), Robust(2.0, dead=1.0)])
def test_a_blocks_derivative_is_the_gradient_of_its_penalties_and_capped_rows_have_none(rho) -> None:
    g = torch.Generator().manual_seed(0)
    rows = 3 * torch.randn(4, 6, generator=g, dtype=f64)
    weight = torch.rand(4, 6, generator=g, dtype=f64)
    cap = t([0.3, 1.0, float("inf"), 0.3, 1.0, float("inf")])
    for block_cap in (None, cap):
        r = rows.clone().requires_grad_(True)
        (gradient,) = torch.autograd.grad(Block("image", r, weight, rho, block_cap).penalties().sum(), r)
        d, c = Block("image", rows, weight, rho, block_cap).derivatives("exact")
        torch.testing.assert_close(d, gradient, rtol=1e-12, atol=1e-15)
        assert (c >= 0).all() and (Block("image", rows, weight, rho, block_cap).derivatives("irls")[1] >= 0).all()
    with pytest.raises(ValueError, match="unknown residual space 'pixels'"):
        Block("pixels", rows, weight, rho)


def _pairs(points: torch.Tensor, space: str, weight: float, rho: Robust) -> torch.Tensor:
    T = points.shape[0]
    block = Block(space, (points[1:] - points[:-1]).reshape(T - 1, points[0].numel()), t(1.0), rho)
    return Term("E_T", (block,), weight).per_frame(T)


def test_temporal_keypoint_energy_3d() -> None:
    X = t([[[0.0, 0.0, 0.0]], [[0.01, 0.0, -0.2]], [[0.01, 0.1, -0.2]]])
    # delta 0.05: pair 1: 0.5e-4 + 0 + 0.05 (0.2 - 0.025) = 0.0088; pair 2: 0.05 (0.1 - 0.025) = 0.00375
    e = _pairs(X, "points_pair", 5.0, Robust(0.05))
    torch.testing.assert_close(e, t([0.0, 0.044, 0.01875]))


def test_temporal_keypoint_energy_2d() -> None:
    x = t([[[0.0, 0.0], [5.0, 5.0]], [[3.0, 0.0], [5.0, 6.0]]])
    # delta 2: kp 0: rho(3) = 2 (3 - 1) = 4; kp 1: rho(1) = 0.5
    e = _pairs(x, "image_pair", 1e-3, Robust(2.0))
    torch.testing.assert_close(e, t([0.0, 4.5e-3]))


def test_temporal_keypoint_energy_one_frame_is_zero() -> None:
    e = _pairs(t([[[1.0, 2.0, 3.0]]]), "points_pair", 5.0, Robust(0.05))
    torch.testing.assert_close(e, t([0.0]))


_CAMERAS = t([[1.0, 0.0, 0.0], [1.05, 0.3, -0.05], [1.05, 0.3, 0.5], [1.55, 0.3, 0.5]])
# delta 0.1, differences: pair 1 (0.05, 0.3, -0.05): 0.00125, 0.025, 0.00125
#                         pair 2 (0, 0, 0.55):        0,       0,     0.05
#                         pair 3 (0.5, 0, 0):         0.045,   0,     0


@pytest.mark.parametrize(
    "penalise_scale, cap, expected",
    [
        (True, None, [0.0, 0.0275, 0.05, 0.045]),
        (False, None, [0.0, 0.02625, 0.05, 0.0]),
        # cap 0.2: rho(0.2) = 0.015 caps the translation parts only (not the scale)
        (True, 0.2, [0.0, 0.00125 + 0.015 + 0.00125, 0.015, 0.045]),
        (False, 0.2, [0.0, 0.015 + 0.00125, 0.015, 0.0]),
    ],
)
def test_temporal_camera_energy(penalise_scale: bool, cap: float | None, expected: list[float]) -> None:
    rho = Robust(0.1)
    limit = None if cap is None else torch.stack([t(float("inf")), rho.value(t(cap)), rho.value(t(cap))])
    block = Block("camera_pair", _CAMERAS[1:] - _CAMERAS[:-1], t([1.0 if penalise_scale else 0.0, 1.0, 1.0]), rho, limit)
    e = Term("E_Tcam", (block,), 2.0).per_frame(4)
    torch.testing.assert_close(e, 2.0 * t(expected))
    # a capped row is constant: no gradient, no curvature
    d, c = block.derivatives("irls")
    if cap is not None:
        assert d[0, 1] == 0 and c[0, 1] == 0 and d[1, 2] == 0 and d[0, 2] != 0


def test_initialisation_energy_counts_shape_every_frame() -> None:
    X = t([[[0.01, 0.0, 0.0]], [[0.0, 0.1, 0.0]]])
    X_init = torch.zeros_like(X)
    shape, shape_init = t([0.5, 3.0]), t([0.0, 0.0])
    # 3D (delta 0.05): frame 0: 0.5e-4; frame 1: 0.05 (0.1 - 0.025) = 0.00375
    # shape (delta 1): 0.125 + (3 - 0.5) = 2.625, times lambda_beta 0.2 = 0.525, in every frame
    blocks = (Block("points", (X - X_init).reshape(2, -1), t(1.0), Robust(0.05)), Block("shape", (shape - shape_init)[None], t(0.2), Robust(1.0)))
    e = Term("E_I", blocks, 10.0).per_frame(2)
    torch.testing.assert_close(e, t([10 * (0.5e-4 + 0.525), 10 * (0.00375 + 0.525)]))


def test_joint_angle_energy_vs_scipy_mixture() -> None:
    w = np.array([0.3, 0.7])
    means = np.array([[0.1, -0.2, 0.3], [-0.4, 0.0, 0.2]])
    covs = np.array([np.diag([0.04, 0.09, 0.01]), [[0.1, 0.02, 0.0], [0.02, 0.05, 0.01], [0.0, 0.01, 0.2]]])
    L = np.linalg.cholesky(np.linalg.inv(covs))
    prior = GaussianMixture(torch.from_numpy(np.log(w)), torch.from_numpy(means), torch.from_numpy(L))
    theta = np.array([[0.0, 0.0, 0.0], [0.5, -0.5, 0.1], [3.0, 3.0, -3.0]])
    e = PriorTerm("E_J", torch.from_numpy(theta), prior, 1e-4).per_frame(3)
    logs = np.stack([np.log(w[k]) + multivariate_normal(means[k], covs[k]).logpdf(theta) for k in range(2)], -1)
    # and by hand from the densities' formula
    direct = []
    for x in theta:
        comps = []
        for k in range(2):
            d = x - means[k]
            mahalanobis = d @ np.linalg.solve(covs[k], d)
            comps.append(np.log(w[k]) - 0.5 * (3 * math.log(2 * math.pi) + np.log(np.linalg.det(covs[k])) + mahalanobis))
        direct.append(-logsumexp(comps))
    # E_J is the NLL measured from the floor set by the highest peak: -log sum_k w_k N(mu_k; mu_k, Sigma_k)
    floor = -logsumexp([np.log(w[k]) + multivariate_normal(means[k], covs[k]).logpdf(means[k]) for k in range(2)])
    np.testing.assert_allclose(prior.nll_floor, floor, rtol=1e-12)
    np.testing.assert_allclose(e.numpy(), 1e-4 * (-logsumexp(logs, axis=-1) - floor), rtol=1e-12)
    np.testing.assert_allclose(e.numpy(), 1e-4 * (np.array(direct) - floor), rtol=1e-12)


def test_joint_angle_energy_is_never_negative() -> None:
    """The floor bounds the NLL from below: random poses, the means, and a narrow well all give E_J >= 0
    (the raw NLL of the same mixture is negative at its modes, which made E_norm prefer standing still)."""
    torch.manual_seed(0)
    D = 6
    A = torch.randn(3, D, D, dtype=torch.float64)
    precision = A @ A.transpose(-1, -2) + torch.eye(D, dtype=torch.float64) * torch.tensor([1.0, 50.0, 1e4])[:, None, None]
    prior = GaussianMixture(torch.log(torch.tensor([0.5, 0.4999, 1e-4], dtype=torch.float64)), torch.randn(3, D, dtype=torch.float64),
                            torch.linalg.cholesky(precision))  # fmt: skip
    samples = torch.cat([prior.means, torch.randn(2000, D, dtype=torch.float64), prior.means + 1e-3 * torch.randn(3, D, dtype=torch.float64)])
    assert (prior.negative_log_likelihood(prior.means) < 0).any()
    e = PriorTerm("E_J", samples, prior, 1.0).per_frame(len(samples))
    assert (e >= 0).all() and e.min() < 5.0


def test_trajectory_length() -> None:
    X = torch.zeros(3, 2, 3, dtype=f64)
    X[1, 0] = t([0.3, 0.4, 0.0])  # 0.5
    X[1, 1] = t([0.0, 0.0, 1.0])  # 1
    X[2, 0] = X[1, 0]  # 0
    X[2, 1] = X[1, 1] + t([1.0, 2.0, 2.0])  # 3
    torch.testing.assert_close(trajectory_length(X), t(4.5))
    torch.testing.assert_close(trajectory_length(X[:1]), t(0.0))


# ---------------------------------------------------------------------------------- the whole energy


def _simple_prior(body) -> GaussianMixture:
    D = 3 * (len(body.optimised_bones) - 1)
    L = torch.eye(D, dtype=f64)[None] * 2.0  # N(0, 0.25 I)
    return GaussianMixture(torch.zeros(1, dtype=f64), torch.zeros(1, D, dtype=f64), L)


@pytest.fixture(scope="module")
def small_clip(anny32):
    from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence

    B = len(anny32.optimised_bones)
    return make_clip(anny32, smooth_pose_sequence(4, B, torch.Generator().manual_seed(0)), image_size=(900.0, 600.0))


def _problem(body, clip, weights, prior=None, **kw):
    return make_problem(body, clip.keypoints_2d, clip.confidences, clip.init, weights, clip.image_size, prior=prior, **kw)


def _rig(problem, shape):
    return problem.body.keypoint_rig(shape, "coco17", shape_derivatives=False).to(f64)


def _perturbed(params: BodyParams, seed: int = 1) -> BodyParams:
    g = torch.Generator().manual_seed(seed)
    return BodyParams(
        params.shape + 0.2 * torch.randn(params.shape.shape, generator=g, dtype=f64),
        params.pose + 0.05 * torch.randn(params.pose.shape, generator=g, dtype=f64),
        params.camera + torch.randn(params.camera.shape, generator=g, dtype=f64) * t([3.0, 5.0, 5.0]),
    )


def test_make_problem_units(anny32, small_clip) -> None:
    problem = _problem(anny32, small_clip, PRESETS["h36m"])
    assert problem.pixel_scale == pytest.approx(450.0 / 900.0)
    assert problem.image_size == (900.0, 600.0)
    assert problem.camera_unit == 225.0
    torch.testing.assert_close(problem.keypoints_2d, small_clip.keypoints_2d * 0.5)
    torch.testing.assert_close(problem.init.camera, small_clip.init.camera * 0.5)
    torch.testing.assert_close(problem.init.pose, small_clip.init.pose)
    X = rig_keypoints(_rig(problem, small_clip.init.shape), small_clip.init.pose)
    torch.testing.assert_close(problem.keypoints_3d_init, X)


def test_energy_terms_match_their_definitions(anny32, small_clip) -> None:
    """problem.energy = eq. 2-8 written out by hand on the problem's tensors, in reference px / normalised camera."""
    prior = _simple_prior(anny32)
    w = replace(PRESETS["h36m"], huber_2d=2.0, huber_3d=0.01)  # both Huber regions in play
    problem = _problem(anny32, small_clip, w, prior)
    params = _perturbed(problem.init)
    e = energy(problem, params, _rig(problem, params.shape))
    assert tuple(e.terms) == TERM_NAMES
    rho = problem.robust_functions()
    X = rig_keypoints(_rig(problem, params.shape), params.pose)
    x = weak_perspective_project(X, params.camera)
    T = problem.frames
    def pairs(v: torch.Tensor) -> torch.Tensor:  # frame t holds the pair (t-1, t); frame 0 none
        return torch.cat([torch.zeros_like(v[:1]), v[1:] - v[:-1]])

    shape_part = Robust(w.huber_shape).value(params.shape - problem.init.shape).sum()
    expected = {
        "E_R": w.lambda_R * (problem.confidences[..., None] * Robust(2.0).value(x - problem.keypoints_2d)).sum((-1, -2)),
        "E_I": w.lambda_I * (Robust(0.01).value(X - problem.keypoints_3d_init).sum((-1, -2)) + w.lambda_beta * shape_part),
        "E_J": w.lambda_J * (prior.negative_log_likelihood(params.pose[:, 1:].reshape(T, -1)) - prior.nll_floor),
        "E_T3d": w.lambda_1 * Robust(0.01).value(pairs(X)).sum((-1, -2)),
        "E_T2d": w.lambda_2 * Robust(2.0).value(pairs(x)).sum((-1, -2)),
        "E_Tcam": w.lambda_3 * Robust(w.huber_camera).value(pairs(params.camera) / 225.0).sum(-1),
    }
    for name in TERM_NAMES:
        assert e.terms[name].shape == (T,)
        torch.testing.assert_close(e.terms[name], expected[name], rtol=1e-12, atol=0, msg=name)
        assert (e.terms[name] > 0).any(), name
    assert rho["2d"].dead == 0.0
    torch.testing.assert_close(e.total, sum(v.sum() for v in expected.values()), rtol=1e-12, atol=0)
    torch.testing.assert_close(e.per_frame, sum(expected.values()), rtol=1e-12, atol=0)
    torch.testing.assert_close(e.keypoints_3d, X)
    torch.testing.assert_close(e.keypoints_2d, x)
    torch.testing.assert_close(w.lambda_R * e.reprojection_untruncated, e.terms["E_R"])  # untruncated is unweighted


@pytest.mark.parametrize(
    "letters, on",
    [
        ("R", {"E_R"}),
        ("RP", {"E_R", "E_I", "E_J"}),
        ("RPT", set(TERM_NAMES)),
        ("r,p+t", set(TERM_NAMES)),
        ("P", {"E_I", "E_J"}),
        ("T", {"E_T3d", "E_T2d", "E_Tcam"}),
    ],
)
def test_energy_respects_term_switches(anny32, small_clip, letters: str, on: set[str]) -> None:
    w = PRESETS["h36m"].with_terms(letters)
    assert (w.use_reprojection, w.use_prior, w.use_temporal) == tuple(c in letters.upper() for c in "RPT")
    problem = _problem(anny32, small_clip, w, _simple_prior(anny32))
    params = _perturbed(problem.init)
    e = energy(problem, params, _rig(problem, params.shape))
    full = energy(replace(problem, weights=PRESETS["h36m"]), params, _rig(problem, params.shape))
    for name in TERM_NAMES:
        if name in on:
            assert (e.terms[name] > 0).any(), name
            torch.testing.assert_close(e.terms[name], full.terms[name], rtol=0, atol=0)
        else:
            assert (e.terms[name] == 0).all(), name
    torch.testing.assert_close(e.total, sum(full.terms[n].sum() for n in on), rtol=1e-13, atol=0)


def test_no_prior_means_no_joint_angle_term(anny32, small_clip) -> None:
    problem = _problem(anny32, small_clip, PRESETS["h36m"], prior=None)
    e = energy(problem, problem.init, _rig(problem, problem.init.shape))
    assert (e.terms["E_J"] == 0).all()
    assert (e.terms["E_I"] == 0).all()  # at the initialisation itself E_I vanishes
    params = _perturbed(problem.init)
    e = energy(problem, params, _rig(problem, params.shape))
    assert (e.terms["E_J"] == 0).all() and (e.terms["E_I"] > 0).all()


def test_one_frame_has_no_temporal_energy(anny32, small_clip) -> None:
    one = BodyParams(small_clip.init.shape, small_clip.init.pose[:1], small_clip.init.camera[:1])
    c = small_clip
    problem = make_problem(anny32, c.keypoints_2d[:1], c.confidences[:1], one, PRESETS["h36m"], c.image_size)
    e = energy(problem, problem.init, _rig(problem, problem.init.shape))
    assert e.total.shape == () and torch.isfinite(e.total)
    for name in ("E_T3d", "E_T2d", "E_Tcam"):
        assert (e.terms[name] == 0).all()


def test_kinetics_energy_truncation_hinge_and_camera_cap(anny32, small_clip) -> None:
    w = PRESETS["kinetics"]
    problem = _problem(anny32, small_clip, w, _simple_prior(anny32))
    rho = problem.robust_functions()
    assert rho["2d"].dead == 5.0 and rho["2d_temporal"].dead == 0.0

    def far_off(offset: float) -> tuple[BodyParams, object]:
        params = _perturbed(problem.init)
        camera = params.camera.clone()
        camera[2, 1:] += offset  # frame 2 far off: its E_R is truncated, its camera changes capped
        pose = params.pose.clone()
        pose[1, 1:] += 0.5  # frame 1 far from its initialisation: its E_I is truncated
        params = replace(params, camera=camera, pose=pose)
        return params, energy(problem, params, _rig(problem, params.shape))

    params, e = far_off(1000.0)
    _, e2 = far_off(1500.0)
    # the truncated frame's E_R is a constant, the same however far off; the others are untouched
    # (paper §4: the frame's unweighted error is truncated at tau_R, then weighted by lambda_R)
    assert e.reprojection_untruncated[2] > w.tau_R
    assert e.terms["E_R"][2] == pytest.approx(w.lambda_R * w.tau_R)
    assert e.terms["E_R"][2] == e2.terms["E_R"][2]
    assert e2.reprojection_untruncated[2] > e.reprojection_untruncated[2]
    untruncated = e.reprojection_untruncated[[0, 1, 3]]
    torch.testing.assert_close(e.terms["E_R"][[0, 1, 3]], w.lambda_R * untruncated.clamp_max(w.tau_R), rtol=1e-12, atol=0)
    torch.testing.assert_close(e.terms["E_R"], e2.terms["E_R"], rtol=0, atol=0)
    # the hinge: the untruncated E_R is the hinge reprojection energy
    X = rig_keypoints(_rig(problem, params.shape), params.pose)
    x = weak_perspective_project(X, params.camera)
    hinge = (problem.confidences[..., None] * Robust(w.hinge_huber_px, 5.0).value(x - problem.keypoints_2d)).sum((-1, -2))
    torch.testing.assert_close(e.reprojection_untruncated, hinge, rtol=1e-12, atol=0)
    # E_I is truncated per frame as well, at a level independent of the frame's own parameters
    e_i = rho["3d"].value(X - problem.keypoints_3d_init).sum((-1, -2)) + w.lambda_beta * rho["shape"].value(params.shape - problem.init.shape).sum()
    assert e_i[1] > w.tau_I and e.terms["E_I"][1] == pytest.approx(w.lambda_I * w.tau_I)
    torch.testing.assert_close(e.terms["E_I"][[0, 2, 3]], w.lambda_I * e_i[[0, 2, 3]].clamp_max(w.tau_I), rtol=1e-12, atol=0)
    assert e.terms["E_I"][1] == e2.terms["E_I"][1]
    # the cap: 10 % of the image width = 90 image px = 45 reference px = 0.2 normalised units
    cap = 0.1 * 900 * 0.5 / 225.0
    assert cap == pytest.approx(0.2)
    steps = rho["camera"].value((params.camera[1:] - params.camera[:-1]) / 225.0)[:, 1:]  # no scale penalty (kinetics)
    capped = steps.clamp_max(rho["camera"].value(t(cap))).sum(-1)
    expected_cam = w.lambda_3 * torch.cat([t([0.0]), capped])
    torch.testing.assert_close(e.terms["E_Tcam"], expected_cam, rtol=1e-12, atol=0)
    cap_value = rho["camera"].value(t(cap)).item()
    assert e.terms["E_Tcam"][2].item() == pytest.approx(w.lambda_3 * 2 * cap_value)  # both translations capped
    assert e.terms["E_Tcam"][3].item() == pytest.approx(w.lambda_3 * 2 * cap_value)  # and back
    torch.testing.assert_close(e.terms["E_Tcam"], e2.terms["E_Tcam"], rtol=0, atol=0)
    # no camera scale penalty: scaling every frame differently leaves E_Tcam unchanged
    scaled = replace(params, camera=params.camera * t([[1.0, 1.0, 1.0], [1.1, 1.0, 1.0], [0.9, 1.0, 1.0], [1.2, 1.0, 1.0]]))
    e_s = energy(problem, scaled, _rig(problem, params.shape))
    torch.testing.assert_close(e_s.terms["E_Tcam"], e.terms["E_Tcam"], rtol=0, atol=0)


def test_make_problem_nonfinite_keypoints_get_zero_confidence(anny32, small_clip) -> None:
    kp = small_clip.keypoints_2d.clone()
    conf = small_clip.confidences.clone()
    kp[1, 3, 0] = float("nan")
    kp[2, 5] = float("inf")
    conf[0, 0] = float("nan")
    conf[0, 1] = 1.7
    problem = make_problem(anny32, kp, conf, small_clip.init, PRESETS["h36m"], small_clip.image_size)
    assert problem.confidences[1, 3] == 0 and problem.confidences[2, 5] == 0 and problem.confidences[0, 0] == 0
    assert problem.confidences[0, 1] == 1.0
    assert torch.isfinite(problem.keypoints_2d).all()
    e = energy(problem, problem.init, _rig(problem, problem.init.shape))
    assert torch.isfinite(e.total)


def test_make_problem_rejects_bad_inputs(anny32, small_clip) -> None:
    c = small_clip
    with pytest.raises(BundleBodyError, match="no frames"):
        make_problem(anny32, c.keypoints_2d[:0], c.confidences[:0], c.init, PRESETS["h36m"], c.image_size)
    with pytest.raises(BundleBodyError, match="frames"):
        make_problem(anny32, c.keypoints_2d[:3], c.confidences[:3], c.init, PRESETS["h36m"], c.image_size)
    with pytest.raises(BundleBodyError, match="image size"):
        make_problem(anny32, c.keypoints_2d, c.confidences, c.init, PRESETS["h36m"], (0.0, 0.0))
    wrong = GaussianMixture(torch.zeros(1, dtype=f64), torch.zeros(1, 6, dtype=f64), torch.eye(6, dtype=f64)[None])
    with pytest.raises(BundleBodyError, match="dimension"):
        make_problem(anny32, c.keypoints_2d, c.confidences, c.init, PRESETS["h36m"], c.image_size, prior=wrong)


# ------------------------------------------------------------------------------------------- settings


def test_with_terms_rejects_bad_letters() -> None:
    for bad in ("RX", "Q", "", " , "):
        with pytest.raises(BundleBodyError, match="R, P, T"):
            EnergyWeights().with_terms(bad)


def test_presets_have_the_papers_numbers() -> None:
    """Paper appendix, table of bundle-adjustment hyperparameters; §4 for the robust changes."""
    h = PRESETS["h36m"]
    assert (h.lambda_R, h.lambda_I, h.lambda_beta, h.lambda_J) == (1e-3, 10.0, 0.2, 1e-4)
    assert (h.lambda_1, h.lambda_2, h.lambda_3) == (5.0, 1e-4, 2.0)
    assert h.tau_R is None and h.tau_I is None and not h.robust
    assert h.reprojection == "huber" and h.penalise_camera_scale and h.camera_translation_cap is None
    k = PRESETS["kinetics"]
    assert (k.lambda_R, k.lambda_I, k.lambda_beta, k.lambda_J) == (1e-3, 0.2, 0.05, 1e-4)
    assert (k.lambda_1, k.lambda_2, k.lambda_3) == (0.2, 1e-3, 20.0)
    assert (k.tau_R, k.tau_I) == (50.0, 2e-2) and k.robust
    assert k.reprojection == "hinge" and k.hinge_px == 5.0  # "0 if the error is less than 5 pixels"
    assert k.camera_translation_cap == 0.1  # 10 % of the image width
    assert k.penalise_camera_scale is False  # "we do not penalise camera scaling"
    assert h.use_reprojection and h.use_prior and h.use_temporal
    assert preset("kinetics") == k
    with pytest.raises(BundleBodyError, match="unknown preset"):
        preset("coco")


def test_load_settings_applies_overrides(tmp_path) -> None:
    path = tmp_path / "fit.toml"
    path.write_text('preset = "kinetics"\n[energy]\nlambda_R = 0.5\nhuber_2d = 7.0\n[solver]\nmax_iterations = 7\n')
    weights, solver = load_settings(path, PRESETS["h36m"], SolverConfig())
    assert weights == replace(PRESETS["kinetics"], lambda_R=0.5, huber_2d=7.0)
    assert solver == replace(SolverConfig(), max_iterations=7)
    # without a preset the given weights are the base
    path.write_text("[energy]\nlambda_3 = 3.0\n")
    weights, solver = load_settings(path, PRESETS["h36m"], SolverConfig(max_iterations=3))
    assert weights == replace(PRESETS["h36m"], lambda_3=3.0) and solver.max_iterations == 3


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("[energy]\nlamda_R = 0.5\n", "lamda_R"),
        ("[solver]\nmax_iters = 5\n", "max_iters"),
        ("[energyy]\nlambda_R = 0.5\n", "energyy"),
        ('preset = "coco"\n', "coco"),
        ("[energy\nlambda_R = ", "TOML"),
    ],
)
def test_load_settings_rejects_unknown_keys(tmp_path, text: str, fragment: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(BundleBodyError) as info:
        load_settings(path, PRESETS["h36m"], SolverConfig())
    message = str(info.value)
    assert fragment in message
    if fragment != "coco":
        assert str(path) in message


def test_load_settings_missing_file(tmp_path) -> None:
    path = tmp_path / "absent.toml"
    with pytest.raises(BundleBodyError) as info:
        load_settings(path, PRESETS["h36m"], SolverConfig())
    assert str(path) in str(info.value)
