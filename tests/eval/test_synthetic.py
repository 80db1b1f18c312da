"""Synthetic clips (``eval.synthetic``): the smooth motion generator and ``make_clip``'s ground truth,
detections, dropped keypoints and noisy initialisation, checked against the body model's own forward pass
and the camera formulas written out here (weak perspective ``x = s X[:2] + t``; pinhole about the image
centre ``x = c + (s X[:2] + t - c) / (1 + s X[2] / f)``)."""

from __future__ import annotations

import pytest
import torch

from bundlebody.eval.synthetic import SyntheticClip, make_clip, smooth_pose_sequence

f64 = torch.float64


def _poses(body, T: int, seed: int = 0, **kw) -> torch.Tensor:
    return smooth_pose_sequence(T, len(body.optimised_bones), torch.Generator().manual_seed(seed), **kw)


# ------------------------------------------------------------------------------------- smooth_pose_sequence


def test_pose_sequence_root_is_a_pure_yaw_sweep():
    pose = smooth_pose_sequence(40, 7, torch.Generator().manual_seed(3))
    assert pose.shape == (40, 7, 3) and pose.dtype == f64
    t = torch.arange(40, dtype=f64)
    torch.testing.assert_close(pose[:, 0, 1], 0.8 * torch.sin(0.01 * t), rtol=0, atol=1e-12)
    assert (pose[:, 0, 0] == 0).all() and (pose[:, 0, 2] == 0).all()


def test_pose_sequence_is_bounded_slow_and_proportional_to_its_amplitude():
    T, bones, amplitude = 300, 9, 0.35
    pose = smooth_pose_sequence(T, bones, torch.Generator().manual_seed(4), amplitude=amplitude)
    rest = pose[:, 1:]
    assert rest.abs().max().item() <= amplitude  # three sinusoids of amplitude <= amplitude / 3 each
    assert rest.abs().max().item() > 0.3 * amplitude  # and not degenerate
    # each sinusoid has frequency <= 0.1 rad/frame: a frame-to-frame change <= 3 * (amplitude / 3) * 0.1
    assert (rest[1:] - rest[:-1]).abs().max().item() <= 0.1 * amplitude
    double = smooth_pose_sequence(T, bones, torch.Generator().manual_seed(4), amplitude=2 * amplitude)
    torch.testing.assert_close(double[:, 1:], 2 * rest, rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(double[:, 0], pose[:, 0], rtol=0, atol=0)  # the root sweep ignores the amplitude


def test_pose_sequence_is_determined_by_the_generator():
    a = smooth_pose_sequence(20, 5, torch.Generator().manual_seed(7))
    b = smooth_pose_sequence(20, 5, torch.Generator().manual_seed(7))
    c = smooth_pose_sequence(20, 5, torch.Generator().manual_seed(8))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a[:, 1:], c[:, 1:])


# ------------------------------------------------------------------------------------------------ make_clip


def test_noiseless_clip_is_the_weak_perspective_image_of_the_bodys_keypoints(anny64):
    poses = _poses(anny64, 6, seed=1)
    clip = make_clip(anny64, poses, seed=2, noise_px=0.0, drop_fraction=0.0)
    assert isinstance(clip, SyntheticClip) and clip.image_size == (450.0, 450.0)
    assert clip.keypoints_2d.shape == (6, 17, 2) and clip.confidences.shape == (6, 17) and clip.keypoints_3d.shape == (6, 17, 3)
    torch.testing.assert_close(clip.truth.pose, poses.to(f64), rtol=0, atol=0)
    with torch.no_grad():
        forward = anny64.forward(clip.truth.shape, clip.truth.pose)  # coco17, root head at the origin
    torch.testing.assert_close(clip.keypoints_3d, forward.keypoints, rtol=0, atol=1e-9)
    cam = clip.truth.camera
    expected = cam[:, None, :1] * clip.keypoints_3d[..., :2] + cam[:, None, 1:]
    torch.testing.assert_close(clip.keypoints_2d, expected, rtol=0, atol=1e-9)
    assert ((clip.confidences >= 0.5) & (clip.confidences <= 1.0)).all()
    # the camera drifts slowly around a 200 px/m body in the middle of the 450 px frame
    assert (cam[:, 0] - 200.0).abs().max() <= 20.0 and (cam[:, 1:] - 225.0).abs().max() <= 20.0
    assert not torch.allclose(cam[0], cam[-1])


def test_perspective_clip_is_the_pinhole_image_about_the_image_centre(anny64):
    poses = _poses(anny64, 4, seed=5)
    f = 600.0
    weak = make_clip(anny64, poses, seed=6, noise_px=0.0, drop_fraction=0.0, image_size=(640.0, 480.0))
    clip = make_clip(anny64, poses, seed=6, noise_px=0.0, drop_fraction=0.0, image_size=(640.0, 480.0), focal_px=f)
    torch.testing.assert_close(clip.keypoints_3d, weak.keypoints_3d, rtol=0, atol=0)  # only the image changes
    X, cam = clip.keypoints_3d, clip.truth.camera
    c = torch.tensor([320.0, 240.0], dtype=f64)
    s, t = cam[:, None, :1], cam[:, None, 1:]
    expected = c + (s * X[..., :2] + t - c) / (1 + s * X[..., 2:] / f)
    torch.testing.assert_close(clip.keypoints_2d, expected, rtol=0, atol=1e-9)
    assert (clip.keypoints_2d - weak.keypoints_2d).norm(dim=-1).max() > 1.0  # perspective is not weak perspective
    far = make_clip(anny64, poses, seed=6, noise_px=0.0, drop_fraction=0.0, image_size=(640.0, 480.0), focal_px=1e9)
    torch.testing.assert_close(far.keypoints_2d, weak.keypoints_2d, rtol=0, atol=1e-4)


def test_detection_noise_and_dropped_keypoints_have_the_requested_sizes(anny64):
    poses = _poses(anny64, 60, seed=2)
    clean = make_clip(anny64, poses, seed=9, noise_px=0.0, drop_fraction=0.0, shape=torch.zeros(anny64.shape_dim))
    noisy = make_clip(anny64, poses, seed=9, noise_px=3.0, drop_fraction=0.25, shape=torch.zeros(anny64.shape_dim))
    error = noisy.keypoints_2d - clean.keypoints_2d  # 60 x 17 x 2 = 2040 Gaussian draws
    assert error.mean().abs().item() < 0.25
    assert error.std().item() == pytest.approx(3.0, rel=0.08)
    dropped = noisy.confidences == 0
    assert dropped.double().mean().item() == pytest.approx(0.25, abs=0.05)
    kept = noisy.confidences[~dropped]
    assert ((kept >= 0.5) & (kept <= 1.0)).all() and kept.min() < 0.55 and kept.max() > 0.95
    assert (clean.confidences > 0).all()


def test_given_shape_is_the_truth_and_zero_init_noise_starts_at_it(anny64):
    poses = _poses(anny64, 5, seed=3)
    shape = torch.linspace(-1.0, 1.0, anny64.shape_dim, dtype=f64)
    clip = make_clip(anny64, poses, seed=4, shape=shape, init_pose_noise=0.0, init_shape_noise=0.0)
    torch.testing.assert_close(clip.truth.shape, shape, rtol=0, atol=0)
    torch.testing.assert_close(clip.init.shape, shape, rtol=0, atol=0)
    torch.testing.assert_close(clip.init.pose, clip.truth.pose, rtol=0, atol=0)
    # the initial camera is still a noisy estimate: a few % of scale, a few px of translation
    ratio = clip.init.camera[:, 0] / clip.truth.camera[:, 0]
    assert ((ratio - 1).abs() < 0.15).all() and not torch.allclose(ratio, torch.ones_like(ratio))
    shift = (clip.init.camera[:, 1:] - clip.truth.camera[:, 1:]).abs()
    assert (shift < 20.0).all() and (shift > 0).any()
    noisy = make_clip(anny64, poses, seed=4, shape=shape, init_pose_noise=0.08, init_shape_noise=0.3)
    pose_error = noisy.init.pose - noisy.truth.pose
    assert pose_error.std().item() == pytest.approx(0.08, rel=0.15) and not torch.equal(noisy.init.shape, shape)


def test_the_seed_determines_the_clip(anny64):
    poses = _poses(anny64, 4, seed=0)
    a, b, c = (make_clip(anny64, poses, seed=s) for s in (11, 11, 12))
    for name in ("keypoints_2d", "confidences", "keypoints_3d"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=0)
    for name in ("shape", "pose", "camera"):
        torch.testing.assert_close(getattr(a.init, name), getattr(b.init, name), rtol=0, atol=0)
        torch.testing.assert_close(getattr(a.truth, name), getattr(b.truth, name), rtol=0, atol=0)
    assert not torch.allclose(a.truth.shape, c.truth.shape)  # a random shape per seed
    assert not torch.allclose(a.keypoints_2d, c.keypoints_2d)
