"""The in-the-wild energy (paper §4): inner min over a frame's detections, truncation, and LM on it."""

from __future__ import annotations

import torch

from bundlebody.config import PRESETS, SolverConfig
from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence
from bundlebody.solve import lm
from bundlebody.solve.problem import BodyParams, energy, make_problem


def _clip(body, T=8, seed=3):
    return make_clip(body, smooth_pose_sequence(T, len(body.optimised_bones), torch.Generator().manual_seed(seed)), seed=seed,
                     init_pose_noise=0.02, init_shape_noise=0.0)  # fmt: skip


def _candidates(clip, shift=120.0):
    person = torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1)
    bystander = person.clone()
    bystander[..., 0] += shift
    return person, bystander


def test_inner_min_picks_the_matching_detection_whatever_the_order(anny32):
    clip = _clip(anny32)
    person, bystander = _candidates(clip)
    w = PRESETS["kinetics"]
    a = make_problem(anny32, clip.keypoints_2d, clip.confidences, clip.init, w, clip.image_size, candidates=torch.stack([person, bystander], 1))
    b = make_problem(anny32, clip.keypoints_2d, clip.confidences, clip.init, w, clip.image_size, candidates=torch.stack([bystander, person], 1))
    plain = make_problem(anny32, clip.keypoints_2d, clip.confidences, clip.init, w, clip.image_size)
    rig = anny32.keypoint_rig(clip.truth.shape)
    ea, eb, ep = (energy(p, clip.truth, rig) for p in (a, b, plain))
    torch.testing.assert_close(ea.terms["E_R"], eb.terms["E_R"])
    torch.testing.assert_close(ea.terms["E_R"], ep.terms["E_R"])
    torch.testing.assert_close(ea.detected_2d, a.keypoints_2d)


def test_a_missed_tracked_detection_is_replaced_by_a_matching_candidate(anny32):
    clip = _clip(anny32)
    person, bystander = _candidates(clip)
    conf = clip.confidences.clone()
    conf[2] = 0.0  # the tracker skipped frame 2, but the person is among its detections
    w = PRESETS["kinetics"]
    with_candidates = make_problem(anny32, clip.keypoints_2d, conf, clip.init, w, clip.image_size,
                                   candidates=torch.stack([bystander, person], 1))  # fmt: skip
    e = energy(with_candidates, clip.truth, anny32.keypoint_rig(clip.truth.shape))
    assert e.confidences[2].sum() > 0
    torch.testing.assert_close(e.detected_2d[2], person[2, :, :2] * with_candidates.pixel_scale)


def test_lm_gradient_matches_autograd_with_candidates(anny32):
    clip = _clip(anny32, T=5)
    person, bystander = _candidates(clip, shift=30.0)
    w = PRESETS["kinetics"]
    problem = make_problem(anny32, clip.keypoints_2d, clip.confidences, clip.init, w, clip.image_size,
                           candidates=torch.stack([bystander, person], 1), candidate_inits=[clip.truth])  # fmt: skip
    params = clip.init.to(torch.float64)
    system, _, _ = lm.linearise(problem, params)
    shape = params.shape.clone().requires_grad_(True)
    pose = params.pose.clone().requires_grad_(True)
    camera = params.camera.clone().requires_grad_(True)
    total = energy(problem, BodyParams(shape, pose, camera), anny32.keypoint_rig(shape, differentiable=True)).total
    total.backward()
    g = torch.cat([pose.grad.reshape(5, -1), camera.grad], 1)
    assert (g - system.gradient_frames).abs().max() < 1e-9 * g.abs().max()
    assert (shape.grad - system.gradient_shape).abs().max() < 1e-9 * g.abs().max()


def test_robust_fit_ignores_frames_where_only_a_bystander_is_detected(anny32):
    clip = _clip(anny32, T=12)
    person, bystander = _candidates(clip, shift=150.0)
    kp, conf = clip.keypoints_2d.clone(), clip.confidences.clone()
    wrong = [3, 7]
    kp[wrong] = bystander[wrong, :, :2]  # the tracker followed the wrong person in two frames
    w = PRESETS["kinetics"]
    problem = make_problem(anny32, kp, conf, clip.init, w, clip.image_size, candidates=torch.stack([bystander, person], 1))
    params, report = lm.solve_lm(problem, config=SolverConfig(max_iterations=30))
    e = energy(problem, params, anny32.keypoint_rig(params.shape))
    # every frame ends up matched to the real person, so the fit stays on them
    err = (e.keypoints_2d / problem.pixel_scale - clip.keypoints_2d).norm(dim=-1).mean(-1)
    assert err.max() < 15.0, err
    assert torch.isfinite(params.pose).all()


def test_inlier_frames_is_the_papers_test_whatever_preset_fitted(anny32):
    """Robust fit: inlier = E_R not truncated at tau_R. Any other fit: the same hinge test with the kinetics
    settings, recomputed by hand here; a frame without a detection is never an inlier."""
    from bundlebody.energy.robust import Robust
    from bundlebody.fit_video import inlier_frames
    from bundlebody.fitting import fit_keypoints

    clip = _clip(anny32, T=8, seed=5)
    kp = torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1).to(torch.float64)
    kp[2, :, :2] += 60.0  # a frame whose detection is far off
    kp[5, :, 2] = 0.0  # a frame with no detection
    k = PRESETS["kinetics"]
    robust = fit_keypoints(anny32, kp, clip.image_size, k, "none", SolverConfig(), clip.init, None, "kinetics")
    got = inlier_frames(robust)
    e_r = robust.energy_terms["E_R"].numpy()
    has = kp[..., 2].sum(-1).numpy() > 0
    assert (got == (has & (e_r < k.lambda_R * k.tau_R * (1 - 1e-9)))).all()
    assert not got[2] and not got[5] and got.sum() >= 5

    plain = fit_keypoints(anny32, kp, clip.image_size, PRESETS["h36m"], "none", SolverConfig(), clip.init, None, "h36m")
    scale = k.reference_image_size / max(clip.image_size)
    r = (plain.keypoints_2d.double() - kp[..., :2]) * scale
    by_hand = (kp[..., 2, None] * Robust(k.hinge_huber_px, k.hinge_px).value(r)).sum((-1, -2)) < k.tau_R
    assert (inlier_frames(plain) == (by_hand.numpy() & has)).all()
    assert (inlier_frames(plain) == got).all()  # same frames, same projections (solver "none")


def test_the_default_2d_robust_function_is_l1_beyond_a_few_pixels(anny32):
    """The paper's Huber "i.e. L1 error": the default 2D threshold is 3 reference px (chosen by measurement,
    docs/RESULTS.md "Robust functions"; 10 px before, quadratic over most detector residuals). A frame's E_R at
    a uniform 8-px error is then 17 x 3 x (8 - 1.5) per axis, not 17 x 8^2 / 2."""
    clip = _clip(anny32, T=3)
    w = PRESETS["h36m"]
    assert w.huber_2d == 3.0 and PRESETS["kinetics"].huber_2d == 3.0
    shifted = clip.keypoints_2d.clone()
    problem0 = make_problem(anny32, shifted, clip.confidences.clone().fill_(1.0), clip.truth, w, clip.image_size)
    rig = anny32.keypoint_rig(clip.truth.shape)
    x = energy(problem0, clip.truth, rig).keypoints_2d / problem0.pixel_scale  # the truth's own projections, image px
    offset = 8.0 / problem0.pixel_scale  # 8 reference px along x
    kp = x.clone()
    kp[..., 0] += offset
    problem = make_problem(anny32, kp, torch.ones(kp.shape[:2], dtype=kp.dtype), clip.truth, w, clip.image_size)
    e = energy(problem, clip.truth, rig)
    expected = 17 * 3.0 * (8.0 - 1.5)
    torch.testing.assert_close(e.reprojection_untruncated, torch.full((3,), expected, dtype=torch.float64), rtol=1e-9, atol=1e-9)
