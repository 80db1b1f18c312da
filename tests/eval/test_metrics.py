"""Hand-made cases for bundlebody.eval.metrics (exact values where they can be worked out by hand)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from bundlebody.eval.metrics import (
    paired_difference,
    ErrorSummary,
    OrdinalCounts,
    acceleration_error,
    mpjpe,
    ordinal_depth_accuracy,
    ordinal_depth_counts,
    pa_mpjpe,
    summarise,
    summarise_errors,
)


def _skeleton(t: int = 4, j: int = 6, seed: int = 0) -> np.ndarray:
    """A non-planar, non-symmetric random point set per frame, ~metre scale, in front of the camera."""
    rng = np.random.default_rng(seed)
    x = rng.normal(scale=0.3, size=(t, j, 3))
    x[..., 2] += 4.0
    return x


# ------------------------------------------------------------------------------------------------ MPJPE


@pytest.mark.parametrize("align", ["root", "none", "mean"])
def test_identical_is_zero(align: str) -> None:
    gt = _skeleton()
    np.testing.assert_array_equal(mpjpe(gt, gt, align=align), np.zeros(4))
    np.testing.assert_allclose(pa_mpjpe(gt, gt), 0.0, atol=1e-12)
    np.testing.assert_array_equal(acceleration_error(gt, gt, align=align), np.zeros(2))
    assert ordinal_depth_accuracy(gt, gt) == 1.0


def test_constant_offset_removed_by_alignment_only() -> None:
    gt = _skeleton()
    offset = np.array([0.3, -0.4, 1.2])  # |offset| = 1.3
    pred = gt + offset
    np.testing.assert_allclose(mpjpe(pred, gt, align="root", root=2), 0.0, atol=1e-12)
    np.testing.assert_allclose(mpjpe(pred, gt, align="mean"), 0.0, atol=1e-12)
    np.testing.assert_allclose(mpjpe(pred, gt, align="none"), 1.3, rtol=1e-12)


def test_one_joint_displaced_by_3cm() -> None:
    j = 5
    gt = _skeleton(t=3, j=j)
    pred = gt.copy()
    pred[:, 3, 1] += 0.03
    np.testing.assert_allclose(mpjpe(pred, gt, align="none"), 0.03 / j, rtol=1e-12)
    np.testing.assert_allclose(mpjpe(pred, gt, align="root", root=0), 0.03 / j, rtol=1e-12)
    # Mean alignment moves the centroid by 0.03/J: the moved joint is off by 0.03(J-1)/J, the other
    # J-1 by 0.03/J each, so the mean is 2 * 0.03 (J-1) / J^2.
    np.testing.assert_allclose(mpjpe(pred, gt, align="mean"), 0.06 * (j - 1) / j**2, rtol=1e-12)
    # Displacing the root itself under root alignment moves every other joint by 0.03.
    pred_root = gt.copy()
    pred_root[:, 0, 1] += 0.03
    np.testing.assert_allclose(mpjpe(pred_root, gt, root=0), 0.03 * (j - 1) / j, rtol=1e-12)


def test_negative_root_index() -> None:
    gt = _skeleton()
    pred = gt + 0.1
    pred[:, 1] += 0.05
    np.testing.assert_allclose(mpjpe(pred, gt, root=-1), mpjpe(pred, gt, root=5), rtol=0, atol=0)


def test_mask_and_nan_ignored() -> None:
    gt = _skeleton(t=3, j=4)
    pred = gt.copy()
    pred[:, 1] += 10.0  # huge error on joint 1 ...
    valid = np.ones((3, 4), dtype=bool)
    valid[:, 1] = False  # ... which is masked out
    np.testing.assert_allclose(mpjpe(pred, gt, valid, align="none"), 0.0, atol=1e-12)
    np.testing.assert_allclose(pa_mpjpe(pred, gt, valid), 0.0, atol=1e-9)
    gt_nan = gt.copy()
    gt_nan[:, 1, 0] = np.nan  # one NaN coordinate makes the joint missing
    np.testing.assert_allclose(mpjpe(pred, gt_nan, align="none"), 0.0, atol=1e-12)
    np.testing.assert_allclose(mpjpe(pred, gt_nan, align="mean"), 0.0, atol=1e-12)
    np.testing.assert_allclose(pa_mpjpe(pred, gt_nan), 0.0, atol=1e-9)
    # The mask only removes joints: a 2 cm error on joint 2 averages over the 3 remaining joints.
    pred[:, 2, 0] += 0.02
    np.testing.assert_allclose(mpjpe(pred, gt, valid, align="none"), 0.02 / 3, rtol=1e-12)


def test_empty_frames_and_missing_root_give_nan() -> None:
    gt = _skeleton(t=3, j=4)
    pred = gt + 0.01
    valid = np.ones((3, 4), dtype=bool)
    valid[1] = False  # frame 1: nothing valid
    valid[2, 0] = False  # frame 2: root missing
    root_err = mpjpe(pred, gt, valid, align="root", root=0)
    assert root_err[0] == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(root_err[1]) and np.isnan(root_err[2])
    mean_err = mpjpe(pred, gt, valid, align="mean")
    assert np.isnan(mean_err[1]) and mean_err[2] == pytest.approx(0.0, abs=1e-12)
    pa = pa_mpjpe(pred, gt, valid)
    assert np.isnan(pa[1]) and np.isfinite(pa[[0, 2]]).all()


def test_nan_prediction_is_not_forgiven() -> None:
    gt = _skeleton(t=3, j=4)
    pred = gt.copy()
    pred[1, 2, 0] = np.nan
    for err in (mpjpe(pred, gt, align="none"), mpjpe(pred, gt, align="mean"), pa_mpjpe(pred, gt)):
        assert np.isnan(err[1]) and np.allclose(err[[0, 2]], 0.0, atol=1e-9)
    # ... unless the ground truth of that joint is itself missing.
    valid = np.ones((3, 4), dtype=bool)
    valid[1, 2] = False
    assert np.allclose(pa_mpjpe(pred, gt, valid), 0.0, atol=1e-9)


# --------------------------------------------------------------------------------------------- PA-MPJPE


def test_similarity_transform_removed_by_pa_only() -> None:
    gt = _skeleton(t=3, j=8, seed=1)
    rot = Rotation.from_rotvec([0.4, -1.1, 0.7]).as_matrix()
    pred = 1.7 * gt @ rot.T + np.array([0.5, -0.2, 2.0])
    np.testing.assert_allclose(pa_mpjpe(pred, gt), 0.0, atol=1e-10)
    assert (mpjpe(pred, gt, align="root") > 0.1).all()
    assert (mpjpe(pred, gt, align="mean") > 0.1).all()


def test_reflection_is_not_removed_by_pa() -> None:
    gt = _skeleton(t=3, j=8, seed=2)
    mirrored = gt * np.array([-1.0, 1.0, 1.0])  # det = -1: no proper similarity maps it back
    err = pa_mpjpe(mirrored, gt)
    assert (err > 0.01).all()
    # An unrestricted orthogonal Procrustes (reflections allowed) would fit it exactly.
    for t in range(3):
        xc = mirrored[t] - mirrored[t].mean(0)
        yc = gt[t] - gt[t].mean(0)
        u, s, vt = np.linalg.svd(yc.T @ xc)
        improper = s.sum() / (xc**2).sum() * xc @ (u @ vt).T + gt[t].mean(0)
        assert np.abs(improper - gt[t]).max() < 1e-10
        assert np.linalg.det(u @ vt) < 0


def _brute_force_pa(pred: np.ndarray, gt: np.ndarray) -> float:
    """Least-squares similarity fit by generic optimisation (rotation vector, log scale, translation)."""

    def residuals(q: np.ndarray) -> np.ndarray:
        rot = Rotation.from_rotvec(q[:3]).as_matrix()
        return (math.exp(q[3]) * pred @ rot.T + q[4:] - gt).ravel()

    best = None
    for start in Rotation.from_euler("xyz", [[0, 0, 0], [np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi]]):
        q0 = np.concatenate([start.as_rotvec(), [0.0], gt.mean(0) - pred.mean(0)])
        fit = least_squares(residuals, q0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=20000)
        if best is None or fit.cost < best.cost:
            best = fit
    assert best is not None
    return float(np.linalg.norm(best.fun.reshape(-1, 3), axis=1).mean())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pa_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    gt = rng.normal(scale=0.4, size=(3, 9, 3))
    rot = Rotation.random(3, random_state=seed).as_matrix()
    noisy = 0.8 * np.einsum("tij,tkj->tki", rot, gt) + rng.normal(scale=0.05, size=gt.shape) + 1.0
    pure_random = rng.normal(scale=0.4, size=gt.shape)  # no relation to gt: large residuals
    for pred in (noisy, pure_random):
        ours = pa_mpjpe(pred, gt)
        for t in range(3):
            assert ours[t] == pytest.approx(_brute_force_pa(pred[t], gt[t]), abs=1e-6)


def test_pa_with_mask_matches_subset() -> None:
    rng = np.random.default_rng(5)
    gt = rng.normal(size=(2, 7, 3))
    pred = gt + rng.normal(scale=0.1, size=gt.shape)
    valid = np.ones((2, 7), dtype=bool)
    valid[0, [1, 4]] = False
    masked = pa_mpjpe(pred, gt, valid)
    keep = [0, 2, 3, 5, 6]
    assert masked[0] == pytest.approx(pa_mpjpe(pred[:1, keep], gt[:1, keep])[0], abs=1e-12)
    assert masked[1] == pytest.approx(pa_mpjpe(pred[1:], gt[1:])[0], abs=1e-12)


# ---------------------------------------------------------------------------------------- Acceleration


def test_constant_velocity_offset_has_zero_acceleration_error() -> None:
    gt = _skeleton(t=6, j=5)
    steps = np.arange(6, dtype=np.float64)[:, None, None]
    velocity = np.array([0.02, -0.01, 0.05])
    pred = gt + steps * velocity  # whole body drifting at constant velocity
    pred[:, 2] += steps[:, 0] * np.array([0.0, 0.03, 0.0])  # one joint with its own constant velocity
    for align in ("root", "none", "mean"):
        np.testing.assert_allclose(acceleration_error(pred, gt, align=align), 0.0, atol=1e-12)


def test_quadratic_motion_exact_acceleration_error() -> None:
    t, j = 7, 4
    gt = _skeleton(t=t, j=j)
    a = np.array([0.012, 0.0, -0.009])  # |a| = 0.015 m/frame^2
    steps = np.arange(t, dtype=np.float64)[:, None]
    pred = gt.copy()
    pred[:, 3] += 0.5 * steps**2 * a  # x(t) = a t^2 / 2  =>  x[t-1] - 2x[t] + x[t+1] = a
    err = acceleration_error(pred, gt, align="root", root=0)
    assert err.shape == (t - 2,)
    np.testing.assert_allclose(err, 0.015 / j, rtol=1e-9)
    np.testing.assert_allclose(acceleration_error(pred, gt, align="none"), 0.015 / j, rtol=1e-9)
    # Mean alignment: the centroid accelerates by a/J, so the moved joint is off by |a|(J-1)/J and the
    # others by |a|/J each.
    np.testing.assert_allclose(
        acceleration_error(pred, gt, align="mean"), 2 * 0.015 * (j - 1) / j**2, rtol=1e-9
    )
    # Whole-body quadratic drift is an acceleration error only without alignment.
    drift = gt + 0.5 * steps[..., None] ** 2 * a
    np.testing.assert_allclose(acceleration_error(drift, gt, align="root"), 0.0, atol=1e-12)
    np.testing.assert_allclose(acceleration_error(drift, gt, align="none"), 0.015, rtol=1e-9)


def test_acceleration_mask_needs_all_three_frames() -> None:
    t, j = 5, 3
    gt = _skeleton(t=t, j=j)
    pred = gt.copy()
    pred[2, 1, 0] += 0.04  # a spike on joint 1 at frame 2: second differences +0.04, -0.08, +0.04
    err = acceleration_error(pred, gt, align="none")
    np.testing.assert_allclose(err, np.array([0.04, 0.08, 0.04]) / j, rtol=1e-9)
    valid = np.ones((t, j), dtype=bool)
    valid[4, 1] = False  # joint 1 missing at frame 4: drops it from the window centred on frame 3
    err = acceleration_error(pred, gt, valid, align="none")
    np.testing.assert_allclose(err, [0.04 / 3, 0.08 / 3, 0.0], atol=1e-12)
    # Mean alignment uses the same joint set in all three frames: a joint dropping out is no jump.
    gt_far = gt.copy()
    gt_far[4, 1] = [50.0, 50.0, 50.0]  # would shift the centroid of frame 4 if it were used
    err = acceleration_error(gt_far, gt_far, valid, align="mean")
    np.testing.assert_allclose(err, 0.0, atol=1e-12)
    assert acceleration_error(gt[:2], gt[:2]).shape == (0,)
    valid[:] = False
    assert np.isnan(acceleration_error(pred, gt, valid)).all()


# ---------------------------------------------------------------------------------------- Ordinal depth


def _with_depths(z: list[list[float]]) -> np.ndarray:
    z_arr = np.asarray(z, dtype=np.float64)
    pts = np.zeros(z_arr.shape + (3,))
    pts[..., 0] = np.arange(z_arr.shape[1])  # x, y do not matter
    pts[..., 2] = z_arr
    return pts


def test_ordinal_one_flipped_pair() -> None:
    gt = _with_depths([[1.0, 1.5, 2.2]])  # gaps: (0,1) -0.5, (0,2) -1.2, (1,2) -0.7
    pred = _with_depths([[1.0, 1.6, 1.4]])  # (0,1) -0.6 ok, (0,2) -0.4 ok, (1,2) +0.2 flipped
    assert ordinal_depth_accuracy(pred, gt) == pytest.approx(2 / 3)
    assert ordinal_depth_counts(pred, gt) == OrdinalCounts(correct=2, compared=3, ambiguous=0)


def test_ordinal_ambiguous_pairs_ignored() -> None:
    gt = _with_depths([[1.0, 1.05, 2.0]])  # (0,1) gap 0.05 < 0.1: ambiguous
    pred = _with_depths([[1.1, 1.0, 1.5]])  # flips (0,1), the others are right
    assert ordinal_depth_counts(pred, gt) == OrdinalCounts(correct=2, compared=2, ambiguous=1)
    assert ordinal_depth_accuracy(pred, gt) == 1.0
    assert ordinal_depth_accuracy(pred, gt, ambiguous=0.0) == pytest.approx(2 / 3)
    assert ordinal_depth_accuracy(pred, gt, ambiguous=0.04) == pytest.approx(2 / 3)


def test_ordinal_pools_frames_masks_and_nan() -> None:
    gt = _with_depths([[1.0, 1.5, 2.2], [1.0, 2.0, 3.0]])
    pred = _with_depths([[1.0, 1.6, 1.4], [3.0, 2.0, 1.0]])  # frame 0: 2/3 right, frame 1: 0/3 right
    assert ordinal_depth_counts(pred, gt) == OrdinalCounts(2, 6, 0)
    valid = np.ones((2, 3), dtype=bool)
    valid[0, 2] = False  # frame 0 keeps only pair (0,1), which is right
    assert ordinal_depth_counts(pred, gt, valid) == OrdinalCounts(1, 4, 0)
    gt_nan = gt.copy()
    gt_nan[0, 2, 2] = np.nan
    assert ordinal_depth_counts(pred, gt_nan) == OrdinalCounts(1, 4, 0)
    # A tied or non-finite prediction gives no order and is counted wrong.
    tied = _with_depths([[1.0, 1.0, 2.0]])
    assert ordinal_depth_counts(tied, gt[:1]) == OrdinalCounts(2, 3, 0)
    pred_nan = pred.copy()
    pred_nan[0, 0, 2] = np.nan
    assert ordinal_depth_counts(pred_nan, gt) == OrdinalCounts(0, 6, 0)  # (1,2) was the flipped one
    assert math.isnan(ordinal_depth_accuracy(pred[:, :1], gt[:, :1]))  # no pairs at all


def test_ordinal_invariant_to_translation_and_scale() -> None:
    gt = _skeleton(t=5, j=10, seed=3)
    rng = np.random.default_rng(33)  # not _skeleton's seed, or the noise would repeat its offsets
    pred = gt + rng.normal(scale=0.3, size=gt.shape)
    base = ordinal_depth_accuracy(pred, gt)
    assert 0.0 < base < 1.0
    assert ordinal_depth_accuracy(2.5 * pred + np.array([0.3, 0.1, 1.0]), gt) == base


# ------------------------------------------------------------------------------------------- Summaries


def test_summarise_ignores_nan() -> None:
    assert summarise(np.array([0.01, np.nan, 0.03])) == pytest.approx(0.02)
    assert math.isnan(summarise(np.array([np.nan, np.nan])))
    assert math.isnan(summarise(np.zeros(0)))
    with pytest.raises(ValueError, match="per_frame"):
        summarise(np.zeros((2, 2)))


def test_summarise_errors_in_mm() -> None:
    t, j = 6, 5
    gt = _skeleton(t=t, j=j, seed=4)
    rng = np.random.default_rng(4)
    pred = gt + rng.normal(scale=0.02, size=gt.shape)
    valid = np.ones((t, j), dtype=bool)
    valid[3] = False
    s = summarise_errors(pred, gt, valid, root=0, fps=30.0)
    assert isinstance(s, ErrorSummary)
    assert s.frames == t - 1
    assert s.mpjpe_mm == pytest.approx(1000 * np.nanmean(mpjpe(pred, gt, valid, root=0)))
    assert s.pa_mpjpe_mm == pytest.approx(1000 * np.nanmean(pa_mpjpe(pred, gt, valid)))
    assert s.accel_mm == pytest.approx(1000 * np.nanmean(acceleration_error(pred, gt, valid, root=0)))
    assert s.ordinal_depth_acc == ordinal_depth_accuracy(pred, gt, valid)
    assert s.accel_mm_per_s2 == pytest.approx(s.accel_mm * 900.0)
    no_root = summarise_errors(pred, gt, valid)  # root=None: mean alignment
    assert no_root.mpjpe_mm == pytest.approx(1000 * np.nanmean(mpjpe(pred, gt, valid, align="mean")))
    assert no_root.fps is None and no_root.accel_mm_per_s2 is None
    short = summarise_errors(pred[:2], gt[:2], root=0)
    assert math.isnan(short.accel_mm) and short.frames == 2


# ------------------------------------------------------------------------------------------- Bad input


def test_bad_input_names_the_argument() -> None:
    gt = _skeleton(t=3, j=4)
    with pytest.raises(ValueError, match="pred"):
        mpjpe(gt[..., :2], gt)
    with pytest.raises(ValueError, match="pred"):
        pa_mpjpe(gt[0], gt)
    with pytest.raises(ValueError, match="gt"):
        mpjpe(gt, gt[:, :3])
    with pytest.raises(ValueError, match="gt"):
        acceleration_error(gt, gt[:2])
    with pytest.raises(ValueError, match="valid"):
        mpjpe(gt, gt, np.ones((3, 5), dtype=bool))
    with pytest.raises(ValueError, match="valid"):
        ordinal_depth_accuracy(gt, gt, np.ones((3, 4)))  # float, not bool
    with pytest.raises(ValueError, match="align"):
        mpjpe(gt, gt, align="procrustes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="root"):
        mpjpe(gt, gt, root=4)
    with pytest.raises(ValueError, match="root"):
        acceleration_error(gt, gt, root=None)
    with pytest.raises(ValueError, match="ambiguous"):
        ordinal_depth_accuracy(gt, gt, ambiguous=-0.1)
    with pytest.raises(ValueError, match="fps"):
        summarise_errors(gt, gt, fps=0.0)
    with pytest.raises(ValueError, match="pred"):
        mpjpe([["a"]], gt)


def test_paired_difference_constant_shift_has_a_zero_width_interval() -> None:
    a = np.random.default_rng(0).uniform(50, 90, 200)
    r = paired_difference(a, a - 2.5, block=10)
    assert r.mean == pytest.approx(-2.5) and r.low == pytest.approx(-2.5) and r.high == pytest.approx(-2.5)
    assert (r.frames, r.block, r.level) == (200, 10, 0.95)


def test_paired_difference_plain_bootstrap_matches_the_normal_interval() -> None:
    """iid differences, block 1: the 95% interval is mean +- 1.96 sd / sqrt(T) to within a few per cent."""
    rng = np.random.default_rng(1)
    a = rng.normal(80, 10, 4000)
    d = rng.normal(-1.0, 3.0, 4000)
    r = paired_difference(a, a + d, block=1, draws=4000)
    half = 1.96 * d.std(ddof=1) / math.sqrt(d.size)
    assert r.mean == pytest.approx(d.mean())
    assert r.high - r.low == pytest.approx(2 * half, rel=0.06)
    assert (r.low + r.high) / 2 == pytest.approx(d.mean(), abs=0.1 * half)


def test_paired_difference_blocks_widen_the_interval_of_correlated_frames() -> None:
    """A difference that drifts slowly (correlated frames) is less certain than iid frames would say."""
    rng = np.random.default_rng(2)
    d = np.repeat(rng.normal(0.0, 3.0, 40), 25)  # 40 independent values, each held for 25 frames
    a = np.full(d.size, 70.0)
    plain = paired_difference(a, a + d, block=1, draws=3000)
    blocked = paired_difference(a, a + d, block=25, draws=3000)
    assert blocked.high - blocked.low > 2.5 * (plain.high - plain.low)


def test_paired_difference_drops_nan_frames_and_checks_its_input() -> None:
    a = np.array([1.0, np.nan, 3.0, 4.0])
    b = np.array([2.0, 5.0, np.nan, 6.0])
    r = paired_difference(a, b, block=1)
    assert r.frames == 2 and r.mean == pytest.approx(1.5)
    with pytest.raises(ValueError, match="shape"):
        paired_difference(a, b[:3])
    with pytest.raises(ValueError, match="no frame"):
        paired_difference(np.full(3, np.nan), np.ones(3))
    with pytest.raises(ValueError, match="block"):
        paired_difference(a, b, block=0)
    with pytest.raises(ValueError, match="level"):
        paired_difference(a, b, level=1.0)


def test_proportion_error_ignores_size_and_finds_a_longer_bone():
    from bundlebody.eval.metrics import proportion_error

    rng = np.random.default_rng(0)
    gt = rng.normal(size=(20, 3, 3))
    bones = (((0, 1),), ((1, 2),))
    np.testing.assert_allclose(proportion_error(2.5 * gt + 1.0, gt, bones), 0.0, atol=1e-12)  # size and place do not count
    # the same two bones, the second made exactly twice as long in every frame: shares 1/3, 2/3 vs 1/2, 1/2
    pts = np.zeros((5, 3, 3))
    pts[:, 1, 0] = 1.0
    pts[:, 2, 0] = 2.0
    longer = pts.copy()
    longer[:, 2, 0] = 3.0
    np.testing.assert_allclose(proportion_error(longer, pts, bones), [100 / 3, 100 / 3], rtol=1e-12)
    # medians over frames: one wild frame does not move them; a missing frame is skipped
    wild = longer.copy()
    wild[0, 2, 0] = 50.0
    wild[1] = np.nan
    np.testing.assert_allclose(proportion_error(wild, pts, bones), [100 / 3, 100 / 3], rtol=1e-12)
    with pytest.raises(ValueError, match="same shape"):
        proportion_error(pts[:2], pts, bones)
