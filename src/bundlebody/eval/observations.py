"""Observation models: what a monocular video would give a fitter, from exact 2D projections.

``gt``: the exact projections, every keypoint with confidence 1 (the paper's "gt. keypoints" rows).
``detector``: a detector-like model (seeded):

- confidences drawn per keypoint in [0.6, 1.0]; keypoints hidden behind the torso (deeper than the torso
  by more than 5 cm and inside its 2D box) drop to [0.1, 0.4] and get 3x the jitter;
- pixel jitter with standard deviation ``jitter`` (default 2%) of the person's box height;
- confidence-dependent dropout: a keypoint is lost (confidence 0) with probability ``0.6 (1 - conf)``;
- left/right swaps of the whole body in ``swap_rate`` of the frames;
- outlier keypoints (moved uniformly within the box) at ``outlier_rate``;
- missed detections: ``miss_rate`` of the frames have no person at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bundlebody.body.model import COCO17_FLIP, COCO17_NAMES

TORSO = tuple(COCO17_NAMES.index(n) for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip"))


@dataclass(frozen=True)
class DetectorNoise:
    """Settings of the ``detector`` observation model (see the module docstring)."""

    jitter: float = 0.02
    swap_rate: float = 0.03
    outlier_rate: float = 0.02
    miss_rate: float = 0.03
    occlusion_margin_m: float = 0.05


def gt_observations(projected: np.ndarray) -> np.ndarray:
    """``(T, 17, 2)`` px -> ``(T, 17, 3)`` [x, y, 1]."""
    return np.concatenate([projected, np.ones(projected.shape[:-1] + (1,))], -1)


def detector_observations(
    projected: np.ndarray, depth: np.ndarray, rng: np.random.Generator, noise: DetectorNoise = DetectorNoise()
) -> np.ndarray:
    """Detector-like observations of ``projected (T, 17, 2)`` px with camera depths ``depth (T, 17)`` m.

    Returns ``(T, 17, 3)`` [x, y, conf] px (conf 0 = missing; then x, y are 0).
    """
    T, K, _ = projected.shape
    lo, hi = projected.min(1), projected.max(1)  # (T, 2)
    box_h = np.maximum(hi[:, 1] - lo[:, 1], 1.0)
    conf = rng.uniform(0.6, 1.0, size=(T, K))
    torso_depth = depth[:, list(TORSO)].mean(1, keepdims=True)
    t_lo, t_hi = projected[:, list(TORSO)].min(1), projected[:, list(TORSO)].max(1)
    inside = np.all((projected >= t_lo[:, None]) & (projected <= t_hi[:, None]), -1)
    occluded = (depth > torso_depth + noise.occlusion_margin_m) & inside
    conf[occluded] = rng.uniform(0.1, 0.4, size=int(occluded.sum()))
    sigma = noise.jitter * box_h[:, None, None] * np.where(occluded, 3.0, 1.0)[..., None]
    xy = projected + sigma * rng.standard_normal((T, K, 2))
    swap = rng.random(T) < noise.swap_rate
    xy[swap] = xy[swap][:, list(COCO17_FLIP)]
    conf[swap] = conf[swap][:, list(COCO17_FLIP)]
    outlier = rng.random((T, K)) < noise.outlier_rate
    span = np.maximum(hi - lo, 1.0)
    random_xy = lo[:, None] + rng.random((T, K, 2)) * span[:, None]
    xy[outlier] = random_xy[outlier]
    conf[rng.random((T, K)) < 0.6 * (1.0 - conf)] = 0.0
    conf[rng.random(T) < noise.miss_rate] = 0.0
    xy[conf == 0] = 0.0
    return np.concatenate([xy, conf[..., None]], -1)
