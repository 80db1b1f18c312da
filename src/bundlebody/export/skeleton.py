"""The optimised skeleton of a fit, posed frame by frame in an export world, and its skinning weights.

Kinematics (``bundlebody.body.rig``): ``M_c = M_p D_c``, ``h_c = h_p + M_p (q_c - q_p)``, root
``M_0 = D_0 C`` with ``C`` = model axes -> camera axes and ``h_0`` = the root translation. In a world
``A`` (camera -> world, ``root_motion.CAMERA_TO_WORLD``) with ``E = A C`` (model axes -> world), the
rest skeleton is the reference pose drawn in world axes, bone offsets ``E (q_c - q_p)``, every rest
frame aligned to the world. A joint's world orientation ``G_c = A M_c C^T A^T`` then satisfies
``G_c = G_p L_c`` with the *local* rotations

    root:  L_0 = A D_0 A^T        (the root's camera-axes rotation, seen in the world)
    other: L_c = E D_c E^T        (the bone's model-axes rotation, seen in the world)

and ``p_c = p_p + G_p E (q_c - q_p)`` reproduces ``A h_c`` exactly. This is the BVH/glTF joint model
(offset in the parent frame, then the local rotation), so both formats carry the fit unchanged.

End sites (BVH) of leaf bones: the nearest std17 point the bone carries (an ankle, a wrist), else the
farthest reach of the rest mesh part the bone skins, along the bone's direction (the top of the head).

Skinning weights: the model's per-vertex weights on its full skeleton, each bone mapped to its nearest
optimised ancestor (the ones that never rotate move exactly with it, ``rig.fold_to_optimised``) and
summed; ``top_influences`` then keeps the largest few per vertex and renormalises.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bundlebody.body.rig import pose_rig
from bundlebody.body.rotations import rotvec_to_rotmat
from bundlebody.errors import BundleBodyError
from bundlebody.export.root_motion import camera_to_world

_MIN_END_SITE_M = 0.01


@dataclass(frozen=True)
class SkeletonMotion:
    """The optimised skeleton and its motion in one world (metres).

    Attributes:
        names: ``(B,)`` bone names (the model's own).
        parents: ``(B,)`` parent index (-1 for the root), parents first.
        offsets: ``(B, 3)`` rest offset of each bone's head from its parent's (the root's is 0).
        rest_heads: ``(B, 3)`` rest (bind) head of every bone.
        end_sites: ``{leaf bone index: (3,) offset of its end site from its head}``.
        end_site_names: ``{leaf bone index: what the end site is}``.
        local_rotations: ``(T, B, 3, 3)`` each bone's rotation relative to its parent (see module docstring).
        root_positions: ``(T, 3)`` the root bone's head.
        heads: ``(T, B, 3)`` every bone's posed head (the fit's own kinematics, for checks).
        to_world: ``(3, 3)`` camera frame -> world. model_to_world: ``(3, 3)`` model axes -> world.
        up: the world's up axis.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    rest_heads: np.ndarray
    end_sites: dict[int, np.ndarray]
    end_site_names: dict[int, str]
    local_rotations: np.ndarray
    root_positions: np.ndarray
    heads: np.ndarray
    to_world: np.ndarray
    model_to_world: np.ndarray
    up: str

    @property
    def children(self) -> list[list[int]]:
        kids: list[list[int]] = [[] for _ in self.names]
        for b, p in enumerate(self.parents):
            if p >= 0:
                kids[int(p)].append(b)
        return kids

    def depth_first(self) -> list[int]:
        """Bone indices in depth-first order from the root (the order of a BVH hierarchy)."""
        kids, order, stack = self.children, [], [0]
        while stack:
            b = stack.pop()
            order.append(b)
            stack.extend(reversed(kids[b]))
        return order


def check_body(clip, body) -> None:
    """The body model must be the one the clip was fitted with (bones and shape size)."""
    bones = tuple(body.optimised_bones)
    if clip.bone_names != bones:
        raise BundleBodyError(
            f"the fit's bones {list(clip.bone_names)[:4]}... do not match the body model {body.name!r} "
            f"({len(bones)} bones {list(bones)[:4]}...)",
            where=str(clip.path),
        )
    if clip.shape.shape != (body.shape_dim,):
        raise BundleBodyError(
            f"the fit's shape has {clip.shape.shape[0]} parameters, the body model {body.name!r} has {body.shape_dim}",
            where=str(clip.path),
        )


def optimised_indices(body) -> list[int]:
    return [list(body.bone_names).index(b) for b in body.optimised_bones]


def rest_mesh(body, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(V, 3)`` camera-frame vertices of the reference (zero) pose, root head at the origin, and ``(F, 3)`` faces."""
    B = len(body.optimised_bones)
    with torch.no_grad():
        out = body.forward(torch.as_tensor(shape, dtype=body.dtype), torch.zeros(1, B, 3, dtype=body.dtype))
    return out.vertices[0].double().numpy(), np.asarray(out.faces.cpu().numpy(), dtype=np.int64)


def _full_skinning(body) -> tuple[np.ndarray, np.ndarray]:
    """``(V, n)`` full-skeleton bone indices and weights of every vertex, whatever the model stores."""
    anny = getattr(body, "_anny", None)
    if anny is not None and hasattr(anny, "vertex_bone_weights"):
        return anny.vertex_bone_indices.long().numpy(), anny.vertex_bone_weights.double().numpy()
    dense = getattr(body, "_weights", None)
    if dense is not None:  # SMPL family: (V, J) dense
        w = dense.double().numpy()
        idx = np.broadcast_to(np.arange(w.shape[1]), w.shape)
        return idx, w
    raise BundleBodyError(f"body model {getattr(body, 'name', '?')!r} exposes no skinning weights")


def folded_vertex_weights(body) -> np.ndarray:
    """``(V, B)`` skinning weight of every vertex on every optimised bone (rows sum to 1)."""
    parents = list(body.bone_parents)
    optimised = optimised_indices(body)
    slot = {bone: i for i, bone in enumerate(optimised)}
    owner: list[int] = []
    for bone, parent in enumerate(parents):
        owner.append(bone if bone in slot else owner[parent])
    slot_of = np.array([slot[o] for o in owner])
    idx, w = _full_skinning(body)
    V = idx.shape[0]
    out = np.zeros((V, len(optimised)))
    np.add.at(out, (np.repeat(np.arange(V), idx.shape[1]), slot_of[idx].reshape(-1)), w.reshape(-1))
    return out / out.sum(1, keepdims=True)


def top_influences(weights: np.ndarray, count: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The ``count`` largest weights per vertex, renormalised: ``(V, count)`` indices and float32 weights.

    Slots without influence get weight 0 and joint index 0 (glTF practice: the validator flags zero-weight
    slots that name another joint; a duplicate index with zero weight is allowed). The float32 weights are corrected so that each row, added slot by slot in float32, sums to exactly 1.
    """
    order = np.argsort(-weights, axis=1, kind="stable")[:, :count]
    top = np.take_along_axis(weights, order, 1)
    top = np.where(top > 1e-7, top, 0.0)
    top = top / top.sum(1, keepdims=True)
    order = np.where(top > 0, order, 0)
    w32 = top.astype(np.float32)
    # The last weight in use takes what the others leave, in float32 added slot by slot as a reader adds them:
    # that partial sum s lies in [0.5, 1] (the larger weights come first), so 1 - s is exact (Sterbenz) and
    # s + (1 - s) rounds to exactly 1.
    rows = np.arange(w32.shape[0])
    last = (w32 > 0).sum(1) - 1
    partial = np.zeros(w32.shape[0], dtype=np.float32)
    for k in range(w32.shape[1]):
        partial = np.where(k < last, partial + w32[:, k], partial)
    rest = np.float32(1.0) - partial
    w32[rows, last] = np.where(rest >= 0, rest, w32[rows, last])
    return order.astype(np.int64), w32


def skeleton_motion(clip, body, up: str = "y") -> SkeletonMotion:
    """The clip's motion on the optimised skeleton in the ``up`` world (see the module docstring)."""
    check_body(clip, body)
    A = camera_to_world(up)
    shape = torch.as_tensor(clip.shape, dtype=torch.float64)
    rig = body.keypoint_rig(shape, "std17", shape_derivatives=False).to(torch.float64)
    C = rig.model_to_camera.numpy()
    E = A @ C
    parents = rig.parents.numpy().astype(np.int64)
    q = rig.heads.numpy()
    q = q - q[0]  # the root's head is the skeleton's origin (as in ``forward``: the root head sits at the translation)
    pose = torch.as_tensor(clip.pose, dtype=torch.float64)
    translation = torch.as_tensor(clip.root_translation, dtype=torch.float64)
    posed = pose_rig(rig, pose, translation)
    D = rotvec_to_rotmat(pose).numpy()
    local = np.einsum("ij,tbjk,lk->tbil", E, D, E)
    local[:, 0] = A @ D[:, 0] @ A.T
    offsets = (q - q[np.maximum(parents, 0)]) @ E.T  # the root's offset is 0
    names = tuple(body.optimised_bones)
    end_sites, end_names = _end_sites(body, rig, clip.shape, parents, q, E)
    return SkeletonMotion(
        names=names,
        parents=parents,
        offsets=offsets,
        rest_heads=q @ E.T,
        end_sites=end_sites,
        end_site_names=end_names,
        local_rotations=local,
        root_positions=clip.root_translation @ A.T,
        heads=posed.heads.numpy() @ A.T,
        to_world=A,
        model_to_world=E,
        up=up,
    )


def _end_sites(body, rig, shape, parents, q, E) -> tuple[dict[int, np.ndarray], dict[int, str]]:
    B = len(parents)
    leaves = [b for b in range(B) if b not in set(parents.tolist())]
    weights, offsets = rig.weights.numpy(), rig.offsets.numpy()  # (K, B), (K, B, 3) model axes
    owner = weights.argmax(1)
    sites: dict[int, np.ndarray] = {}
    names: dict[int, str] = {}
    need_mesh = []
    for leaf in leaves:
        cands = [(float(np.linalg.norm(offsets[k, leaf])), k) for k in range(len(owner))
                 if owner[k] == leaf and weights[k, leaf] > 0.999]  # fmt: skip
        cands = [c for c in cands if c[0] > _MIN_END_SITE_M]
        if cands:
            k = min(cands)[1]
            sites[leaf] = offsets[k, leaf] @ E.T
            names[leaf] = rig.names[k]
        else:
            need_mesh.append(leaf)
    if need_mesh:
        C = rig.model_to_camera.numpy()
        vertices, _ = rest_mesh(body, shape)
        vertices = vertices @ C  # camera -> model axes (C^T v, row form)
        w = folded_vertex_weights(body)
        for leaf in need_mesh:
            p = int(parents[leaf])
            direction = q[leaf] - (q[p] if p >= 0 else q[leaf] - np.array([0.0, 0.0, 1.0]))
            direction = direction / max(np.linalg.norm(direction), 1e-9)
            mine = w[:, leaf] > 0.5
            reach = float(((vertices[mine] - q[leaf]) @ direction).max()) if mine.any() else 0.0
            reach = max(reach, 0.05)
            sites[leaf] = (reach * direction) @ E.T
            names[leaf] = "mesh tip"
    return sites, names
