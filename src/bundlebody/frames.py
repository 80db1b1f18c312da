"""Per-frame index helpers shared by the solver's initialisation and the tracker (NumPy, no torch)."""

from __future__ import annotations

import numpy as np


def nearest_frames(valid: np.ndarray) -> np.ndarray:
    """``(T,)`` bool -> ``(T,)`` int64: each frame's nearest frame where ``valid`` holds (itself if it does;
    the earlier one on a tie); all ``-1`` when no frame is valid.

    The paper initialises skipped frames from the nearest non-skipped frame. O(T log T).
    """
    valid = np.asarray(valid, bool)
    if valid.ndim != 1:
        raise ValueError(f"valid must be (T,), got shape {valid.shape}")
    frames = np.flatnonzero(valid)
    T = valid.shape[0]
    if frames.size == 0:
        return np.full(T, -1, np.int64)
    t = np.arange(T)
    right = np.clip(np.searchsorted(frames, t, side="left"), 0, frames.size - 1)
    left = np.clip(right - 1, 0, frames.size - 1)
    after, before = frames[right], frames[left]
    use_before = np.abs(t - before) <= np.abs(after - t)
    return np.where(use_before, before, after).astype(np.int64)
