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
