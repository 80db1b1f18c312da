"""Learned keypoint conventions (body/conventions.py): the fit recovers known offsets, the moved rig keeps exact Jacobians."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bundlebody.body.conventions import KeypointConvention, apply_convention, convention_bones, fit_convention
from bundlebody.body.model import STD17_FLIP
from bundlebody.body.rig import pose_rig, rig_jacobians, rig_keypoints
from bundlebody.errors import BundleBodyError


@pytest.fixture(scope="module")
def rig(anny64):
    return anny64.keypoint_rig(torch.full((anny64.shape_dim,), 0.3, dtype=torch.float64), "std17").to(torch.float64)


def _poses(T: int, B: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    pose = 0.4 * torch.randn(T, B, 3, generator=g, dtype=torch.float64)
    translation = torch.randn(T, 3, generator=g, dtype=torch.float64) * 0.2 + torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64)
    return pose, translation


def _symmetric_offsets(bones: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    offsets = rng.normal(scale=0.03, size=(bones.shape[0], 2, 3))
    mirror = np.diag([-1.0, 1.0, 1.0])
    for k, partner in enumerate(STD17_FLIP):
        if partner < k:
            offsets[k] = offsets[partner] @ mirror.T
    offsets[bones < 0] = 0.0
    return offsets


def test_fit_recovers_the_offsets_that_made_the_targets(rig):
    bones = convention_bones(rig)
    truth = KeypointConvention("synthetic", "std17", bones, _symmetric_offsets(bones, 1))
    moved = apply_convention(rig, truth)
    samples = []
    for seed in (0, 1):
        pose, translation = _poses(40, rig.bone_count, seed)
        orientations = pose_rig(rig, pose, translation).orientations.numpy()
        samples.append((orientations, rig_keypoints(rig, pose, translation).numpy(), rig_keypoints(moved, pose, translation).numpy()))
    fitted = fit_convention("synthetic", "std17", bones, samples, STD17_FLIP, ridge=1e-12)
    np.testing.assert_allclose(fitted.offsets, truth.offsets, atol=1e-8)
    assert fitted.frames == 80
    # a frame with a missing target is skipped, not fitted as zero
    samples[0][2][3, 5] = np.nan
    again = fit_convention("synthetic", "std17", bones, samples, STD17_FLIP, ridge=1e-12)
    np.testing.assert_allclose(again.offsets, truth.offsets, atol=1e-8)
    assert again.frames == 79


def test_moved_rig_has_exact_jacobians(rig):
    bones = convention_bones(rig)
    moved = apply_convention(rig, KeypointConvention("synthetic", "std17", bones, _symmetric_offsets(bones, 2)))
    pose, translation = _poses(3, rig.bone_count, 3)
    jac = rig_jacobians(moved, pose, translation)
    numeric = torch.autograd.functional.jacobian(lambda p: rig_keypoints(moved, p, translation), pose)  # (T, K, 3, T, B, 3)
    own = torch.stack([numeric[t, :, :, t] for t in range(3)])
    torch.testing.assert_close(jac.d_pose, own, atol=1e-10, rtol=0)
    # the offsets are constant: the shape derivatives are the rig's own
    assert moved.d_offsets is rig.d_offsets and moved.d_heads is rig.d_heads
    # and the keypoints moved by exactly M_own o1 + M_parent o2
    M = pose_rig(rig, pose, translation).orientations
    expected = rig_keypoints(rig, pose, translation).clone()
    for k, (bk, ok) in enumerate(zip(bones, moved.offsets - rig.offsets)):
        for b in bk[bk >= 0]:
            expected[:, k] += M[:, b] @ ok[b]
    torch.testing.assert_close(jac.keypoints, expected, atol=1e-12, rtol=0)


def test_a_convention_for_another_rig_is_refused(rig):
    bones = convention_bones(rig)
    wrong = bones.copy()
    wrong[2, 0] = (wrong[2, 0] + 1) % rig.bone_count
    with pytest.raises(BundleBodyError, match="another body model"):
        apply_convention(rig, KeypointConvention("x", "std17", wrong, np.zeros((17, 2, 3))))
    with pytest.raises(BundleBodyError, match="another body model"):
        apply_convention(rig, KeypointConvention("x", "std17", bones[:16], np.zeros((16, 2, 3))))
    with pytest.raises(BundleBodyError, match="non-finite"):
        KeypointConvention("x", "std17", bones, np.full((17, 2, 3), np.nan))
    with pytest.raises(BundleBodyError, match="permutation"):
        fit_convention("x", "std17", bones, [], (0,) * 17)
