"""The one in-memory motion type, ``Motion``, and the axis convention every reader converts to.

**World axes.** bundlebody's body model (Anny) is Z up, facing -Y, +X = the subject's left. Mocap
files (BVH, ASF/AMC, the shared npz corpus) are Y up; CMU and HDM05 subjects face +Z at rest with +X
on their left. Every reader converts **once, at the reader edge**, with the right-handed rotation
``Y_UP_TO_Z_UP`` (+90 degrees about +X, determinant +1, not a mirror)::

    (x, y, z)_file  ->  (x, -z, y)_world        file +Y (up) -> +Z, file +Z (forward) -> -Y

so a CMU/HDM05 subject at rest ends up upright along +Z, facing -Y, left on +X: Anny's own rest frame.

**Rotations.** ``local_rotations`` are expressed in the same Z-up axes: a file's local rotation
matrix ``L`` becomes ``A L A^T`` (``A = Y_UP_TO_Z_UP``), i.e. the quaternion's vector part is rotated
by ``A`` and its scalar part kept. With ``metadata["offsets"]`` (Z-up, metres) forward kinematics
in these axes reproduces ``joints`` (see ``metadata["fk_convention"]``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from bundlebody.body.model import STD17_NAMES
from bundlebody.errors import BundleBodyError

Y_UP_TO_Z_UP: np.ndarray = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""``(3, 3)`` rotation by +90 degrees about +X: Y-up file coordinates -> bundlebody's Z-up world."""
Y_UP_TO_Z_UP.setflags(write=False)

GLITCH_SPEED_MPS = 20.0
"""A std17 joint moving faster than this between two frames marks both frames as glitches (corpus rule)."""

MAX_RESAMPLE_BYTES = 2 * 2**30
"""The most memory :meth:`Motion.resample` may allocate (its outputs and temporaries); a rate that would need more
(a hostile ``--fps 1e9``) is refused before anything is allocated."""


def y_up_to_z_up(points: np.ndarray) -> np.ndarray:
    """``(..., 3)`` Y-up points or vectors -> the same in the Z-up world: ``(x, y, z) -> (x, -z, y)``."""
    return np.asarray(points) @ Y_UP_TO_Z_UP.T


def quat_y_up_to_z_up(quat_xyzw: np.ndarray) -> np.ndarray:
    """``(..., 4)`` rotations about Y-up axes -> the same rotations about the Z-up axes (``A q A^-1``).

    Conjugating a rotation by ``A`` rotates its axis by ``A``: the vector part is mapped like a point,
    the scalar part is unchanged.
    """
    q = np.asarray(quat_xyzw)
    return np.concatenate([y_up_to_z_up(q[..., :3]), q[..., 3:]], axis=-1)


def glitch_mask_from_std17(std17: np.ndarray, fps: float, max_speed: float = GLITCH_SPEED_MPS) -> np.ndarray:
    """``(F, 17, 3)`` metres -> ``(F,)`` bool: frames next to a jump faster than ``max_speed`` m/s.

    The shared corpus's rule: a jump between frames ``i`` and ``i + 1`` of any (non-NaN) std17 joint
    marks both frames.
    """
    std17 = np.asarray(std17, dtype=np.float64)
    mask = np.zeros(len(std17), dtype=bool)
    if len(std17) < 2:
        return mask
    step = np.linalg.norm(np.diff(std17, axis=0), axis=-1) * float(fps)  # (F-1, 17) m/s
    jump = np.any(np.nan_to_num(step, nan=0.0) > max_speed, axis=-1)
    mask[:-1] |= jump
    mask[1:] |= jump
    return mask


# ----------------------------------------------------------------------------------- rotation helpers
# Shared by the BVH and ASF/AMC readers. Column-vector convention: R @ v rotates v.


def axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    """``axis`` in "xyz" and ``(...)`` angles in radians -> ``(..., 3, 3)`` right-handed rotations."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    o, i = np.zeros_like(angle), np.ones_like(angle)
    if axis == "x":
        rows = (i, o, o, o, c, -s, o, s, c)
    elif axis == "y":
        rows = (c, o, s, o, i, o, -s, o, c)
    elif axis == "z":
        rows = (c, -s, o, s, c, o, o, o, i)
    else:  # pragma: no cover - callers validate
        raise ValueError(f"axis must be x, y or z, got {axis!r}")
    return np.stack(rows, axis=-1).reshape(*angle.shape, 3, 3)


def rotmat_to_quat(rotmat: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` -> ``(..., 4)`` xyzw unit quaternions with ``w >= 0`` (bundlebody.body.rotations)."""
    import torch

    from bundlebody.body.rotations import rotmat_to_quat_xyzw

    r = np.asarray(rotmat, dtype=np.float64)
    if r.size == 0:
        return np.zeros((*r.shape[:-2], 4))
    return rotmat_to_quat_xyzw(torch.from_numpy(np.ascontiguousarray(r))).numpy()


def _slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation of ``(..., 4)`` unit quaternions, ``t`` broadcast over the leading dims."""
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot).clip(max=1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    small = sin < 1e-6
    safe = np.where(small, 1.0, sin)
    w0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(small, t, np.sin(t * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _readonly(a: np.ndarray | None) -> np.ndarray | None:
    if a is not None:
        a.setflags(write=False)
    return a


# ---------------------------------------------------------------------------------------------- Motion


@dataclass(frozen=True, eq=False)
class Motion:
    """One motion-capture sequence in bundlebody's Z-up world (see the module docstring for the axes).

    Arrays are numpy, made read-only; every helper returns a new ``Motion``.

    Attributes:
        joints: ``(F, J, 3)`` float64 joint positions, metres, Z-up world, root translation kept (the
            capture's floor and origin, rotated with ``Y_UP_TO_Z_UP``). For BVH the joint origins
            plus one ``<parent>_end`` joint per End Site; for ASF/AMC the distal end of every bone
            (``root`` = the pelvis); for the npz corpus whatever its ``joints3d`` holds.
        fps: frames per second (> 0).
        joint_names: the J joint names.
        parents: ``(J,)`` int64, parent index of each joint, -1 for a root; every parent comes before
            its children (all -1 for keypoint-only data such as AIST++).
        local_rotations: ``(F, J, 4)`` float64 unit quaternions ``[x, y, z, w]``, each joint's rotation
            relative to its parent, column-vector convention, expressed in the Z-up axes (file
            rotation ``L`` -> ``A L A^T``); identity for End Sites; None when the source has none.
        std17: ``(F, 17, 3)`` float64, metres, Z-up: the corpus's common joint set in ``STD17_NAMES``
            order (pelvis, hips, knees, ankles, toes, neck_base, head = skull base, shoulders, elbows,
            wrists); NaN where a joint is missing; None when the skeleton's names are not known.
        glitch_mask: ``(F,)`` bool, True on frames next to a jump faster than 20 m/s of any std17
            joint (conversion glitches: mask them). All False when there is no std17.
        source: where the data came from: a corpus source name (``"cmu_bvh11"``) or the reader
            (``"bvh"``, ``"asf_amc"``).
        name: the sequence id (a trial such as ``"131_01"``, else the file stem).
        subject: the subject id, ``""`` if unknown.
        metadata: everything else (units, licence, description, file path, rest offsets, ...).
    """

    joints: np.ndarray
    fps: float
    joint_names: tuple[str, ...]
    parents: np.ndarray
    local_rotations: np.ndarray | None = None
    std17: np.ndarray | None = None
    glitch_mask: np.ndarray | None = None
    source: str = ""
    name: str = ""
    subject: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = self.name or None
        joints = np.array(self.joints, dtype=np.float64)
        if joints.ndim != 3 or joints.shape[-1] != 3:
            raise BundleBodyError(f"joints must be (F, J, 3), got {joints.shape}", where=where)
        F, J, _ = joints.shape
        if F < 1 or J < 1:
            raise BundleBodyError(f"a motion needs at least one frame and one joint, got {joints.shape}", where=where)
        fps = float(self.fps)
        if not np.isfinite(fps) or fps <= 0:
            raise BundleBodyError(f"fps must be positive, got {self.fps}", where=where)
        names = tuple(str(n) for n in self.joint_names)
        if len(names) != J:
            raise BundleBodyError(f"{len(names)} joint names for {J} joints", where=where)
        parents = np.array(self.parents, dtype=np.int64).reshape(-1)
        if parents.shape != (J,):
            raise BundleBodyError(f"parents must be ({J},), got {parents.shape}", where=where)
        if np.any((parents < -1) | (parents >= np.arange(J))):
            raise BundleBodyError("every parent must be -1 or come before its child", where=where)
        rot = None
        if self.local_rotations is not None:
            rot = np.array(self.local_rotations, dtype=np.float64)
            if rot.shape != (F, J, 4):
                raise BundleBodyError(f"local_rotations must be {(F, J, 4)}, got {rot.shape}", where=where)
        std = None
        if self.std17 is not None:
            std = np.array(self.std17, dtype=np.float64)
            if std.shape != (F, len(STD17_NAMES), 3):
                raise BundleBodyError(f"std17 must be {(F, len(STD17_NAMES), 3)}, got {std.shape}", where=where)
        if self.glitch_mask is None:
            mask = glitch_mask_from_std17(std, fps) if std is not None else np.zeros(F, dtype=bool)
        else:
            mask = np.array(self.glitch_mask, dtype=bool).reshape(-1)
            if mask.shape != (F,):
                raise BundleBodyError(f"glitch_mask must be ({F},), got {mask.shape}", where=where)
        for key, value in (
            ("joints", _readonly(joints)),
            ("fps", fps),
            ("joint_names", names),
            ("parents", _readonly(parents)),
            ("local_rotations", _readonly(rot)),
            ("std17", _readonly(std)),
            ("glitch_mask", _readonly(mask)),
            ("source", str(self.source)),
            ("name", str(self.name)),
            ("subject", str(self.subject)),
            ("metadata", dict(self.metadata)),
        ):
            object.__setattr__(self, key, value)

    # ------------------------------------------------------------------------------------ properties
    @property
    def num_frames(self) -> int:
        return int(self.joints.shape[0])

    @property
    def num_joints(self) -> int:
        return int(self.joints.shape[1])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.num_frames - 1) / self.fps

    @property
    def std17_names(self) -> tuple[str, ...]:
        return STD17_NAMES

    def joint_index(self, name: str) -> int:
        """Index of the joint called ``name`` (BundleBodyError if there is none)."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise BundleBodyError(f"no joint named {name!r}", where=self.name or None) from None

    def __repr__(self) -> str:
        return (
            f"Motion(name={self.name!r}, source={self.source!r}, frames={self.num_frames}, joints={self.num_joints}, "
            f"fps={self.fps:g}, rotations={self.local_rotations is not None}, std17={self.std17 is not None})"
        )

    # --------------------------------------------------------------------------------------- helpers
    def _replace(self, **changes: Any) -> Motion:
        fields = dict(
            joints=self.joints,
            fps=self.fps,
            joint_names=self.joint_names,
            parents=self.parents,
            local_rotations=self.local_rotations,
            std17=self.std17,
            glitch_mask=self.glitch_mask,
            source=self.source,
            name=self.name,
            subject=self.subject,
            metadata=self.metadata,
        )
        fields.update(changes)
        return Motion(**fields)

    def frames(self, start: int | None = None, stop: int | None = None) -> Motion:
        """Frames ``start:stop`` (Python slice rules, negative indices allowed) as a new Motion."""
        sl = slice(start, stop)
        if len(range(*sl.indices(self.num_frames))) == 0:
            raise BundleBodyError(f"frames({start}, {stop}) of {self.num_frames} frames is empty", where=self.name or None)
        return self._replace(
            joints=self.joints[sl],
            local_rotations=None if self.local_rotations is None else self.local_rotations[sl],
            std17=None if self.std17 is None else self.std17[sl],
            glitch_mask=self.glitch_mask[sl],
        )

    def resample(self, fps: float) -> Motion:
        """The motion at ``fps`` frames per second, starting at the same first frame.

        An integer ratio ``self.fps / fps`` (120 -> 30, 120 -> 10) picks every ratio-th frame, so no
        sample is invented. Any other ratio (including upsampling) interpolates linearly between the
        two nearest frames (positions) or by slerp (rotations). Output frame ``k`` sits at time
        ``k / fps``; the last one is the latest not after the last input frame. A new frame is a glitch
        when any input glitch frame lies closer to it than one output (or input, if finer) step.
        """
        fps = float(fps)
        if not np.isfinite(fps) or fps <= 0:
            raise BundleBodyError(f"resample fps must be positive, got {fps}", where=self.name or None)
        if fps == self.fps:
            return self
        ratio = self.fps / fps  # input frames per output frame
        F = self.num_frames
        n_out = int(np.floor((F - 1) / ratio + 1e-9)) + 1
        g = np.flatnonzero(self.glitch_mask)
        per_frame = sum(0 if a is None else a[0].nbytes for a in (self.joints, self.std17, self.local_rotations))
        needed = n_out * (4 * per_frame + 16 * g.size)  # the outputs, interpolation temporaries, the glitch distances
        if needed > MAX_RESAMPLE_BYTES:
            raise BundleBodyError(f"resampling {F} frames at {self.fps:g} fps to {fps:g} fps makes {n_out:,} frames "
                                  f"(~{needed / 2**30:.0f} GiB, over {MAX_RESAMPLE_BYTES / 2**30:.0f} GiB)", where=self.name or None)  # fmt: skip
        pos = np.arange(n_out) * ratio  # fractional input frame of each output frame
        window = max(ratio, 1.0)
        mask = np.zeros(n_out, dtype=bool)
        if g.size:
            mask = np.any(np.abs(pos[:, None] - g[None, :]) < window - 1e-9, axis=1)
        integer = abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1
        if integer:
            idx = np.arange(n_out) * int(round(ratio))
            joints = self.joints[idx]
            std = None if self.std17 is None else self.std17[idx]
            rot = None if self.local_rotations is None else self.local_rotations[idx]
        else:
            i0 = np.minimum(np.floor(pos + 1e-9).astype(np.int64), F - 1)
            i1 = np.minimum(i0 + 1, F - 1)
            t = (pos - i0).clip(0.0, 1.0)
            tj = t[:, None, None]
            joints = (1 - tj) * self.joints[i0] + tj * self.joints[i1]
            std = None if self.std17 is None else (1 - tj) * self.std17[i0] + tj * self.std17[i1]
            rot = None
            if self.local_rotations is not None:
                rot = _slerp(self.local_rotations[i0], self.local_rotations[i1], tj)
        meta = dict(self.metadata)
        meta["resampled_from_fps"] = self.metadata.get("resampled_from_fps", self.fps)
        return self._replace(joints=joints, fps=fps, local_rotations=rot, std17=std, glitch_mask=mask, metadata=meta)


def std17_from_joints(
    joints: np.ndarray, joint_names: Sequence[str], mapping: dict[str, str]
) -> np.ndarray:
    """``(F, J, 3)`` joints + ``{std17 name: joint name}`` -> ``(F, 17, 3)`` (NaN for unmapped names)."""
    index = {n: i for i, n in enumerate(joint_names)}
    out = np.full((joints.shape[0], len(STD17_NAMES), 3), np.nan)
    for k, std_name in enumerate(STD17_NAMES):
        jn = mapping.get(std_name)
        if jn is not None:
            out[:, k] = joints[:, index[jn]]
    return out
