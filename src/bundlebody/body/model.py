"""The one body-model interface every other part of bundlebody uses.

Conventions shared by every model:

* **Pose** ``(T, B, 3)``: axis-angle (radians) of the *optimised* bones only, in the order of
  ``optimised_bones``; every other bone stays at its rest/reference orientation. Bone 0 is the root and
  its rotation is the paper's global rotation ``R``, expressed in **camera axes**; the other bones'
  rotations are local rotations expressed in the model's own world-aligned axes.
* **Camera frame** (all 3D outputs): x right, y down, z forward (away from the camera), metres. A zero
  root rotation shows the person upright, facing the camera (``model_to_camera`` maps the model's own
  axes to these).
* **Translation** ``(T, 3)`` metres, camera frame: the root bone's head position. The weak-perspective
  solver keeps it at zero (bodies are root-centred); motion retargeting uses it.
* **Shape** ``(S,)``: the solver's *unconstrained* shape coordinates, one vector per clip. Zero is the
  model's default body. ``native_shape`` maps them to the model's own parameters (Anny's phenotype
  sliders in [0, 1] through a sigmoid, so the solver never sits on a clamp; SMPL betas unchanged).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Protocol, runtime_checkable

import torch

COCO17_NAMES: tuple[str, ...] = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
)  # fmt: skip
"""COCO-17 keypoints, in COCO order and spelling."""

COCO17_FLIP: tuple[int, ...] = (0, 2, 1, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11, 14, 13, 16, 15)
"""Index of each COCO-17 keypoint's left/right mirror."""

STD17_NAMES: tuple[str, ...] = (
    "pelvis", "l_hip", "l_knee", "l_ankle", "l_toe", "r_hip", "r_knee", "r_ankle", "r_toe",
    "neck_base", "head", "l_shoulder", "l_elbow", "l_wrist", "r_shoulder", "r_elbow", "r_wrist",
)  # fmt: skip
"""The joint set of the shared mocap corpus (``std17`` in its npz files), in its order."""

STD17_FLIP: tuple[int, ...] = (0, 5, 6, 7, 8, 1, 2, 3, 4, 9, 10, 14, 15, 16, 11, 12, 13)
"""Index of each std17 joint's left/right mirror."""

LIMB12_STD17: tuple[int, ...] = (11, 12, 13, 14, 15, 16, 1, 2, 3, 5, 6, 7)
"""std17 indices of the 12 limb joints used for errors: shoulders, elbows, wrists, hips, knees, ankles."""


@dataclass(frozen=True)
class KeypointRig:
    """A keypoint set of one body shape, reduced to the optimised bones: the solver's fast path.

    Linear blend skinning is linear in the rest vertices, so every regressed keypoint is exactly
    ``x_k = sum_b weights[k, b] * head_b + M_b @ offsets[k, b]`` where ``head_b`` (camera frame, m) and
    ``M_b`` (model axes -> camera axes) are bone ``b``'s posed head and orientation. Bones that are not
    optimised are folded into their nearest optimised ancestor, which is exact because they keep their
    rest orientation.

    Attributes:
        parents: ``(B,)`` int64, index of each optimised bone's optimised parent (-1 for the root);
            parents come before children.
        heads: ``(B, 3)`` reference (zero-pose) head of each bone, model axes, metres.
        weights: ``(K, B)`` each keypoint's total skinning weight on each bone (rows sum to 1).
        offsets: ``(K, B, 3)`` weighted offsets of each keypoint in each bone's frame, model axes, metres.
        model_to_camera: ``(3, 3)`` rotation from model axes to camera axes.
        d_heads: ``(B, 3, S)`` derivative of ``heads`` by the unconstrained shape, or None.
        d_offsets: ``(K, B, 3, S)`` derivative of ``offsets`` by the unconstrained shape, or None.
        names: the K keypoint names.
    """

    parents: torch.Tensor
    heads: torch.Tensor
    weights: torch.Tensor
    offsets: torch.Tensor
    model_to_camera: torch.Tensor
    d_heads: torch.Tensor | None
    d_offsets: torch.Tensor | None
    names: tuple[str, ...]

    @property
    def bone_count(self) -> int:
        return int(self.parents.shape[0])

    @property
    def shape_dim(self) -> int:
        return 0 if self.d_heads is None else int(self.d_heads.shape[-1])

    def to(self, dtype: torch.dtype) -> "KeypointRig":
        """The same rig with every float tensor cast to ``dtype``."""
        cast = lambda t: None if t is None else t.to(dtype)  # noqa: E731
        return KeypointRig(
            parents=self.parents,
            heads=cast(self.heads),
            weights=cast(self.weights),
            offsets=cast(self.offsets),
            model_to_camera=cast(self.model_to_camera),
            d_heads=cast(self.d_heads),
            d_offsets=cast(self.d_offsets),
            names=self.names,
        )


@dataclass(frozen=True)
class BodyOutput:
    """What the full model gives for T frames.

    Attributes:
        vertices: ``(T, V, 3)`` skinned mesh, camera frame, metres.
        faces: ``(F, 3)`` int64 triangle vertex indices.
        keypoints: ``(T, K, 3)`` the requested keypoint set, camera frame, metres.
    """

    vertices: torch.Tensor
    faces: torch.Tensor
    keypoints: torch.Tensor


@runtime_checkable
class BodyModel(Protocol):
    """A parametric body model as bundlebody needs it (see the module docstring for conventions)."""

    name: str
    bone_names: tuple[str, ...]
    """All bones of the model's skeleton."""
    bone_parents: tuple[int, ...]
    """Parent index of each bone (-1 for the root)."""
    optimised_bones: tuple[str, ...]
    """The bones whose rotations the solver optimises; the first is the root."""
    shape_names: tuple[str, ...]
    """Names of the native shape parameters (S of them)."""
    native_shape_range: tuple[torch.Tensor, torch.Tensor]
    """``(S,)`` lower and upper bounds of the native shape parameters (+-inf where unbounded)."""
    keypoint_sets: Mapping[str, tuple[str, ...]]
    """Named keypoint sets, at least ``"coco17"`` (COCO_17_NAMES) and ``"std17"`` (STD17_NAMES)."""
    dtype: torch.dtype

    @property
    def shape_dim(self) -> int: ...

    def native_shape(self, shape: torch.Tensor) -> torch.Tensor:
        """``(..., S)`` unconstrained shape -> ``(..., S)`` the model's own shape parameters."""
        ...

    def shape_from_native(self, native: torch.Tensor) -> torch.Tensor:
        """Inverse of ``native_shape`` (native values are clipped just inside their range first)."""
        ...

    def forward(
        self,
        shape: torch.Tensor,
        pose: torch.Tensor,
        translation: torch.Tensor | None = None,
        keypoint_set: str = "coco17",
    ) -> BodyOutput:
        """Full model: ``shape (S,)``, ``pose (T, B, 3)``, ``translation (T, 3)`` -> mesh and keypoints.

        Differentiable in every input.
        """
        ...

    def keypoint_rig(
        self,
        shape: torch.Tensor,
        keypoint_set: str = "coco17",
        shape_derivatives: bool = True,
        differentiable: bool = False,
    ) -> KeypointRig:
        """The fast keypoint path for one shape ``(S,)`` (and its derivatives by the shape); with
        ``differentiable=True`` the rig keeps its autograd graph to ``shape`` instead."""
        ...
