"""Synthetic clips for tests and solver benchmarks: a body posed by a smooth motion, seen by a weak-perspective
camera, with detector-like 2D noise and a noisy per-frame initialisation (as a per-frame regressor gives)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from bundlebody.body.model import BodyModel
from bundlebody.body.rig import rig_keypoints
from bundlebody.camera import project
from bundlebody.solve.problem import BodyParams


@dataclass(frozen=True)
class SyntheticClip:
    """Ground truth, observations and a noisy initialisation of one clip (image px, metres).

    Attributes:
        truth: the parameters that made the observations.
        keypoints_2d: ``(T, 17, 2)`` noisy detections, px.
        confidences: ``(T, 17)``, 0 for dropped keypoints.
        init: the noisy per-frame initialisation.
        keypoints_3d: ``(T, 17, 3)`` true keypoints, camera frame, m.
        image_size: ``(width, height)`` px.
    """

    truth: BodyParams
    keypoints_2d: torch.Tensor
    confidences: torch.Tensor
    init: BodyParams
    keypoints_3d: torch.Tensor
    image_size: tuple[float, float]


def smooth_pose_sequence(T: int, bones: int, generator: torch.Generator, amplitude: float = 0.35) -> torch.Tensor:
    """``(T, bones, 3)`` axis-angle: a sum of three slow sinusoids per coordinate, plus a root yaw sweep."""
    t = torch.arange(T, dtype=torch.float64)[:, None, None]
    pose = torch.zeros(T, bones, 3, dtype=torch.float64)
    for _ in range(3):
        freq = 0.02 + 0.08 * torch.rand(1, bones, 3, generator=generator, dtype=torch.float64)
        phase = 6.283 * torch.rand(1, bones, 3, generator=generator, dtype=torch.float64)
        amp = amplitude / 3 * torch.rand(1, bones, 3, generator=generator, dtype=torch.float64)
        pose = pose + amp * torch.sin(freq * t + phase)
    pose[:, 0] = 0.0
    pose[:, 0, 1] = 0.8 * torch.sin(0.01 * t[:, 0, 0])  # yaw about the camera's vertical axis
    return pose


def make_clip(
    body: BodyModel,
    poses: torch.Tensor,
    seed: int = 0,
    noise_px: float = 3.0,
    drop_fraction: float = 0.1,
    image_size: tuple[float, float] = (450.0, 450.0),
    init_pose_noise: float = 0.08,
    init_shape_noise: float = 0.3,
    shape: torch.Tensor | None = None,
    focal_px: float | None = None,
) -> SyntheticClip:
    """A clip of ``poses (T, B, 3)`` with ``shape`` (default: random), a drifting camera, noisy detections
    and a noisy initialisation. ``focal_px``: the detections are the perspective image of the body
    (:func:`bundlebody.camera.project` about the image centre) instead of its weak-perspective one."""
    g = torch.Generator().manual_seed(seed)
    T, B = poses.shape[:2]
    random_shape = 0.5 * torch.randn(body.shape_dim, generator=g, dtype=torch.float64)
    shape = random_shape if shape is None else torch.as_tensor(shape, dtype=torch.float64)
    t = torch.arange(T, dtype=torch.float64)
    s = 200.0 * (1 + 0.1 * torch.sin(0.013 * t))
    cam = torch.stack([s, 225 + 20 * torch.sin(0.007 * t), 225 + 10 * torch.cos(0.011 * t)], -1)
    truth = BodyParams(shape, poses.to(torch.float64), cam)
    rig = body.keypoint_rig(shape, "coco17", shape_derivatives=False).to(torch.float64)
    X = rig_keypoints(rig, truth.pose)
    centre = torch.tensor(image_size, dtype=torch.float64) / 2
    x = project(X, cam, focal_px, centre if focal_px is not None else None)
    detections = x + noise_px * torch.randn(x.shape, generator=g, dtype=torch.float64)
    conf = 0.5 + 0.5 * torch.rand(T, 17, generator=g, dtype=torch.float64)
    conf[torch.rand(T, 17, generator=g) < drop_fraction] = 0.0
    init = BodyParams(
        shape=shape + init_shape_noise * torch.randn(shape.shape, generator=g, dtype=torch.float64),
        pose=truth.pose + init_pose_noise * torch.randn(truth.pose.shape, generator=g, dtype=torch.float64),
        camera=cam * torch.tensor([1.0, 0.0, 0.0]) * (1 + 0.03 * torch.randn(T, 1, generator=g, dtype=torch.float64))
        + cam * torch.tensor([0.0, 1.0, 1.0])
        + torch.tensor([0.0, 1.0, 1.0]) * 4.0 * torch.randn(T, 3, generator=g, dtype=torch.float64),
    )
    return SyntheticClip(truth, detections, conf, init, X, image_size)
