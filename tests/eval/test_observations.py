"""``bundlebody.eval.observations``: the exact (``gt``) observation model and each effect of the ``detector``
model in isolation (jitter size, confidence ranges, the dropout rate, torso occlusion, whole-body left/right
swaps, outliers inside the box, missed frames), checked against the documented numbers; seeding.

``tests/experiments/test_mocap_benchmark.py`` checks the combined default model on a moving body.
"""

from __future__ import annotations

import numpy as np
import pytest

from bundlebody.body.model import COCO17_FLIP, COCO17_NAMES
from bundlebody.eval.observations import TORSO, DetectorNoise, detector_observations, gt_observations

QUIET = DetectorNoise(jitter=0.0, swap_rate=0.0, outlier_rate=0.0, miss_rate=0.0)
"""Every effect off except the confidences and their dropout (which are always on)."""


def _body(T: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(T, 17, 2)`` px of a standing figure (295 px tall) and ``(T, 17)`` depths, every keypoint at 5 m.

    The head is above and the legs below the shoulder-hip box, the arms outside it, so nothing is
    inside the torso box but the torso's own corners.
    """
    rng = np.random.default_rng(seed)
    x = np.array([0, -5, 5, -10, 10, -40, 40, -70, 70, -90, 90, -30, 30, -32, 32, -34, 34], dtype=np.float64)
    y = np.array([-140, -145, -145, -140, -140, -100, -100, -60, -60, -20, -20, 0, 0, 70, 70, 150, 150], dtype=np.float64)
    base = np.stack([x, y], -1) + [320.0, 240.0]
    projected = base[None] + rng.uniform(-20, 20, (T, 1, 2))  # the whole figure moves a little per frame
    return projected, np.full((T, 17), 5.0)


def test_torso_is_the_shoulders_and_hips():
    assert [COCO17_NAMES[i] for i in TORSO] == ["left_shoulder", "right_shoulder", "left_hip", "right_hip"]


def test_gt_observations_are_the_projections_with_full_confidence():
    projected, _ = _body(5)
    obs = gt_observations(projected)
    assert obs.shape == (5, 17, 3)
    np.testing.assert_array_equal(obs[..., :2], projected)
    np.testing.assert_array_equal(obs[..., 2], 1.0)


def test_without_noise_every_kept_keypoint_is_exact_and_confidences_are_in_range():
    projected, depth = _body(300)
    obs = detector_observations(projected, depth, np.random.default_rng(0), QUIET)
    conf = obs[..., 2]
    kept = conf > 0
    np.testing.assert_array_equal(obs[kept][:, :2], projected[kept])
    assert conf[kept].min() >= 0.6 and conf[kept].max() <= 1.0
    np.testing.assert_array_equal(obs[~kept][:, :2], 0.0)  # a missing keypoint is all zeros


def test_dropout_rate_matches_point_six_times_one_minus_confidence():
    # conf ~ U(0.6, 1): P(lost) = E[0.6 (1 - conf)] = 0.6 * 0.2 = 0.12
    projected, depth = _body(4000)
    conf = detector_observations(projected, depth, np.random.default_rng(1), QUIET)[..., 2]
    lost = (conf == 0).mean()
    assert lost == pytest.approx(0.12, abs=0.006)  # 68k keypoints: standard error ~0.0013
    # low-confidence keypoints are lost more often: P(lost | conf in [0.6, 0.7)) = 0.6 * 0.35 = 0.21 > 0.03
    kept = conf[conf > 0]
    assert (kept < 0.7).mean() < (kept >= 0.9).mean()


def test_jitter_is_two_percent_of_the_box_height():
    projected, depth = _body(3000, seed=2)
    noise = DetectorNoise(swap_rate=0.0, outlier_rate=0.0, miss_rate=0.0)
    obs = detector_observations(projected, depth, np.random.default_rng(2), noise)
    kept = obs[..., 2] > 0
    error = (obs[..., :2] - projected)[kept]
    box_h = float(projected[0, :, 1].max() - projected[0, :, 1].min())  # eyes (-145) to ankles (150): 295 px
    assert error.mean(0) == pytest.approx([0.0, 0.0], abs=0.05)
    assert error.std(0) == pytest.approx([0.02 * box_h] * 2, rel=0.03)


def test_a_keypoint_behind_the_torso_gets_low_confidence_and_triple_jitter():
    projected, depth = _body(3000, seed=3)
    projected[:, 9] = projected[:, list(TORSO)].mean(1)  # the left wrist in front of the belly in 2D...
    depth[:, 9] = 5.2  # ...but 20 cm behind the torso: hidden
    depth[:, 10] = 5.04  # the right wrist only 4 cm behind (inside the 5 cm margin) and outside the box: visible
    noise = DetectorNoise(swap_rate=0.0, outlier_rate=0.0, miss_rate=0.0)
    obs = detector_observations(projected, depth, np.random.default_rng(3), noise)
    hidden, visible = obs[:, 9, 2], obs[:, 0, 2]
    assert hidden[hidden > 0].min() >= 0.1 and hidden[hidden > 0].max() <= 0.4
    assert visible[visible > 0].min() >= 0.6
    # P(lost | conf ~ U(0.1, 0.4)) = 0.6 * (1 - 0.25) = 0.45
    assert (hidden == 0).mean() == pytest.approx(0.45, abs=0.04)
    box_h = float(projected[0, :, 1].max() - projected[0, :, 1].min())
    spread = lambda k: (obs[:, k, :2] - projected[:, k])[obs[:, k, 2] > 0].std(0)  # noqa: E731
    assert spread(9) == pytest.approx([0.06 * box_h] * 2, rel=0.08)
    assert spread(10) == pytest.approx([0.02 * box_h] * 2, rel=0.08)


def test_a_keypoint_behind_but_outside_the_torso_box_is_not_occluded():
    projected, depth = _body(2000, seed=4)
    depth[:, 0] = 6.0  # the nose 1 m behind the torso, but above the shoulders in the image
    conf = detector_observations(projected, depth, np.random.default_rng(4), QUIET)[:, 0, 2]
    assert conf[conf > 0].min() >= 0.6


def test_a_swap_mirrors_the_whole_body_left_right():
    projected, depth = _body(50, seed=5)
    noise = DetectorNoise(jitter=0.0, swap_rate=1.0, outlier_rate=0.0, miss_rate=0.0)
    obs = detector_observations(projected, depth, np.random.default_rng(5), noise)
    kept = obs[..., 2] > 0
    mirrored = projected[:, list(COCO17_FLIP)]
    np.testing.assert_array_equal(obs[kept][:, :2], mirrored[kept])
    assert not np.allclose(mirrored, projected)  # the figure is not symmetric in x about each pair


def test_outliers_stay_inside_the_persons_box():
    projected, depth = _body(200, seed=6)
    noise = DetectorNoise(jitter=0.0, swap_rate=0.0, outlier_rate=1.0, miss_rate=0.0)
    obs = detector_observations(projected, depth, np.random.default_rng(6), noise)
    lo, hi = projected.min(1), projected.max(1)
    kept = obs[..., 2] > 0
    inside = (obs[..., :2] >= lo[:, None]) & (obs[..., :2] <= hi[:, None])
    assert inside.all(-1)[kept].all()
    assert (np.linalg.norm(obs[..., :2] - projected, axis=-1)[kept] > 1.0).mean() > 0.9  # they moved


def test_missed_frames_have_no_keypoints_at_all():
    projected, depth = _body(2000, seed=7)
    noise = DetectorNoise(jitter=0.0, swap_rate=0.0, outlier_rate=0.0, miss_rate=0.25)
    obs = detector_observations(projected, depth, np.random.default_rng(7), noise)
    empty = (obs[..., 2] == 0).all(-1)
    # a frame is empty when missed (0.25) or, rarely, when all 17 keypoints dropped out (~0.12^17)
    assert empty.mean() == pytest.approx(0.25, abs=0.03)
    np.testing.assert_array_equal(obs[empty], 0.0)
    everything = DetectorNoise(miss_rate=1.0)
    np.testing.assert_array_equal(detector_observations(projected, depth, np.random.default_rng(0), everything), 0.0)


def test_the_same_seed_gives_the_same_observations():
    projected, depth = _body(100, seed=8)
    a = detector_observations(projected, depth, np.random.default_rng(42))
    b = detector_observations(projected, depth, np.random.default_rng(42))
    c = detector_observations(projected, depth, np.random.default_rng(43))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.shape == (100, 17, 3)


def test_the_input_arrays_are_not_modified():
    projected, depth = _body(100, seed=9)
    before = projected.copy(), depth.copy()
    detector_observations(projected, depth, np.random.default_rng(0), DetectorNoise(swap_rate=0.5, outlier_rate=0.5))
    np.testing.assert_array_equal(projected, before[0])
    np.testing.assert_array_equal(depth, before[1])
