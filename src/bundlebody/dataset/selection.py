"""Which tracks of a built dataset become training data: the paper's section 5 selection, one rule.

A clip is *crowded* when some frame has more than ``max_people`` detections (the paper skipped Kinetics videos
with more than 6 people; crowded clips are not fitted at all). A track is *short* below ``min_track_frames``
tracked frames. Otherwise it is selected when its E_norm (eq. 9: total energy over the 3D trajectory
length; every term is >= 0, E_J being measured from the prior's floor) is at most ``enorm_threshold``.
Inside a selected track, the training frames are its inlier frames (:func:`inlier_mask`, the paper's test;
``fit_video`` and the report use it too).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from bundlebody.config import PRESETS, EnergyWeights
from bundlebody.solve.problem import robust_functions
from bundlebody.solve.residuals import reprojection_error

REASONS = ("selected", "crowded", "short", "E_norm", "failed", "no people")
"""Every value of ``clips.parquet``'s ``reason`` column."""

DEFAULT_ENORM_THRESHOLD = 0.47
"""Default E_norm threshold (energy per metre of 3D keypoint motion), calibrated on held-out mocap clips with
in-the-wild corruptions (docs/RESULTS.md, "E_norm calibration"; 0.465 with the 3-px Huber, 0.58 before)."""


@dataclass(frozen=True)
class SelectionRule:
    """``max_people``: most detections in any frame; ``min_track_frames``: fewest tracked frames;
    ``enorm_threshold``: the largest E_norm kept (None keeps every track that is neither crowded nor short)."""

    max_people: int = 6
    min_track_frames: int = 25
    enorm_threshold: float | None = DEFAULT_ENORM_THRESHOLD

    def __post_init__(self) -> None:
        if self.max_people < 1:
            raise ValueError(f"max_people must be >= 1, got {self.max_people}")
        if self.min_track_frames < 1:
            raise ValueError(f"min_track_frames must be >= 1, got {self.min_track_frames}")
        if self.enorm_threshold is not None and not (self.enorm_threshold >= 0 and math.isfinite(self.enorm_threshold)):
            raise ValueError(f"enorm_threshold must be a finite number >= 0, got {self.enorm_threshold}")

    def reason(self, max_people: int, tracked_frames: int, enorm: float | None) -> str:
        """The selection verdict of one track: ``"selected"`` or the first rule it fails."""
        if max_people > self.max_people:
            return "crowded"
        if tracked_frames < self.min_track_frames:
            return "short"
        if enorm is None or not math.isfinite(enorm) or (self.enorm_threshold is not None and enorm > self.enorm_threshold):
            return "E_norm"
        return "selected"


def inlier_mask(keypoints_2d, observed_2d, image_size: tuple[float, float], weights: EnergyWeights | None = None) -> np.ndarray:
    """``(T,)`` bool: frames with a detection whose fitted reprojection error passes the paper's in-the-wild
    test (sections 4 and 5.2): the error ``e_R`` as the robust variant measures it (per coordinate the hinge,
    zero below ``hinge_px`` reference px, then L1; confidence-weighted; summed over keypoints) is below
    ``tau_R``.

    ``keypoints_2d (T, 17, 2)`` the fit's projections, ``observed_2d (T, 17, 3)`` the detections it fitted
    ``[x, y, conf]``, both image px; ``image_size (width, height)`` px. ``weights`` with ``tau_R`` set (the
    robust energy) test with their own settings (then ``E_R = lambda_R min(e_R, tau_R)``, so this is "E_R not
    truncated"); any other weights, or None, with the ``kinetics`` preset's (5 px, tau_R = 50), so every
    track is selected by the same rule whichever weights fitted it.
    """
    w = weights if weights is not None and weights.tau_R is not None else PRESETS["kinetics"]
    assert w.tau_R is not None
    scale = w.reference_image_size / float(max(image_size))
    rho = robust_functions(w)["2d"]
    fitted = torch.as_tensor(np.asarray(keypoints_2d, np.float64))
    observed = torch.as_tensor(np.asarray(observed_2d, np.float64))
    e_r = reprojection_error(fitted * scale, observed[..., :2] * scale, observed[..., 2], rho)
    seen = (observed[..., 2] > 0).any(-1)
    return (seen & (e_r < w.tau_R)).numpy()


__all__ = ["DEFAULT_ENORM_THRESHOLD", "REASONS", "SelectionRule", "inlier_mask"]
