"""Nearest-valid-frame lookup (skipped frames take the nearest detected one) against brute force."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bundlebody.errors import BundleBodyError
from bundlebody.frames import nearest_frames
from bundlebody.solve.problem import nearest_valid_frames


def _brute_force(valid: np.ndarray) -> np.ndarray:
    frames = np.flatnonzero(valid)
    if frames.size == 0:
        return np.full(valid.shape[0], -1)
    # argmin returns the first minimum, i.e. the earlier frame on a tie
    return np.array([frames[np.argmin(np.abs(frames - t))] for t in range(valid.shape[0])])


@pytest.mark.parametrize("seed", range(20))
def test_nearest_frames_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T = int(rng.integers(1, 60))
    valid = rng.random(T) < rng.uniform(0.05, 0.9)
    got = nearest_frames(valid)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, _brute_force(valid))
    if valid.any():
        np.testing.assert_array_equal(nearest_valid_frames(torch.from_numpy(valid)).numpy(), got)


def test_nearest_frames_ties_and_edges() -> None:
    np.testing.assert_array_equal(nearest_frames(np.array([0, 1, 0, 1, 0], bool)), [1, 1, 1, 3, 3])  # t=2: tie -> 1
    np.testing.assert_array_equal(nearest_frames(np.zeros(3, bool)), [-1, -1, -1])
    assert nearest_frames(np.zeros(0, bool)).shape == (0,)
    with pytest.raises(ValueError, match="shape"):
        nearest_frames(np.zeros((2, 2), bool))


def test_nearest_valid_frames_raises_without_any_valid_frame() -> None:
    with pytest.raises(BundleBodyError, match="no frame has any detected keypoint"):
        nearest_valid_frames(torch.zeros(4, dtype=torch.bool))
    with pytest.raises(BundleBodyError):
        nearest_valid_frames(torch.zeros(0, dtype=torch.bool))
