"""Acclaim ASF (skeleton) + AMC (motion) reader, as written by Vicon for the CMU and HDM05 databases.

Kinematics (the Acclaim/CMU reading, as in the CMU/USC mocap player): every bone has a direction
``d`` (unit, ASF world axes), a length, and an ``axis`` that sets its local frame ``C`` (Euler angles
applied in the order of the axis letters, ``XYZ`` -> ``C = Rz Ry Rx``). The AMC values of its ``dof``
(applied in the listed order, ``rx ry rz`` -> ``M = Rz Ry Rx``) rotate it about that frame:
``L = C M C^-1``, ``G = G_parent L`` and the bone's distal end is ``end_parent + length * G d``. The
root's ``order`` gives its translation and rotation channels, its ``orientation`` (order ``axis``)
plays the role of ``C``; the translation is absolute (the ASF ``position`` is the rest value and is
not added).

Joints are the bone ends, ``root`` (the pelvis) first, in breadth-first order of ``:hierarchy``; the
local rotation of a joint is its bone's ``L`` (the corpus npz's ``local_quat_xyzw``).

Units: ``:units length`` ``l`` means one file unit is ``1/l`` inch (the CMU/Vicon convention:
``length 0.45``, 1 unit = 5.64 cm), i.e. ``scale = 0.0254 / l`` metres per unit unless ``scale`` is
passed. ``:units angle`` (deg/rad) applies to the ASF; the AMC's ``:DEGREES``/``:RADIANS`` to the
AMC (default: the ASF's). A skeleton whose rest leg (femur + tibia) is not 0.55-1.3 m long gets a
warning: the units are probably wrong. (The corpus's HDM_bk IK re-export says ``length 0.45`` but
needs ``scale = 0.0254 / 0.45**2``.)

std17 (the corpus README's ASF mapping, ``STD17_ASF``): hip = end of ``lhipjoint``, knee = end of
``lfemur``, ankle = end of ``ltibia``, toe = end of ``lfoot``, neck_base = end of ``thorax``, head =
end of ``upperneck``, shoulder = end of ``lclavicle``, elbow = end of ``lhumerus``, wrist = end of
``lradius`` (and the ``r`` bones); pelvis = ``root``.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from bundlebody.errors import BundleBodyError
from bundlebody.motion.types import Motion, Y_UP_TO_Z_UP, axis_rotation, rotmat_to_quat, std17_from_joints

STD17_ASF: dict[str, str] = {
    "pelvis": "root",
    "l_hip": "lhipjoint", "l_knee": "lfemur", "l_ankle": "ltibia", "l_toe": "lfoot",
    "r_hip": "rhipjoint", "r_knee": "rfemur", "r_ankle": "rtibia", "r_toe": "rfoot",
    "neck_base": "thorax", "head": "upperneck",
    "l_shoulder": "lclavicle", "l_elbow": "lhumerus", "l_wrist": "lradius",
    "r_shoulder": "rclavicle", "r_elbow": "rhumerus", "r_wrist": "rradius",
}  # fmt: skip
"""std17 name -> the ASF bone whose distal end it is (CMU/HDM05 bone names)."""

_INCH = 0.0254
_ROT_DOFS = ("rx", "ry", "rz")


class _Bone:
    __slots__ = ("name", "direction", "length", "axis", "axis_order", "dofs", "line")

    def __init__(self, line: int) -> None:
        self.name = ""
        self.direction = np.zeros(3)
        self.length = 0.0
        self.axis = np.zeros(3)
        self.axis_order = "xyz"
        self.dofs: list[str] = []
        self.line = line


def _read_lines(path: Path) -> list[str]:
    try:
        # Vicon/HDM05 headers hold Latin-1 paths; latin-1 decodes any byte.
        return path.read_text(encoding="latin-1").splitlines()
    except OSError as exc:
        raise BundleBodyError(f"cannot read file ({exc.strerror or exc})", where=str(path)) from None


def _floats(words: list[str], n: int, what: str, where: str) -> np.ndarray:
    if len(words) < n:
        raise BundleBodyError(f"{what}: expected {n} numbers, got {len(words)}", where=where)
    try:
        return np.array([float(w) for w in words[:n]])
    except ValueError:
        raise BundleBodyError(f"{what}: not a number in {' '.join(words[:n])!r}", where=where) from None


def _euler(angles: np.ndarray, order: str, radians: bool) -> np.ndarray:
    """``(..., 3)`` angles about x, y, z -> the rotation applying those named in ``order``, first letter first.

    ``order`` may name a subset (a bone's dofs): ``"xz"`` -> ``Rz Rx``.
    """
    ang = angles if radians else np.deg2rad(angles)
    R = np.broadcast_to(np.eye(3), (*ang.shape[:-1], 3, 3)).copy()
    for a in order:
        R = axis_rotation(a, ang[..., "xyz".index(a)]) @ R
    return R


def _parse_order(word: str, where: str) -> str:
    order = word.lower()
    if sorted(order) != ["x", "y", "z"]:
        raise BundleBodyError(f"bad rotation order {word!r}", where=where)
    return order


class _Skeleton:
    def __init__(self) -> None:
        self.length_unit = 1.0
        self.angle_radians = False
        self.root_order: list[str] = []
        self.root_axis = "xyz"
        self.root_orientation = np.zeros(3)
        self.bones: dict[str, _Bone] = {}
        self.children: dict[str, list[str]] = {}


def _parse_asf(path: Path) -> _Skeleton:
    lines = _read_lines(path)
    sk = _Skeleton()
    section = None
    bone: _Bone | None = None
    in_limits = False
    hier_open = False
    seen = set()
    for i, raw in enumerate(lines, start=1):
        where = f"{path}:{i}"
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if line.startswith(":"):
            if bone is not None:
                raise BundleBodyError(f"bone {bone.name or '?'} (from line {bone.line}) has no 'end'", where=where)
            key, _, rest = line[1:].partition(" ")
            section = key.lower()
            seen.add(section)
            in_limits = False
            continue
        words = line.split()
        head = words[0].lower()
        if section == "units":
            if head == "length":
                sk.length_unit = float(_floats(words[1:], 1, "length unit", where)[0])
                if sk.length_unit <= 0:
                    raise BundleBodyError(f"length unit must be positive, got {sk.length_unit}", where=where)
            elif head == "angle":
                unit = words[1].lower() if len(words) > 1 else ""
                if unit not in ("deg", "rad"):
                    raise BundleBodyError(f"angle unit must be deg or rad, got {unit!r}", where=where)
                sk.angle_radians = unit == "rad"
        elif section == "root":
            if head == "order":
                sk.root_order = [w.lower() for w in words[1:]]
                bad = [w for w in sk.root_order if w not in ("tx", "ty", "tz", "rx", "ry", "rz")]
                if bad:
                    raise BundleBodyError(f"unknown root channel(s) {bad}", where=where)
            elif head == "axis":
                sk.root_axis = _parse_order(words[1] if len(words) > 1 else "", where)
            elif head == "orientation":
                sk.root_orientation = _floats(words[1:], 3, "root orientation", where)
        elif section == "bonedata":
            if head == "begin":
                if bone is not None:
                    raise BundleBodyError(f"'begin' inside bone {bone.name or '?'} (missing 'end')", where=where)
                bone = _Bone(i)
                in_limits = False
            elif head == "end":
                if bone is None:
                    raise BundleBodyError("'end' without 'begin'", where=where)
                if not bone.name:
                    raise BundleBodyError("bone without a name", where=f"{path}:{bone.line}")
                norm = np.linalg.norm(bone.direction)
                if bone.length and norm == 0:
                    raise BundleBodyError(f"bone {bone.name} has a zero direction", where=f"{path}:{bone.line}")
                bone.direction = bone.direction / norm if norm else bone.direction
                sk.bones[bone.name] = bone
                bone = None
            elif bone is None:
                raise BundleBodyError(f"{words[0]!r} outside a bone's begin/end", where=where)
            elif head == "name":
                bone.name = words[1] if len(words) > 1 else ""
            elif head == "direction":
                bone.direction = _floats(words[1:], 3, "direction", where)
            elif head == "length":
                bone.length = float(_floats(words[1:], 1, "length", where)[0])
            elif head == "axis":
                bone.axis = _floats(words[1:], 3, "axis", where)
                bone.axis_order = _parse_order(words[4] if len(words) > 4 else "xyz", where)
            elif head == "dof":
                bone.dofs = [w.lower() for w in words[1:]]
                bad = [w for w in bone.dofs if w not in _ROT_DOFS]
                if bad:
                    raise BundleBodyError(f"bone {bone.name}: unsupported dof {bad} (only rx ry rz)", where=where)
                in_limits = False
            elif head == "limits":
                in_limits = True
            elif in_limits and line.startswith("("):
                pass
            elif head in ("id", "bodymass", "cofmass"):
                pass
            else:
                raise BundleBodyError(f"unexpected {words[0]!r} in bone {bone.name or '?'}", where=where)
        elif section == "hierarchy":
            if head == "begin":
                hier_open = True
            elif head == "end":
                hier_open = False
            elif hier_open:
                parent, kids = words[0], words[1:]
                if parent != "root" and parent not in sk.bones:
                    raise BundleBodyError(f"hierarchy names unknown bone {parent!r}", where=where)
                for k in kids:
                    if k not in sk.bones:
                        raise BundleBodyError(f"hierarchy names unknown bone {k!r}", where=where)
                sk.children.setdefault(parent, []).extend(kids)
            else:
                raise BundleBodyError(f"{words[0]!r} outside the hierarchy's begin/end", where=where)
    end_where = f"{path}:{len(lines)}"
    if bone is not None:
        raise BundleBodyError(f"file ends inside bone {bone.name or '?'} (truncated?)", where=end_where)
    if hier_open:
        raise BundleBodyError("file ends inside :hierarchy (truncated?)", where=end_where)
    for needed in ("root", "bonedata", "hierarchy"):
        if needed not in seen:
            raise BundleBodyError(f"no :{needed} section (not an ASF file, or truncated?)", where=end_where)
    if not sk.root_order:
        sk.root_order = ["tx", "ty", "tz", "rx", "ry", "rz"]
    return sk


def _joint_order(sk: _Skeleton, where: str) -> tuple[list[str], list[int]]:
    names, parents = ["root"], [-1]
    queue = [0]
    while queue:
        j = queue.pop(0)
        for kid in sk.children.get(names[j], []):
            if kid in names:
                raise BundleBodyError(f"bone {kid!r} appears twice in :hierarchy", where=where)
            names.append(kid)
            parents.append(j)
            queue.append(len(names) - 1)
    return names, parents


def _parse_amc(path: Path, sk: _Skeleton, names: list[str], max_frames: int | None):
    lines = _read_lines(path)
    radians = sk.angle_radians
    n_root = len(sk.root_order)
    widths = {"root": n_root, **{b: len(sk.bones[b].dofs) for b in names[1:]}}
    needed = {b for b, w in widths.items() if w > 0}
    frames: list[dict[str, np.ndarray]] = []
    frame_lines: list[int] = []
    current: dict[str, np.ndarray] | None = None
    frame_no = None
    limit = None if max_frames is None else max(1, int(max_frames))

    def close(at_line: int) -> None:
        missing = sorted(needed - set(current))
        if missing:
            shown = ", ".join(missing[:4]) + (f" and {len(missing) - 4} more" if len(missing) > 4 else "")
            raise BundleBodyError(f"frame {frame_no} lacks {shown} (truncated?)", where=f"{path}:{at_line}")
        frames.append(current)

    i = 0
    header_done = False
    for i, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith(":"):
            if header_done:
                raise BundleBodyError(f"header keyword {line!r} among frames", where=f"{path}:{i}")
            key = line[1:].lower()
            if key == "degrees":
                radians = False
            elif key == "radians":
                radians = True
            continue
        words = line.split()
        if len(words) == 1 and re.fullmatch(r"\d+", words[0]):
            header_done = True
            n = int(words[0])
            if current is not None:
                close(i)
                if limit is not None and len(frames) >= limit:
                    current = None
                    break
                if n != frame_no + 1:
                    raise BundleBodyError(f"frame {n} follows frame {frame_no}", where=f"{path}:{i}")
            current, frame_no = {}, n
            frame_lines.append(i)
            continue
        if current is None:
            raise BundleBodyError(f"expected a frame number, got {line[:40]!r}", where=f"{path}:{i}")
        bone = words[0]
        if bone not in widths:
            raise BundleBodyError(f"frame {frame_no}: unknown bone {bone!r}", where=f"{path}:{i}")
        if len(words) - 1 != widths[bone]:
            raise BundleBodyError(
                f"frame {frame_no}: {bone} has {len(words) - 1} values, expected {widths[bone]}", where=f"{path}:{i}"
            )
        try:
            current[bone] = np.array([float(w) for w in words[1:]])
        except ValueError:
            raise BundleBodyError(f"frame {frame_no}: {bone}: not a number in {line!r}", where=f"{path}:{i}") from None
    if current is not None:
        close(len(lines))
    if not frames:
        raise BundleBodyError("no frames (not an AMC file, or truncated?)", where=f"{path}:{len(lines)}")
    declared = _declared_frames(lines)
    if declared is not None and len(frames) < min(declared, limit or declared):
        raise BundleBodyError(
            f"file ends after {len(frames)} of the {declared} frames its header declares (truncated?)",
            where=f"{path}:{len(lines)}",
        )
    return frames, radians, _header_comment(lines, "sampling rate")


def _header_comment(lines: list[str], key: str) -> float | None:
    """A number from a header comment such as ``# Number of frames: 542`` (Tido Roeder's AMC writer)."""
    pattern = re.compile(rf"#\s*{key}\s*:\s*([0-9.]+)", re.IGNORECASE)
    for raw in lines[:20]:
        m = pattern.match(raw.strip())
        if m:
            try:
                return float(m.group(1))
            except ValueError:
                return None
    return None


def _declared_frames(lines: list[str]) -> int | None:
    n = _header_comment(lines, "number of frames")
    return int(n) if n is not None else None


def read_asf_amc(
    asf_path: str | Path,
    amc_path: str | Path,
    *,
    scale: float | None = None,
    max_frames: int | None = None,
    fps: float = 120.0,
    name: str | None = None,
    subject: str = "",
) -> Motion:
    """Read an ASF skeleton and one of its AMC motions into a Z-up ``Motion``.

    Args:
        asf_path, amc_path: the two files.
        scale: metres per file length unit; default ``0.0254 / (:units length)``.
        max_frames: read only the first ``max_frames`` frames.
        fps: AMC files carry no rate; CMU and HDM05 capture at 120 Hz (an AMC header comment
            "# Sampling rate: N" wins).
        name: sequence id (default: the AMC stem); subject: subject id (default: the ASF stem).

    Raises:
        BundleBodyError: naming the file and line on a malformed or truncated file.
    """
    asf_path, amc_path = Path(asf_path), Path(amc_path)
    sk = _parse_asf(asf_path)
    names, parents = _joint_order(sk, str(asf_path))
    frames, radians, rate = _parse_amc(amc_path, sk, names, max_frames)
    F, J = len(frames), len(names)
    metres_per_unit = float(scale) if scale is not None else _INCH / sk.length_unit
    if not metres_per_unit > 0:
        raise BundleBodyError(f"scale must be positive, got {scale}", where=str(asf_path))
    if rate:
        fps = rate

    # ------------------------------------------------------------------------ channels -> rotations
    root_vals = np.stack([f["root"] for f in frames]) if sk.root_order else np.zeros((F, 0))
    trans = np.zeros((F, 3))
    root_ang = np.zeros((F, 3))
    rot_order = ""
    for c, ch in enumerate(sk.root_order):
        if ch[0] == "t":
            trans[:, "xyz".index(ch[1])] = root_vals[:, c]
        else:
            root_ang[:, "xyz".index(ch[1])] = root_vals[:, c]
            rot_order += ch[1]
    local_R = np.empty((F, J, 3, 3))
    C_root = _euler(sk.root_orientation, sk.root_axis, sk.angle_radians)
    M_root = _euler(root_ang, rot_order, radians)
    local_R[:, 0] = C_root @ M_root @ C_root.T
    dirs = np.zeros((J, 3))
    for j, bname in enumerate(names[1:], start=1):
        b = sk.bones[bname]
        C = _euler(b.axis, b.axis_order, sk.angle_radians)
        ang = np.zeros((F, 3))
        if b.dofs:
            vals = np.stack([f[bname] for f in frames])
            for c, d in enumerate(b.dofs):
                ang[:, "xyz".index(d[1])] = vals[:, c]
        M = _euler(ang, "".join(d[1] for d in b.dofs), radians)
        local_R[:, j] = C @ M @ C.T
        dirs[j] = b.direction * b.length

    glob_R = np.empty_like(local_R)
    pos = np.empty((F, J, 3))
    glob_R[:, 0] = local_R[:, 0]
    pos[:, 0] = trans
    for j in range(1, J):
        p = parents[j]
        glob_R[:, j] = glob_R[:, p] @ local_R[:, j]
        pos[:, j] = pos[:, p] + glob_R[:, j] @ dirs[j]

    A = Y_UP_TO_Z_UP
    joints = (pos * metres_per_unit) @ A.T
    rot = rotmat_to_quat(A @ local_R @ A.T)
    names_t = tuple(names)
    have = all(n in names_t for n in STD17_ASF.values())
    std17 = std17_from_joints(joints, names_t, STD17_ASF) if have else None

    leg = None
    if all(n in sk.bones for n in ("lfemur", "ltibia")):
        leg = (sk.bones["lfemur"].length + sk.bones["ltibia"].length) * metres_per_unit
        if not 0.55 <= leg <= 1.3:
            warnings.warn(
                f"{asf_path}: rest leg (femur + tibia) is {leg:.2f} m at {metres_per_unit:.5g} m per unit; "
                "the length unit is probably wrong (pass scale=)",
                stacklevel=2,
            )
    meta = {
        "path": str(amc_path),
        "asf_path": str(asf_path),
        "format": "asf_amc",
        "length_unit": sk.length_unit,
        "metres_per_unit": metres_per_unit,
        "leg_length_m": leg,
        "offsets": _readonly((dirs * metres_per_unit) @ A.T),
        "dofs": tuple(tuple(sk.root_order) if n == "root" else tuple(sk.bones[n].dofs) for n in names),
        "fk_convention": "asf: pos[j] = pos[parent] + G[j] @ offset[j] (bone end), G[j] = G[parent] @ L[j]",
        "std17_map": STD17_ASF if have else None,
    }
    return Motion(
        joints=joints,
        fps=fps,
        joint_names=names_t,
        parents=np.array(parents),
        local_rotations=rot,
        std17=std17,
        source="asf_amc",
        name=name if name is not None else amc_path.stem,
        subject=subject if subject else asf_path.stem,
        metadata=meta,
    )


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a
