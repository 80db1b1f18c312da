"""solve/problem.py: the problem's units, the assembled energy against eq. 2-8 written out, term switches, the
robust variant's truncations and cap, bad inputs."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from bundlebody.body.rig import rig_keypoints
from bundlebody.camera import weak_perspective_project
from bundlebody.config import PRESETS
from bundlebody.energy.gmm import GaussianMixture
from bundlebody.energy.robust import Robust
from bundlebody.errors import BundleBodyError
from bundlebody.solve.problem import TERM_NAMES, BodyParams, energy, make_problem

f64 = torch.float64


def t(x) -> torch.Tensor:
    return torch.tensor(x, dtype=f64)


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
