"""Learned keypoint definitions: where another skeleton puts each keypoint, relative to a body model's own.

A mocap source's "knee" or "shoulder" is not the body model's bone head: its skeleton has its own bone
lengths and joint centres (CMU's generic skeleton, a marker set's shoulder). A :class:`KeypointConvention`
moves each keypoint of a model's keypoint set by two constant offsets, one in the frame of the bone that
carries the keypoint and one in that bone's parent's frame (reference axes, metres), so the moved point rides
with the body: ``x'_k = x_k + M_own o_k1 + M_parent o_k2``. That is a rig like any other
(:func:`apply_convention`), with the same analytic Jacobians. The offsets are fitted by linear least squares
on posed training bodies and the other skeleton's joints (:func:`fit_convention`); left/right keypoints
share one offset mirrored in x (model +X = the subject's left).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import torch

from bundlebody.body.model import KeypointRig
from bundlebody.errors import BundleBodyError

MIRROR_X = np.diag([-1.0, 1.0, 1.0])


@dataclass(frozen=True)
class KeypointConvention:
    """One skeleton's keypoint definitions relative to a body model's keypoint set.

    Attributes:
        name: what the convention is of (e.g. a mocap source, ``"cmu_convseq2seq"``).
        keypoint_set: the model's keypoint set it moves (``"std17"``).
        bones: ``(K, 2)`` int: the optimised bone that carries each keypoint and its parent (-1: none).
        offsets: ``(K, 2, 3)`` metres, each in its bone's reference frame (model axes).
        frames: how many training frames it was fitted on.
    """

    name: str
    keypoint_set: str
    bones: np.ndarray
    offsets: np.ndarray
    frames: int = 0

    def __post_init__(self) -> None:
        K = self.bones.shape[0] if self.bones.ndim == 2 else -1
        if self.bones.shape != (K, 2) or self.offsets.shape != (K, 2, 3):
            raise BundleBodyError(
                f"convention {self.name!r}: bones must be (K, 2) and offsets (K, 2, 3), got "
                f"{tuple(self.bones.shape)} and {tuple(self.offsets.shape)}", where="convention",
            )  # fmt: skip
        if not np.isfinite(self.offsets).all():
            raise BundleBodyError(f"convention {self.name!r} has non-finite offsets", where="convention")


def convention_bones(rig: KeypointRig) -> np.ndarray:
    """``(K, 2)``: each keypoint's carrying bone (its largest skinning weight) and that bone's parent (-1: root)."""
    own = rig.weights.argmax(1).numpy().astype(np.int64)
    parents = rig.parents.numpy().astype(np.int64)
    return np.stack([own, parents[own]], 1)


def apply_convention(rig: KeypointRig, convention: KeypointConvention) -> KeypointRig:
    """The rig whose keypoints follow ``convention``: its offsets added where it says (constant, so the
    shape derivatives are unchanged). Raises if the convention was fitted for a different rig."""
    bones = np.asarray(convention.bones)
    if bones.shape[0] != len(rig.names) or (bones >= rig.bone_count).any() or not np.array_equal(bones, convention_bones(rig)):
        raise BundleBodyError(
            f"convention {convention.name!r} was fitted for another body model or keypoint set "
            f"({bones.shape[0]} keypoints on bones up to {int(bones.max())}; this rig: {len(rig.names)} keypoints, "
            f"{rig.bone_count} bones)", where="convention",
        )  # fmt: skip
    offsets = rig.offsets.clone()
    add = torch.as_tensor(convention.offsets, dtype=offsets.dtype)
    for k in range(bones.shape[0]):
        for j in range(2):
            if bones[k, j] >= 0:
                offsets[k, bones[k, j]] += add[k, j]
    return replace(rig, offsets=offsets)


def _design(orientations: np.ndarray, bones: np.ndarray) -> np.ndarray:
    """``(N, 3, 6)``: the keypoint's displacement ``[M_own | M_parent] [o1; o2]`` (zero block for no parent)."""
    N = orientations.shape[0]
    blocks = [orientations[:, b] if b >= 0 else np.zeros((N, 3, 3)) for b in bones]
    return np.concatenate(blocks, -1)


def fit_convention(
    name: str,
    keypoint_set: str,
    bones: np.ndarray,
    samples: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    flip: Sequence[int],
    ridge: float = 1e-3,
) -> KeypointConvention:
    """Least-squares offsets that move a model's keypoints onto another skeleton's joints.

    Args:
        name, keypoint_set: as :class:`KeypointConvention`.
        bones: ``(K, 2)`` from :func:`convention_bones` of the rig the samples were posed with.
        samples: per sequence ``(orientations (N, B, 3, 3) model -> camera axes, keypoints (N, K, 3) the model's
            own, targets (N, K, 3) the other skeleton's)``, camera frame, metres; a frame with any non-finite
            target is skipped.
        flip: ``(K,)`` the left/right partner of each keypoint (itself on the midline): partners share one
            offset mirrored in x.
        ridge: Tikhonov weight per fitted row (an offset direction no frame observes stays 0).

    Returns:
        The convention; ``frames`` = the number of sample frames used.
    """
    bones = np.asarray(bones, dtype=np.int64)
    K = bones.shape[0]
    if len(flip) != K or sorted(int(f) for f in flip) != list(range(K)):
        raise BundleBodyError(f"flip must be a permutation of {K} keypoints, got {list(flip)}", where="convention")
    groups = [k for k in range(K) if int(flip[k]) >= k]  # one unknown 6-vector per midline joint or left/right pair
    column = {k: g for g, k in enumerate(groups)}
    mirror6 = np.kron(np.eye(2), MIRROR_X)
    P = 6 * len(groups)
    normal, rhs, rows, frames = np.zeros((P, P)), np.zeros(P), 0, 0
    for orientations, keypoints, targets in samples:
        ok = np.isfinite(targets).all((1, 2))
        M, x, X = orientations[ok], keypoints[ok], targets[ok]
        N = M.shape[0]
        D = np.zeros((N, K, 3, P))
        for k in range(K):
            partner = int(flip[k])
            g = column[min(k, partner)]
            A = _design(M, bones[k])
            D[:, k, :, 6 * g : 6 * g + 6] = A @ mirror6 if partner < k else A
        residual = X - x
        D = D.reshape(-1, P)
        normal += D.T @ D
        rhs += D.T @ residual.reshape(-1)
        rows += D.shape[0]
        frames += N
    offsets = np.zeros((K, 2, 3))
    if rows:
        solution = np.linalg.solve(normal + ridge * rows / len(groups) * np.eye(P), rhs)
        for k in range(K):
            partner = int(flip[k])
            o = solution[6 * column[min(k, partner)] :][:6]
            offsets[k] = (mirror6 @ o if partner < k else o).reshape(2, 3)
    offsets[bones < 0] = 0.0
    return KeypointConvention(name, keypoint_set, bones, offsets, frames)


__all__ = ["KeypointConvention", "apply_convention", "convention_bones", "fit_convention"]
