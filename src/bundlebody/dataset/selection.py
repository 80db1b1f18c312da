"""Which tracks of a built dataset become training data: the paper's section 5 selection, one rule.

A clip is *crowded* when some frame has more than ``max_people`` detections (the paper skipped Kinetics videos
with more than 6 people; crowded clips are not fitted at all). A track is *short* below ``min_track_frames``
tracked frames. Otherwise it is selected when its E_norm (eq. 9: total energy over the 3D trajectory
length; every term is >= 0, E_J being measured from the prior's floor) is at most ``enorm_threshold``.
Inside a selected track, the training frames are its inlier frames (``bundlebody.fit_video.inlier_frames``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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


__all__ = ["DEFAULT_ENORM_THRESHOLD", "REASONS", "SelectionRule"]
