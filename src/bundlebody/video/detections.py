"""The types every detector shares: one frame's people (:class:`Detections`) and the :class:`Detector` protocol.

A detector turns one RGB frame into a :class:`Detections`: person boxes ``(P, 5)`` ``[x1, y1, x2, y2,
score]`` and COCO-17 keypoints ``(P, 17, 3)`` ``[x, y, conf]``, in pixels of that frame (x right, y
down, origin at the top-left corner of the image, as in :mod:`bundlebody.io.keypoints`). The backends
(:mod:`bundlebody.video.blazepose`, :mod:`bundlebody.video.yolo`) import only this module; running them is
:mod:`bundlebody.video.detect`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from bundlebody.io.keypoints import sanitize_keypoints, sanitize_scores

__all__ = ["NUM_KEYPOINTS", "Detections", "Detector", "boxes_from_keypoints"]

NUM_KEYPOINTS = 17


@dataclass(frozen=True, eq=False)
class Detections:
    """The people found in one frame.

    Attributes:
        boxes: ``(P, 5)`` float32 ``[x1, y1, x2, y2, score]`` in pixels, score in ``[0, 1]``.
        keypoints: ``(P, 17, 3)`` float32 COCO-17 ``[x, y, conf]`` in pixels (sanitised like
            :func:`bundlebody.io.keypoints.sanitize_keypoints`: a missing keypoint is all zeros).
    """

    boxes: np.ndarray
    keypoints: np.ndarray

    def __post_init__(self) -> None:
        boxes = np.asarray(self.boxes, dtype=np.float32).reshape(-1, 5) if np.size(self.boxes) else np.zeros((0, 5), np.float32)
        keypoints = np.asarray(self.keypoints, dtype=np.float32)
        if keypoints.size == 0:
            keypoints = np.zeros((0, NUM_KEYPOINTS, 3), np.float32)
        if keypoints.ndim != 3 or keypoints.shape[1:] != (NUM_KEYPOINTS, 3):
            raise ValueError(f"keypoints must have shape (P, 17, 3), got {keypoints.shape}")
        if boxes.shape[0] != keypoints.shape[0]:
            raise ValueError(f"{boxes.shape[0]} boxes but {keypoints.shape[0]} keypoint sets")
        boxes = boxes.copy()
        boxes[:, 4] = sanitize_scores(boxes[:, 4])
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "keypoints", sanitize_keypoints(keypoints))

    @classmethod
    def empty(cls) -> "Detections":
        return cls(np.zeros((0, 5), np.float32), np.zeros((0, NUM_KEYPOINTS, 3), np.float32))

    @property
    def scores(self) -> np.ndarray:
        """``(P,)`` person scores."""
        return self.boxes[:, 4]

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


@runtime_checkable
class Detector(Protocol):
    """Anything that finds people in frames.

    ``detect(frame, index)`` gets the ``index``-th frame of the clip being processed as an ``(H, W, 3)``
    RGB uint8 array (or ``None`` for detectors that do not look at pixels, such as
    :class:`FileDetector`) and returns its :class:`Detections`. ``reset()`` forgets any state carried
    from frame to frame; :func:`detect_video` calls it before the first frame.
    """

    name: str

    def detect(self, frame: np.ndarray | None, index: int) -> Detections: ...

    def reset(self) -> None: ...


def boxes_from_keypoints(keypoints: np.ndarray, scores: np.ndarray, min_confidence: float = 0.0) -> np.ndarray:
    """``(P, 17, 3)`` keypoints + ``(P,)`` scores -> ``(P, 5)`` boxes spanning the keypoints with ``conf >
    min_confidence`` (zeros for a person with none)."""
    kp = np.asarray(keypoints, dtype=np.float32).reshape(-1, NUM_KEYPOINTS, 3)
    out = np.zeros((kp.shape[0], 5), np.float32)
    out[:, 4] = np.asarray(scores, dtype=np.float32).reshape(-1)
    for p in range(kp.shape[0]):
        seen = kp[p, :, 2] > min_confidence
        if seen.any():
            xy = kp[p, seen, :2]
            out[p, :4] = (xy[:, 0].min(), xy[:, 1].min(), xy[:, 0].max(), xy[:, 1].max())
    return out
