"""Biovision BVH reader: HIERARCHY (ROOT/JOINT/End Site, OFFSET, CHANNELS in any order) and MOTION.

Kinematics (the usual BVH reading, as in bvh11, Blender and MotionBuilder): a joint's transform
relative to its parent is ``T(OFFSET) . C_1 . C_2 ... C_n`` with the channels ``C_i`` in the order
they are listed (``Zrotation Yrotation Xrotation`` is ``Rz Ry Rx``; a position channel translates
along its parent-frame axis at that point of the chain). Angles are degrees. Joint positions are
the joint origins, plus one ``<parent>_end`` joint per End Site, in file order.

Units: BVH has no unit field. ``scale`` (metres per file unit) wins, then ``unit`` (one of ``UNITS``),
else the unit is *detected*: the one that makes the rest skeleton's largest extent (stature or arm
span) closest to 1.7 m. The CMU BVH releases by B. Hahne (``cmu_bvh11``) come out as ``"cmu"``
(1 unit = 1/0.45 inch, the ASF units of the CMU database). Detection cannot tell a 1 m child in
inches from an adult in CMU units: pass ``unit`` when you know it.

std17: by joint names, for the three skeleton families of the corpus (``STD17_MAPS``); another
skeleton gets ``std17=None`` unless a ``std17_map`` is passed.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Mapping

import numpy as np

from bundlebody.body.model import STD17_NAMES
from bundlebody.errors import BundleBodyError
from bundlebody.motion.types import Motion, Y_UP_TO_Z_UP, axis_rotation, rotmat_to_quat, std17_from_joints

UNITS: dict[str, float] = {
    "m": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "inch": 0.0254,
    "cmu": 0.0254 / 0.45,
}
"""Metres per file unit of the units ``read_bvh`` knows (``"cmu"``: CMU/Vicon ASF length 0.45)."""

_TYPICAL_STATURE_M = 1.7


# std17 name -> joint name. neck_base is the base of the neck (end of the ASF thorax), head the skull
# base (end of the ASF upperneck); both match the corpus npz files joint for joint.
STD17_MAPS: dict[str, dict[str, str]] = {
    # B. Hahne's 3dsMax-friendly CMU release (bvh11 131_0x): LeftShoulder is the shoulder joint.
    "cmu_3dsmax": {
        "pelvis": "Hips",
        "l_hip": "LeftHip", "l_knee": "LeftKnee", "l_ankle": "LeftAnkle", "l_toe": "LeftToe",
        "r_hip": "RightHip", "r_knee": "RightKnee", "r_ankle": "RightAnkle", "r_toe": "RightToe",
        "neck_base": "lowerneck", "head": "Head",
        "l_shoulder": "LeftShoulder", "l_elbow": "LeftElbow", "l_wrist": "LeftWrist",
        "r_shoulder": "RightShoulder", "r_elbow": "RightElbow", "r_wrist": "RightWrist",
    },
    # MotionBuilder naming (Hahne's MotionBuilder-friendly CMU release, Mixamo-like): LeftShoulder is
    # the clavicle and LeftArm the shoulder joint.
    "motionbuilder": {
        "pelvis": "Hips",
        "l_hip": "LeftUpLeg", "l_knee": "LeftLeg", "l_ankle": "LeftFoot", "l_toe": "LeftToeBase",
        "r_hip": "RightUpLeg", "r_knee": "RightLeg", "r_ankle": "RightFoot", "r_toe": "RightToeBase",
        "neck_base": "Neck", "head": "Head",
        "l_shoulder": "LeftArm", "l_elbow": "LeftForeArm", "l_wrist": "LeftHand",
        "r_shoulder": "RightArm", "r_elbow": "RightForeArm", "r_wrist": "RightHand",
    },
    # DAZ/Poser naming (Hahne's Daz-friendly CMU release, corpus cmu_daz_retargeted): no toe joint, the
    # foot's End Site stands in for it.
    "daz": {
        "pelvis": "hip",
        "l_hip": "lThigh", "l_knee": "lShin", "l_ankle": "lFoot", "l_toe": "lFoot_end",
        "r_hip": "rThigh", "r_knee": "rShin", "r_ankle": "rFoot", "r_toe": "rFoot_end",
        "neck_base": "neck", "head": "head",
        "l_shoulder": "lShldr", "l_elbow": "lForeArm", "l_wrist": "lHand",
        "r_shoulder": "rShldr", "r_elbow": "rForeArm", "r_wrist": "rHand",
    },
}  # fmt: skip
"""Known BVH skeleton families: ``{family: {std17 name: joint name}}``; the first whose joints all exist wins."""

_CHANNELS = {
    "xposition": ("t", 0), "yposition": ("t", 1), "zposition": ("t", 2),
    "xrotation": ("r", "x"), "yrotation": ("r", "y"), "zrotation": ("r", "z"),
}  # fmt: skip


class _Tokens:
    """Whitespace tokens of the HIERARCHY part with their line numbers."""

    def __init__(self, lines: list[str], where: str) -> None:
        self.items: list[tuple[str, int]] = []
        self.where = where
        self.motion_line: int | None = None
        for i, line in enumerate(lines):
            words = line.replace("{", " { ").replace("}", " } ").split()
            if words and words[0].upper() == "MOTION":
                self.motion_line = i
                break
            self.items.extend((w, i + 1) for w in words)
        self.pos = 0
        self.last_line = len(lines)

    def error(self, message: str, line: int | None = None) -> BundleBodyError:
        if line is None:
            line = self.items[self.pos][1] if self.pos < len(self.items) else self.last_line
        return BundleBodyError(message, where=f"{self.where}:{line}")

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            raise self.error(f"file ends inside HIERARCHY (expected {what})")
        tok = self.items[self.pos]
        self.pos += 1
        return tok

    def expect(self, word: str) -> int:
        tok, line = self.next(repr(word))
        if tok.upper() != word.upper():
            raise self.error(f"expected {word!r}, got {tok!r}", line)
        return line

    def number(self, what: str) -> float:
        tok, line = self.next(what)
        try:
            return float(tok)
        except ValueError:
            raise self.error(f"expected a number ({what}), got {tok!r}", line) from None

    def peek(self) -> str | None:
        return self.items[self.pos][0] if self.pos < len(self.items) else None


def _parse_hierarchy(tok: _Tokens):
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[tuple[str, object]]] = []
    is_end: list[bool] = []

    def joint(parent: int, name: str, end: bool) -> None:
        idx = len(names)
        names.append(name)
        parents.append(parent)
        is_end.append(end)
        channels.append([])
        offsets.append([0.0, 0.0, 0.0])
        opened = tok.expect("{")
        seen_offset = False
        while True:
            word, line = tok.next("OFFSET, CHANNELS, JOINT, End Site or '}'")
            key = word.upper()
            if key == "}":
                break
            if key == "OFFSET":
                offsets[idx] = [tok.number("OFFSET x"), tok.number("OFFSET y"), tok.number("OFFSET z")]
                seen_offset = True
            elif key == "CHANNELS" and not end:
                n_tok, n_line = tok.next("channel count")
                try:
                    n = int(n_tok)
                except ValueError:
                    raise tok.error(f"expected a channel count, got {n_tok!r}", n_line) from None
                for _ in range(n):
                    ch, ch_line = tok.next("channel name")
                    if ch.lower() not in _CHANNELS:
                        raise tok.error(f"unknown channel {ch!r} of joint {name!r}", ch_line)
                    channels[idx].append(_CHANNELS[ch.lower()])
            elif key == "JOINT" and not end:
                child, _ = tok.next("joint name")
                joint(idx, child, False)
            elif key == "END" and not end:
                tok.expect("Site")
                joint(idx, f"{name}_end", True)
            else:
                raise tok.error(f"unexpected {word!r} in joint {name!r}", line)
        if not seen_offset:
            raise tok.error(f"joint {name!r} has no OFFSET", opened)

    tok.expect("HIERARCHY")
    while tok.peek() is not None:
        word, line = tok.next("ROOT")
        if word.upper() != "ROOT":
            raise tok.error(f"expected ROOT, got {word!r}", line)
        root, _ = tok.next("root name")
        joint(-1, root, False)
    if not names:  # where a ROOT was expected: the MOTION line, or the file's end
        raise tok.error("HIERARCHY has no ROOT", None if tok.motion_line is None else tok.motion_line + 1)
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise tok.error(f"duplicate joint names {dup}", 1)
    return names, np.array(parents, dtype=np.int64), np.array(offsets, dtype=np.float64), channels, is_end


def _header_value(line: str, key: str, where: str, lineno: int) -> str:
    head, sep, value = line.partition(":")
    if not sep or " ".join(head.split()).lower() != key.lower() or not value.strip():
        raise BundleBodyError(f"expected '{key}: <value>', got {line.strip()!r}", where=f"{where}:{lineno}")
    return value.strip()


def _detect_unit(offsets: np.ndarray, parents: np.ndarray) -> str:
    rest = np.zeros_like(offsets)
    for j, p in enumerate(parents):
        rest[j] = offsets[j] + (rest[p] if p >= 0 else 0.0)
    extent = float(np.max(rest.max(axis=0) - rest.min(axis=0)))
    if extent <= 0:
        return "m"
    return min(UNITS, key=lambda u: abs(math.log(extent * UNITS[u] / _TYPICAL_STATURE_M)))


def _fps_from_frame_time(frame_time: float) -> float:
    fps = 1.0 / frame_time
    return float(round(fps)) if abs(fps - round(fps)) < 5e-4 * fps else fps


def read_bvh(
    path: str | Path,
    *,
    scale: float | None = None,
    unit: str | None = None,
    max_frames: int | None = None,
    std17_map: Mapping[str, str] | None = None,
    name: str | None = None,
    subject: str = "",
) -> Motion:
    """Read a BVH file into a Z-up ``Motion`` (joints, local rotations, std17 for known skeletons).

    Args:
        path: the ``.bvh`` file.
        scale: metres per file unit; overrides ``unit``.
        unit: one of ``UNITS`` (``"m"``, ``"cm"``, ``"mm"``, ``"inch"``, ``"cmu"``); None = detect.
        max_frames: read only the first ``max_frames`` frames (the rest of the file is not parsed).
        std17_map: ``{std17 name: joint name}`` for a skeleton not in ``STD17_MAPS``.
        name: sequence id (default: the file stem); subject: subject id.

    Raises:
        BundleBodyError: naming the file and line on a malformed or truncated file.
    """
    path = Path(path)
    where = str(path)
    try:
        text = path.read_text(encoding="latin-1")
    except OSError as exc:
        raise BundleBodyError(f"cannot read file ({exc.strerror or exc})", where=where) from None
    lines = text.splitlines()
    tok = _Tokens(lines, where)
    names, parents, offsets, channels, is_end = _parse_hierarchy(tok)
    if tok.motion_line is None:
        raise BundleBodyError("no MOTION section (file truncated?)", where=f"{where}:{len(lines)}")

    # ----------------------------------------------------------------------------- MOTION header
    i = tok.motion_line + 1
    header: list[tuple[str, int]] = []
    while i < len(lines) and len(header) < 2:
        if lines[i].strip():
            header.append((lines[i], i + 1))
        i += 1
    if len(header) < 2:
        raise BundleBodyError("file ends inside the MOTION header", where=f"{where}:{len(lines)}")
    try:
        n_frames = int(_header_value(header[0][0], "Frames", where, header[0][1]))
    except ValueError:
        raise BundleBodyError(f"bad frame count {header[0][0].strip()!r}", where=f"{where}:{header[0][1]}") from None
    try:
        frame_time = float(_header_value(header[1][0], "Frame Time", where, header[1][1]))
    except ValueError:
        raise BundleBodyError(f"bad frame time {header[1][0].strip()!r}", where=f"{where}:{header[1][1]}") from None
    if n_frames < 1 or not frame_time > 0:
        raise BundleBodyError(
            f"need Frames >= 1 and Frame Time > 0, got {n_frames} and {frame_time}", where=f"{where}:{header[0][1]}"
        )

    n_channels = sum(len(c) for c in channels)
    want = n_frames if max_frames is None else max(1, min(n_frames, int(max_frames)))
    values = np.empty((want, n_channels))
    got = 0
    while got < want and i < len(lines):
        line = lines[i]
        i += 1
        if not line.strip():
            continue
        words = line.split()
        if len(words) != n_channels:
            raise BundleBodyError(f"frame {got + 1} has {len(words)} values, expected {n_channels}", where=f"{where}:{i}")
        try:
            values[got] = [float(w) for w in words]
        except ValueError:
            bad = next(w for w in words if not _is_float(w))
            raise BundleBodyError(f"frame {got + 1}: {bad!r} is not a number", where=f"{where}:{i}") from None
        got += 1
    if got < want:
        raise BundleBodyError(f"file ends after {got} of {n_frames} frames (truncated?)", where=f"{where}:{len(lines)}")
    if max_frames is None and any(line.strip() for line in lines[i:]):
        extra = sum(1 for line in lines[i:] if line.strip())
        warnings.warn(f"{where}: {extra} lines after the {n_frames} declared frames were ignored", stacklevel=2)
    if not np.all(np.isfinite(values)):
        bad_frame = int(np.flatnonzero(~np.all(np.isfinite(values), axis=1))[0])
        raise BundleBodyError(f"frame {bad_frame + 1} holds a non-finite value", where=where)

    # ---------------------------------------------------------------------------------- units
    if scale is not None:
        metres_per_unit, unit_name, detected = float(scale), "custom", False
        if not metres_per_unit > 0:
            raise BundleBodyError(f"scale must be positive, got {scale}", where=where)
    elif unit is not None:
        if unit not in UNITS:
            raise BundleBodyError(f"unknown unit {unit!r}; known: {sorted(UNITS)}", where=where)
        metres_per_unit, unit_name, detected = UNITS[unit], unit, False
    else:
        unit_name = _detect_unit(offsets, parents)
        metres_per_unit, detected = UNITS[unit_name], True

    # ------------------------------------------------------------------ forward kinematics (file axes)
    F, J = want, len(names)
    local_R = np.broadcast_to(np.eye(3), (F, J, 3, 3)).copy()
    local_t = np.broadcast_to(offsets, (F, J, 3)).copy()
    col = 0
    for j in range(J):
        R = local_R[:, j]
        t = local_t[:, j]
        for kind, axis in channels[j]:
            v = values[:, col]
            col += 1
            if kind == "t":
                step = np.zeros((F, 3))
                step[:, axis] = v
                t = t + np.einsum("fij,fj->fi", R, step)
            else:
                R = R @ axis_rotation(axis, np.deg2rad(v))
        local_R[:, j] = R
        local_t[:, j] = t
    glob_R = np.empty_like(local_R)
    pos = np.empty((F, J, 3))
    for j, p in enumerate(parents):
        if p < 0:
            glob_R[:, j] = local_R[:, j]
            pos[:, j] = local_t[:, j]
        else:
            glob_R[:, j] = glob_R[:, p] @ local_R[:, j]
            pos[:, j] = pos[:, p] + np.einsum("fij,fj->fi", glob_R[:, p], local_t[:, j])

    # ------------------------------------------------------------- metres, Z-up, rotations, std17
    A = Y_UP_TO_Z_UP
    joints = (pos * metres_per_unit) @ A.T
    rot = rotmat_to_quat(A @ local_R @ A.T)
    names_t = tuple(names)
    family = None
    mapping: dict[str, str] | None = None
    if std17_map is not None:
        unknown = sorted(set(std17_map) - set(STD17_NAMES))
        missing = sorted(set(std17_map.values()) - set(names))
        if unknown or missing:
            raise BundleBodyError(f"std17_map: unknown std17 names {unknown}, unknown joints {missing}", where=where)
        mapping, family = dict(std17_map), "custom"
    else:
        for fam, m in STD17_MAPS.items():
            if all(n in names_t for n in m.values()):
                mapping, family = m, fam
                break
    std17 = std17_from_joints(joints, names_t, mapping) if mapping is not None else None

    meta = {
        "path": where,
        "format": "bvh",
        "unit": unit_name,
        "unit_detected": detected,
        "metres_per_unit": metres_per_unit,
        "frame_time": frame_time,
        "frames_in_file": n_frames,
        "offsets": _readonly((offsets * metres_per_unit) @ A.T),
        "is_end_site": tuple(is_end),
        "channels": tuple(
            tuple(("XYZ"[a] + "position") if k == "t" else (str(a).upper() + "rotation") for k, a in chs) for chs in channels
        ),
        "fk_convention": "bvh: pos[j] = pos[parent] + G[parent] @ offset[j] (+ position channels), G[j] = G[parent] @ L[j]",
        "std17_family": family,
        "std17_map": mapping,
    }
    return Motion(
        joints=joints,
        fps=_fps_from_frame_time(frame_time),
        joint_names=names_t,
        parents=parents,
        local_rotations=rot,
        std17=std17,
        source="bvh",
        name=name if name is not None else path.stem,
        subject=subject,
        metadata=meta,
    )


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _is_float(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True
