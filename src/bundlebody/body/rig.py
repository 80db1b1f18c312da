"""The fast keypoint path: keypoints and their analytic Jacobians without skinning the mesh.

Derivation (one frame). Linear blend skinning moves each rest vertex ``v`` by ``sum_c w_vc T_c``, with
``T_c = W_c P_c^-1`` (posed bone pose times inverse rest pose). A keypoint regressed as
``x_k = sum_v A_kv v`` is therefore ``x_k = sum_c W_c (P_c^-1 applied to p_kc, c_kc)`` where
``c_kc = sum_v A_kv w_vc`` and ``p_kc = sum_v A_kv w_vc v_rest``. Writing each bone's posed pose as
orientation ``M_c`` (reference axes -> camera axes) and head ``h_c``, this is
``x_k = sum_c c_kc h_c + M_c r_kc`` with shape-dependent offsets ``r_kc``. The forward kinematics in
world-aligned local axes ("local-ref", like SMPL) are ``M_c = M_p D_c`` and
``h_c = h_p + M_p (q_c - q_p)`` (``q``: reference heads, ``D_c``: the bone's rotation), and for the
root ``M_0 = D_0 C`` (``C``: model axes -> camera axes), ``h_0 = translation``.

Jacobian: perturbing bone ``a``'s rotation vector by ``d`` rotates its whole subtree about ``h_a`` by
the camera-frame vector ``omega = G_a J_r(theta_a) d`` with ``G_a = M_p D_a`` (``G_0 = D_0``), hence
``dx_k / dtheta_a = [omega] x (Y_ka - C_ka h_a)`` where ``Y_ka`` and ``C_ka`` sum ``c h + M r`` and
``c`` over the subtree of ``a``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import torch

from bundlebody.body.model import KeypointRig
from bundlebody.body.rotations import rotvec_to_rotmat, so3_right_jacobian


@dataclass(frozen=True)
class LbsRigInputs:
    """A model's full skeleton as the fast path needs it, for one shape (differentiable tensors).

    Attributes:
        parents: parent index of each of the model's F bones (-1 for the root), parents first.
        reference_heads: ``(F, 3)`` bone heads of the zero pose, model axes, metres.
        point_weights: ``(K, F)`` ``c_kc``: keypoint k's total skinning weight on bone c.
        point_offsets: ``(K, F, 3)`` ``r_kc``: keypoint k's weighted offset in bone c's reference frame, m.
    """

    parents: Sequence[int]
    reference_heads: torch.Tensor
    point_weights: torch.Tensor
    point_offsets: torch.Tensor


def fold_to_optimised(
    inputs: LbsRigInputs, optimised: Sequence[int]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Fold every non-optimised bone into its nearest optimised ancestor (exact: it keeps its reference orientation).

    The fold is linear in ``(reference_heads, point_offsets)`` for fixed weights, so those two may carry
    leading batch dimensions (``(..., F, 3)`` and ``(..., K, F, 3)``): shape derivatives fold the same way.

    Args:
        inputs: the full-skeleton rig inputs.
        optimised: indices (into the full skeleton) of the optimised bones; ``optimised[0]`` must be the root.

    Returns:
        ``parents (B,)`` int64, ``heads (..., B, 3)``, ``weights (K, B)``, ``offsets (..., K, B, 3)``.
    """
    parents = list(inputs.parents)
    if parents[optimised[0]] != -1:
        raise ValueError("the first optimised bone must be the root")
    slot = {bone: i for i, bone in enumerate(optimised)}
    owner: list[int] = []  # nearest optimised ancestor-or-self of every full bone
    for bone, parent in enumerate(parents):
        if parent >= bone and parent != -1:
            raise ValueError("bones must be ordered parents first")
        owner.append(bone if bone in slot else owner[parent])
    q = inputs.reference_heads
    owner_t = torch.tensor(owner, dtype=torch.long)
    # r_ka += r_kc + c_kc (q_c - q_a) for every bone c owned by a.
    lever = q - q[..., owner_t, :]  # (..., F, 3)
    contrib = inputs.point_offsets + inputs.point_weights[..., None] * lever[..., None, :, :]
    slot_of = torch.tensor([slot[o] for o in owner], dtype=torch.long)
    K, B = inputs.point_weights.shape[0], len(optimised)
    weights = inputs.point_weights.new_zeros(K, B).index_add(1, slot_of, inputs.point_weights)
    offsets = contrib.new_zeros(*contrib.shape[:-2], B, 3).index_add(-2, slot_of, contrib)
    reduced_parents = torch.tensor(
        [-1 if parents[b] == -1 else slot[owner[parents[b]]] for b in optimised], dtype=torch.long
    )
    return reduced_parents, q[..., list(optimised), :], weights, offsets


RigInputsWithTangents = Callable[[torch.Tensor], tuple[LbsRigInputs, torch.Tensor, torch.Tensor]]
"""``shape (S,)`` -> (rig inputs, ``d reference_heads / d shape (S, F, 3)``, ``d point_offsets / d shape
(S, K, F, 3)``): a model's own closed-form shape derivatives of its rig inputs (weights don't depend on shape)."""


def build_keypoint_rig(
    rig_inputs: Callable[[torch.Tensor], LbsRigInputs],
    shape: torch.Tensor,
    optimised: Sequence[int],
    model_to_camera: torch.Tensor,
    names: tuple[str, ...],
    shape_derivatives: bool = True,
    differentiable: bool = False,
    with_tangents: RigInputsWithTangents | None = None,
) -> KeypointRig:
    """Evaluate a model's rig inputs at ``shape (S,)``, fold them, and (optionally) differentiate by the shape.

    The shape derivatives come from ``with_tangents`` when the model has them in closed form, else from
    forward-mode autodiff through ``rig_inputs``; either way only the small per-(keypoint, bone) tensors
    are touched, never the mesh. With ``differentiable=True`` the rig's tensors instead keep their
    autograd graph back to ``shape`` (for autograd-based solvers and tests).
    """
    if differentiable:
        parents, heads, weights, offsets = fold_to_optimised(rig_inputs(shape), optimised)
        return KeypointRig(parents, heads, weights, offsets, model_to_camera.to(heads.dtype), None, None, names)

    if not shape_derivatives:
        with torch.no_grad():
            parents, heads, weights, offsets = fold_to_optimised(rig_inputs(shape), optimised)
        d_heads = d_offsets = None
    elif with_tangents is not None:
        with torch.no_grad():
            inputs, dq, dr = with_tangents(shape)
            parents, heads, weights, offsets = fold_to_optimised(inputs, optimised)
            tangents = LbsRigInputs(inputs.parents, dq, inputs.point_weights, dr)
            _, d_heads, _, d_offsets = fold_to_optimised(tangents, optimised)  # (S, B, 3), (S, K, B, 3)
        d_heads, d_offsets = d_heads.permute(1, 2, 0), d_offsets.permute(1, 2, 3, 0)
    else:

        def folded(s: torch.Tensor):
            parents, heads, weights, offsets = fold_to_optimised(rig_inputs(s), optimised)
            return (heads, offsets), (parents, heads, weights, offsets)

        # One forward-mode pass gives the values (as aux) and the Jacobians by the shape.
        (d_heads, d_offsets), (parents, heads, weights, offsets) = torch.func.jacfwd(folded, has_aux=True)(shape)
    return KeypointRig(
        parents=parents,
        heads=heads.detach(),
        weights=weights.detach(),
        offsets=offsets.detach(),
        model_to_camera=model_to_camera.to(heads.dtype),
        d_heads=None if d_heads is None else d_heads.detach(),
        d_offsets=None if d_offsets is None else d_offsets.detach(),
        names=names,
    )


@dataclass(frozen=True)
class RigPose:
    """Posed bones of T frames (camera frame).

    Attributes:
        rotations: ``(T, B, 3, 3)`` each bone's own rotation ``D`` (from its rotation vector).
        orientations: ``(T, B, 3, 3)`` ``M``: model axes -> camera axes, per bone.
        pre_orientations: ``(T, B, 3, 3)`` ``G = M_parent D`` (``D_0`` for the root): the frame of the
            bone's rotation vector, so that ``omega = G J_r d``.
        heads: ``(T, B, 3)`` posed bone heads, metres.
    """

    rotations: torch.Tensor
    orientations: torch.Tensor
    pre_orientations: torch.Tensor
    heads: torch.Tensor


def depth_levels(parents) -> list[torch.Tensor]:
    """Bones grouped by depth in the tree (parents first), so the kinematic chain takes one batched product per
    level; ``parents`` a sequence or tensor of parent indices (-1 for the root)."""
    depth: list[int] = []
    for p in (parents.tolist() if isinstance(parents, torch.Tensor) else list(parents)):
        depth.append(0 if p < 0 else depth[p] + 1)
    return [torch.tensor([b for b, d in enumerate(depth) if d == lv]) for lv in range(max(depth) + 1)]


def forward_kinematics(
    rotations: torch.Tensor,
    heads: torch.Tensor,
    parents,
    model_to_camera: torch.Tensor,
    translation: torch.Tensor | None = None,
    levels: list[torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The one forward kinematics of every body model and of training, in world-aligned local axes ("local-ref").

    ``M_0 = D_0 C``, ``h_0 = translation`` (0 if None); ``G_c = M_p D_c = M_c``, ``h_c = h_p + M_p (q_c - q_p)``.

    Args:
        rotations: ``(T, B, 3, 3)`` each bone's rotation ``D``.
        heads: ``(B, 3)`` or ``(T, B, 3)`` the bones' reference heads ``q``, model axes, m.
        parents: parent index of each bone (-1 for the root), parents first.
        model_to_camera: ``(3, 3)`` ``C``.
        translation: ``(T, 3)`` the root's head, m.
        levels: :func:`depth_levels` of ``parents`` (computed when None).

    Returns:
        ``orientations M (T, B, 3, 3)`` (model -> camera axes), ``pre_orientations G (T, B, 3, 3)`` (``D_0`` for
        the root, else ``M_p D_c``), ``heads h (T, B, 3)`` camera frame, m.
    """
    T, B = rotations.shape[:2]
    parents_t = torch.as_tensor(parents, dtype=torch.long) if not isinstance(parents, torch.Tensor) else parents
    levels = depth_levels(parents_t) if levels is None else levels
    q = heads.to(rotations.dtype)
    M = rotations.new_empty(T, B, 3, 3)
    G = torch.empty_like(M)
    H = rotations.new_empty(T, B, 3)
    G[:, 0] = rotations[:, 0]
    M[:, 0] = rotations[:, 0] @ model_to_camera.to(rotations.dtype)
    H[:, 0] = 0.0 if translation is None else translation.to(rotations.dtype)
    for bones in levels[1:]:
        par = parents_t[bones]
        Mp = M[:, par]
        G[:, bones] = Mp @ rotations[:, bones]
        M[:, bones] = G[:, bones]
        H[:, bones] = H[:, par] + (Mp @ (q[..., bones, :] - q[..., par, :])[..., None]).squeeze(-1)
    return M, G, H


def pose_rig(rig: KeypointRig, pose: torch.Tensor, translation: torch.Tensor | None = None) -> RigPose:
    """Forward kinematics of the rig: ``pose (T, B, 3)`` axis-angle, ``translation (T, 3)`` m -> RigPose."""
    D = rotvec_to_rotmat(pose)
    M, G, H = forward_kinematics(D, rig.heads, rig.parents, rig.model_to_camera, translation)
    return RigPose(rotations=D, orientations=M, pre_orientations=G, heads=H)


def rig_keypoints(rig: KeypointRig, pose: torch.Tensor, translation: torch.Tensor | None = None) -> torch.Tensor:
    """Keypoints ``(T, K, 3)`` camera frame, metres, for ``pose (T, B, 3)`` (differentiable, no mesh)."""
    posed = pose_rig(rig, pose, translation)
    return _keypoints_from_pose(rig, posed)


def _keypoints_from_pose(rig: KeypointRig, posed: RigPose) -> torch.Tensor:
    w = rig.weights.to(posed.heads.dtype)
    r = rig.offsets.to(posed.heads.dtype)
    return torch.einsum("kb,tbx->tkx", w, posed.heads) + torch.einsum("tbxy,kby->tkx", posed.orientations, r)


@dataclass(frozen=True)
class RigJacobians:
    """Keypoints and their derivatives for T frames.

    Attributes:
        keypoints: ``(T, K, 3)`` camera frame, metres.
        d_pose: ``(T, K, 3, B, 3)`` d keypoint / d rotation vector of each optimised bone.
        d_translation: ``(K, 3, 3)`` d keypoint / d translation (the same every frame).
        d_shape: ``(T, K, 3, S)`` d keypoint / d unconstrained shape, or None if the rig has no shape derivatives.
        posed: the forward kinematics they came from.
    """

    keypoints: torch.Tensor
    d_pose: torch.Tensor
    d_translation: torch.Tensor
    d_shape: torch.Tensor | None
    posed: RigPose


def _levi_civita(dtype: torch.dtype) -> torch.Tensor:
    """``(3, 3, 3)`` eps_{imn}: (a x b)_i = eps_{imn} a_m b_n."""
    eps = torch.zeros(3, 3, 3, dtype=dtype)
    eps[0, 1, 2] = eps[1, 2, 0] = eps[2, 0, 1] = 1.0
    eps[0, 2, 1] = eps[2, 1, 0] = eps[1, 0, 2] = -1.0
    return eps


def subtree_matrix(parents: torch.Tensor) -> torch.Tensor:
    """``(B, B)`` with ``[a, b] = 1`` when bone b is in the subtree of bone a (itself included)."""
    B = parents.shape[0]
    S = torch.eye(B)
    for b in range(B):
        p = int(parents[b])
        while p >= 0:
            S[p, b] = 1.0
            p = int(parents[p])
    return S


def rig_jacobians(
    rig: KeypointRig, pose: torch.Tensor, translation: torch.Tensor | None = None, subtree: torch.Tensor | None = None
) -> RigJacobians:
    """Keypoints and analytic Jacobians by pose, translation and shape (see the module docstring)."""
    dtype = pose.dtype
    posed = pose_rig(rig, pose, translation)
    w = rig.weights.to(dtype)
    r = rig.offsets.to(dtype)
    S = (subtree_matrix(rig.parents) if subtree is None else subtree).to(dtype)
    own = w.T[None, :, :, None] * posed.heads[:, :, None, :]  # (T, B, K, 3): c_kb h_b
    own = own + torch.einsum("tbxy,kby->tbkx", posed.orientations, r)
    keypoints = own.sum(1)  # (T, K, 3)
    Y = torch.einsum("ab,tbkx->takx", S, own)  # subtree sums (T, B, K, 3)
    Csum = S @ w.T  # (B, K)
    lever = Y - Csum[None, :, :, None] * posed.heads[:, :, None, :]  # (T, B, K, 3)
    axes = posed.pre_orientations @ so3_right_jacobian(pose)  # (T, B, 3, 3): column j = omega_j
    # d x_k / d theta_{a,j} = omega_{a,j} x lever_{a,k} = sum_n lever_n A_{n, :, j} with A_{n,i,j} =
    # eps_{imn} omega_{j,m}: one batched product over (frame, bone), then the (T, K, 3, B, j) layout.
    A = torch.einsum("imn,tbmj->tbnij", _levi_civita(dtype), axes)  # (T, B, 3, 3, 3)
    T, B, K = lever.shape[:3]
    d_pose = torch.bmm(lever.reshape(T * B, K, 3), A.reshape(T * B, 3, 9)).reshape(T, B, K, 3, 3).permute(0, 2, 3, 1, 4)
    eye = torch.eye(3, dtype=dtype)
    d_translation = w.sum(1)[:, None, None] * eye
    d_shape = None
    if rig.d_heads is not None:
        d_shape = _shape_jacobian(rig, posed, dtype)
    return RigJacobians(keypoints=keypoints, d_pose=d_pose, d_translation=d_translation, d_shape=d_shape, posed=posed)


def _shape_jacobian(rig: KeypointRig, posed: RigPose, dtype: torch.dtype) -> torch.Tensor:
    """``(T, K, 3, S)``: ``dh_c = dh_p + M_p (dq_c - dq_p)``, ``dx_k = sum_b c_kb dh_b + M_b dr_kb``."""
    assert rig.d_heads is not None and rig.d_offsets is not None
    dq = rig.d_heads.to(dtype)  # (B, 3, S)
    dr = rig.d_offsets.to(dtype)  # (K, B, 3, S)
    T, B = posed.heads.shape[:2]
    S = dq.shape[-1]
    dH = torch.zeros(T, B, 3, S, dtype=dtype)
    parents = rig.parents
    for bones in depth_levels(parents)[1:]:
        par = parents[bones]
        dH[:, bones] = dH[:, par] + posed.orientations[:, par] @ (dq[bones] - dq[par])[None]
    w = rig.weights.to(dtype)
    return torch.einsum("kb,tbxs->tkxs", w, dH) + torch.einsum("tbxy,kbys->tkxs", posed.orientations, dr)
