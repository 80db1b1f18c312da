"""bundlebody.body.rig on a small synthetic skeleton (the Anny/SMPL tests cover the real models): folding the
non-optimised bones is exact against the unfolded skeleton, linear and batchable; subtree_matrix and
depth_levels by hand; build_keypoint_rig's three routes to the shape derivatives agree; and rig_jacobians'
d_shape and d_translation against finite differences and by hand."""

from __future__ import annotations

import pytest
import torch

from bundlebody.body.model import KeypointRig
from bundlebody.body.rig import (
    LbsRigInputs,
    build_keypoint_rig,
    depth_levels,
    fold_to_optimised,
    forward_kinematics,
    rig_jacobians,
    rig_keypoints,
    subtree_matrix,
)
from bundlebody.body.rotations import rotvec_to_rotmat

F64 = torch.float64
# Full skeleton of 7 bones; 1, 3 and 6 are not optimised (3 folds into 2, 1 and 6 into the root).
PARENTS = [-1, 0, 1, 2, 0, 4, 1]
OPTIMISED = [0, 2, 4, 5]
K, S = 5, 3
C = rotvec_to_rotmat(torch.tensor([0.2, -2.9, 0.4], dtype=F64))  # model -> camera axes


def _inputs(seed: int = 0) -> LbsRigInputs:
    g = torch.Generator().manual_seed(seed)
    weights = torch.rand(K, len(PARENTS), generator=g, dtype=F64)
    return LbsRigInputs(
        PARENTS,
        torch.randn(len(PARENTS), 3, generator=g, dtype=F64),
        weights / weights.sum(1, keepdim=True),
        0.1 * torch.randn(K, len(PARENTS), 3, generator=g, dtype=F64),
    )


def _rig(inputs: LbsRigInputs, optimised=OPTIMISED) -> KeypointRig:
    parents, heads, weights, offsets = fold_to_optimised(inputs, optimised)
    return KeypointRig(parents, heads, weights, offsets, C, None, None, tuple(f"k{k}" for k in range(K)))


def _unfolded_keypoints(inputs: LbsRigInputs, pose: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """x_k = sum_c w_kc h_c + M_c r_kc over every bone of the full skeleton, the non-optimised ones unrotated."""
    T = pose.shape[0]
    D = torch.eye(3, dtype=F64).expand(T, len(PARENTS), 3, 3).clone()
    D[:, OPTIMISED] = rotvec_to_rotmat(pose)
    M, _, H = forward_kinematics(D, inputs.reference_heads, PARENTS, C, translation)
    return torch.einsum("kc,tcx->tkx", inputs.point_weights, H) + torch.einsum("tcxy,kcy->tkx", M, inputs.point_offsets)


# ------------------------------------------------------------------------------------------ fold


def test_the_fold_is_exact_against_the_unfolded_skeleton():
    inputs = _inputs()
    g = torch.Generator().manual_seed(1)
    pose = torch.randn(4, len(OPTIMISED), 3, generator=g, dtype=F64)
    translation = torch.randn(4, 3, generator=g, dtype=F64)
    rig = _rig(inputs)
    assert rig.parents.tolist() == [-1, 0, 0, 2] and rig.bone_count == 4
    torch.testing.assert_close(rig.heads, inputs.reference_heads[OPTIMISED], rtol=0, atol=0)
    # each optimised bone collects the weights of the bones it owns: 0 <- {0, 1, 6}, 2 <- {2, 3}, 4, 5
    w = inputs.point_weights
    torch.testing.assert_close(rig.weights, torch.stack([w[:, 0] + w[:, 1] + w[:, 6], w[:, 2] + w[:, 3], w[:, 4], w[:, 5]], 1))
    torch.testing.assert_close(rig.weights.sum(1), torch.ones(K, dtype=F64))
    fast = rig_keypoints(rig, pose, translation)
    torch.testing.assert_close(fast, _unfolded_keypoints(inputs, pose, translation), rtol=0, atol=1e-12)


def test_folding_nothing_leaves_the_skeleton_as_it_is():
    inputs = _inputs(2)
    parents, heads, weights, offsets = fold_to_optimised(inputs, list(range(len(PARENTS))))
    assert parents.tolist() == PARENTS
    for a, b in ((heads, inputs.reference_heads), (weights, inputs.point_weights), (offsets, inputs.point_offsets)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_the_fold_is_linear_and_folds_leading_batch_dimensions_slice_by_slice():
    a, b = _inputs(3), _inputs(4)
    w = a.point_weights  # the fold is linear in (heads, offsets) for fixed weights
    batch = LbsRigInputs(PARENTS, torch.stack([a.reference_heads, b.reference_heads]), w,
                         torch.stack([a.point_offsets, b.point_offsets]))  # fmt: skip
    _, heads, weights, offsets = fold_to_optimised(batch, OPTIMISED)
    assert heads.shape == (2, 4, 3) and offsets.shape == (2, K, 4, 3)
    for i, one in enumerate((a, b)):
        _, h, _, r = fold_to_optimised(LbsRigInputs(PARENTS, one.reference_heads, w, one.point_offsets), OPTIMISED)
        torch.testing.assert_close(heads[i], h, rtol=0, atol=0)
        torch.testing.assert_close(offsets[i], r, rtol=0, atol=1e-15)
    mix = LbsRigInputs(PARENTS, 2 * a.reference_heads - 3 * b.reference_heads, w, 2 * a.point_offsets - 3 * b.point_offsets)
    _, _, _, r_mix = fold_to_optimised(mix, OPTIMISED)
    torch.testing.assert_close(r_mix, 2 * offsets[0] - 3 * offsets[1], rtol=0, atol=1e-13)


def test_the_fold_refuses_a_non_root_first_bone_and_children_before_parents():
    with pytest.raises(ValueError, match="root"):
        fold_to_optimised(_inputs(), [2, 0, 4])
    bad = _inputs()
    unordered = LbsRigInputs([-1, 2, 0], bad.reference_heads[:3], bad.point_weights[:, :3], bad.point_offsets[:, :3])
    with pytest.raises(ValueError, match="parents first"):
        fold_to_optimised(unordered, [0, 2])


# ------------------------------------------------------------------------------ tree helpers


def test_subtree_matrix_by_hand():
    S_ = subtree_matrix(torch.tensor([-1, 0, 1, 1, 0, 4]))
    expected = torch.tensor([
        [1, 1, 1, 1, 1, 1],
        [0, 1, 1, 1, 0, 0],
        [0, 0, 1, 0, 0, 0],
        [0, 0, 0, 1, 0, 0],
        [0, 0, 0, 0, 1, 1],
        [0, 0, 0, 0, 0, 1],
    ], dtype=S_.dtype)  # fmt: skip
    torch.testing.assert_close(S_, expected, rtol=0, atol=0)
    torch.testing.assert_close(subtree_matrix(torch.tensor([-1])), torch.ones(1, 1), rtol=0, atol=0)


def test_depth_levels_of_a_chain_a_star_and_a_tensor():
    assert [lv.tolist() for lv in depth_levels([-1, 0, 1, 2])] == [[0], [1], [2], [3]]
    assert [lv.tolist() for lv in depth_levels([-1, 0, 0, 0])] == [[0], [1, 2, 3]]
    as_list = [lv.tolist() for lv in depth_levels(PARENTS)]
    assert as_list == [[0], [1, 4], [2, 5, 6], [3]]
    assert [lv.tolist() for lv in depth_levels(torch.tensor(PARENTS))] == as_list


# ------------------------------------------------------------------------- shape derivatives

_G = torch.Generator().manual_seed(7)
_A = torch.randn(S, len(PARENTS), 3, generator=_G, dtype=F64)
_B = torch.randn(S, K, len(PARENTS), 3, generator=_G, dtype=F64)
_BASE = _inputs(5)


def _shaped(shape: torch.Tensor) -> LbsRigInputs:
    """Heads and offsets that depend smoothly (non-linearly) on a 3-vector shape; weights fixed."""
    heads = _BASE.reference_heads + torch.tanh(torch.einsum("s,sfx->fx", shape, _A))
    offsets = _BASE.point_offsets + 0.1 * torch.sin(torch.einsum("s,skfx->kfx", shape, _B))
    return LbsRigInputs(PARENTS, heads, _BASE.point_weights, offsets)


def _shaped_with_tangents(shape: torch.Tensor):
    inputs = _shaped(shape)
    u = torch.einsum("s,sfx->fx", shape, _A)
    v = torch.einsum("s,skfx->kfx", shape, _B)
    dq = (1 - torch.tanh(u) ** 2)[None] * _A  # (S, F, 3)
    dr = 0.1 * torch.cos(v)[None] * _B  # (S, K, F, 3)
    return inputs, dq, dr


def _build(shape: torch.Tensor, **kwargs) -> KeypointRig:
    return build_keypoint_rig(_shaped, shape, OPTIMISED, C, tuple(f"k{k}" for k in range(K)), **kwargs)


def test_closed_form_tangents_and_forward_mode_autodiff_give_the_same_rig():
    shape = torch.tensor([0.3, -0.7, 0.2], dtype=F64)
    auto = _build(shape)
    closed = _build(shape, with_tangents=_shaped_with_tangents)
    plain = _build(shape, shape_derivatives=False)
    assert auto.d_heads.shape == (4, 3, S) and auto.d_offsets.shape == (K, 4, 3, S) and auto.shape_dim == S
    assert plain.d_heads is None and plain.shape_dim == 0
    for rig in (closed, plain):
        torch.testing.assert_close(rig.heads, auto.heads, rtol=0, atol=1e-15)
        torch.testing.assert_close(rig.offsets, auto.offsets, rtol=0, atol=1e-15)
    torch.testing.assert_close(closed.d_heads, auto.d_heads, rtol=0, atol=1e-13)
    torch.testing.assert_close(closed.d_offsets, auto.d_offsets, rtol=0, atol=1e-13)
    graph = _build(shape.clone().requires_grad_(True), differentiable=True)
    assert graph.heads.requires_grad and graph.d_heads is None


def test_rig_jacobians_d_shape_matches_central_differences_of_the_rig():
    g = torch.Generator().manual_seed(8)
    shape = torch.tensor([0.3, -0.7, 0.2], dtype=F64)
    pose = torch.randn(3, len(OPTIMISED), 3, generator=g, dtype=F64)
    translation = torch.randn(3, 3, generator=g, dtype=F64)
    jac = rig_jacobians(_build(shape), pose, translation)
    assert jac.d_shape.shape == (3, K, 3, S)
    h = 1e-6
    for s in range(S):
        e = torch.zeros(S, dtype=F64)
        e[s] = h
        plus = rig_keypoints(_build(shape + e, shape_derivatives=False), pose, translation)
        minus = rig_keypoints(_build(shape - e, shape_derivatives=False), pose, translation)
        torch.testing.assert_close(jac.d_shape[..., s], (plus - minus) / (2 * h), rtol=0, atol=1e-8)
    assert rig_jacobians(_build(shape, shape_derivatives=False), pose, translation).d_shape is None


def test_rig_jacobians_translation_block_the_given_subtree_and_the_keypoints():
    inputs = _inputs(9)
    scaled = LbsRigInputs(PARENTS, inputs.reference_heads, 2.0 * inputs.point_weights, inputs.point_offsets)
    rig = _rig(scaled)  # rows of weights summing to 2: every keypoint moves twice as far as the root
    g = torch.Generator().manual_seed(10)
    pose = torch.randn(2, len(OPTIMISED), 3, generator=g, dtype=F64)
    translation = torch.randn(2, 3, generator=g, dtype=F64)
    jac = rig_jacobians(rig, pose, translation)
    torch.testing.assert_close(jac.d_translation, 2.0 * torch.eye(3, dtype=F64).expand(K, 3, 3), rtol=0, atol=1e-14)
    torch.testing.assert_close(jac.keypoints, rig_keypoints(rig, pose, translation), rtol=0, atol=1e-13)
    given = rig_jacobians(rig, pose, translation, subtree=subtree_matrix(rig.parents))
    torch.testing.assert_close(given.d_pose, jac.d_pose, rtol=0, atol=0)
    # a wrong subtree (every bone alone) changes the parent bones' columns: the argument is used
    alone = rig_jacobians(rig, pose, translation, subtree=torch.eye(rig.bone_count))
    assert (alone.d_pose[..., 0, :] - jac.d_pose[..., 0, :]).abs().max() > 1e-3
    torch.testing.assert_close(alone.d_pose[..., 3, :], jac.d_pose[..., 3, :], rtol=0, atol=1e-14)  # bone 3 is a leaf
