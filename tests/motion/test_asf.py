"""bundlebody.motion.asf.read_asf_amc on hand-written ASF/AMC pairs (tests/motion/test_readers.py checks the
real CMU/HDM05 files): joint positions worked out by hand (bone axis frames, dof order, root channel order,
root orientation), units and angle units, breadth-first joint order, the AMC header's rate and frame
count, max_frames, and malformed files refused with the file and line named.

Expected positions are in the files' Y-up axes, mapped to the world with ``(x, y, z) -> (x, -z, y)``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from bundlebody.errors import BundleBodyError
from bundlebody.motion.asf import read_asf_amc

INCH = 0.0254

# Bone "up": direction +y, 10 units; its axis frame C = Rz(90) turns its one dof (rx) into a rotation about
# the file's +y. Bone "side" (child of up): direction (2, 0, 0) -> unit +x, 5 units, no dof.
ASF = """# a hand-written skeleton
:version 1.10
:name tiny
:units
  mass 1.0
  length 0.45
  angle deg
:documentation
   anything at all
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name up
     direction 0 1 0
     length 10
     axis 0 0 90  XYZ
     dof rx
     limits (-180.0 180.0)
  end
  begin
     id 2
     name side
     direction 2 0 0
     length 5
     axis 0 0 0 XYZ
  end
:hierarchy
  begin
    root up
    up side
  end
"""

AMC = """# written by hand
:FULLY-SPECIFIED
:DEGREES
1
root 0 0 0 0 0 0
up 0
2
root 1 2 3 0 0 90
up 90
3
root 0 0 0 90 0 90
up 0
"""

UNIT = INCH / 0.45  # metres per ASF unit for "length 0.45"


def _world(p) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


def _pair(tmp_path: Path, asf: str = ASF, amc: str = AMC, stem: str = "tiny") -> tuple[Path, Path]:
    a, m = tmp_path / f"{stem}.asf", tmp_path / f"{stem}_01.amc"
    a.write_text(asf)
    m.write_text(amc)
    return a, m


def _line_of(text: str, needle: str, nth: int = 0) -> int:
    return [i + 1 for i, line in enumerate(text.splitlines()) if needle in line][nth]


def _refused(asf: Path, amc: Path, at: Path, line: int | None, match: str, **kwargs) -> str:
    with pytest.raises(BundleBodyError, match=match) as info:
        read_asf_amc(asf, amc, **kwargs)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"{at}:{line}: " if line is not None else f"{at}: "), msg
    return msg


# ------------------------------------------------------------------------------------ kinematics


def test_hand_computed_bone_ends_in_metres_z_up(tmp_path):
    m = read_asf_amc(*_pair(tmp_path))
    assert m.joint_names == ("root", "up", "side") and m.parents.tolist() == [-1, 0, 1]
    assert m.num_frames == 3 and m.fps == 120.0 and m.name == "tiny_01" and m.subject == "tiny"
    # frame 1, rest: up's end (0, 10, 0), side's end (5, 10, 0)
    np.testing.assert_allclose(m.joints[0], _world([[0, 0, 0], [0, 10, 0], [5, 10, 0]]) * UNIT, atol=1e-12)
    # frame 2: root at (1, 2, 3) rotated Rz(90); up's rx = 90 is Ry(90) in its own axes (C = Rz(90)), which
    # keeps +y: up = (1, 2, 3) + Rz(90) (0, 10, 0) = (-9, 2, 3); side = up + Rz(90) Ry(90) (5, 0, 0)
    # = up + Rz(90) (0, 0, -5) = (-9, 2, -2).
    np.testing.assert_allclose(m.joints[1], _world([[1, 2, 3], [-9, 2, 3], [-9, 2, -2]]) * UNIT, atol=1e-12)
    # frame 3: root order "RX RY RZ" applies rx first: Rz(90) Rx(90) (0, 10, 0) = (0, 0, 10), side's +x
    # goes to Rz(90) Rx(90) (5, 0, 0) = (0, 5, 0).
    np.testing.assert_allclose(m.joints[2], _world([[0, 0, 0], [0, 0, 10], [0, 5, 10]]) * UNIT, atol=1e-12)
    # the local rotation of "up" in frame 2 is a 90-degree turn about the file's +y = the world's +z
    h = math.sqrt(0.5)
    np.testing.assert_allclose(m.local_rotations[1, 1], [0, 0, h, h], atol=1e-12)
    np.testing.assert_allclose(m.metadata["offsets"], _world([[0, 0, 0], [0, 10, 0], [5, 0, 0]]) * UNIT, atol=1e-15)
    assert m.metadata["dofs"] == (("tx", "ty", "tz", "rx", "ry", "rz"), ("rx",), ())
    assert m.metadata["length_unit"] == 0.45 and m.std17 is None and m.metadata["leg_length_m"] is None


def test_the_root_channel_order_sets_the_rotation_order(tmp_path):
    # "RZ RY RX" applies rz first: Rx(90) Rz(90) (0, 10, 0) = Rx(90) (-10, 0, 0) = (-10, 0, 0).
    asf = ASF.replace("order TX TY TZ RX RY RZ", "order TX TY TZ RZ RY RX")
    m = read_asf_amc(*_pair(tmp_path, asf, AMC))  # frame 3's values follow the channel order: rz = 90, rx = 90
    np.testing.assert_allclose(m.joints[2, 1], _world([-10, 0, 0]) * UNIT, atol=1e-12)
    # a root with only some channels: the AMC root line has that many values
    short = ASF.replace("order TX TY TZ RX RY RZ", "order TY RY")
    amc2 = "1\nroot 4 90\nup 0\n"
    m2 = read_asf_amc(*_pair(tmp_path, short, amc2, "short"))
    # root at (0, 4, 0), Ry(90) turns side's +x to -z: side = (0, 14, 0) + (0, 0, -5)
    np.testing.assert_allclose(m2.joints[0], _world([[0, 4, 0], [0, 14, 0], [0, 14, -5]]) * UNIT, atol=1e-12)


def test_the_root_orientation_is_the_frame_of_its_rotation(tmp_path):
    # orientation Rz(90): the root's rx becomes a rotation about the file's +y, which keeps up's +y direction
    asf = ASF.replace("orientation 0 0 0", "orientation 0 0 90")
    m = read_asf_amc(*_pair(tmp_path, asf, "1\nroot 0 0 0 90 0 0\nup 0\n"))
    # Ry(90) (5, 0, 0) = (0, 0, -5): side = (0, 10, -5)
    np.testing.assert_allclose(m.joints[0], _world([[0, 0, 0], [0, 10, 0], [0, 10, -5]]) * UNIT, atol=1e-12)


def test_radians_in_either_file_give_the_same_motion(tmp_path):
    ref = read_asf_amc(*_pair(tmp_path))
    rad = math.radians
    amc_rad = AMC.replace(":DEGREES", ":RADIANS").replace(" 90", f" {rad(90)!r}")
    m = read_asf_amc(*_pair(tmp_path, ASF, amc_rad, "r1"))
    np.testing.assert_allclose(m.joints, ref.joints, atol=1e-12)
    # an ASF in radians: its axes in radians, and its AMC too unless the AMC says :DEGREES
    asf_rad = ASF.replace("angle deg", "angle rad").replace("axis 0 0 90", f"axis 0 0 {rad(90)!r}")
    m = read_asf_amc(*_pair(tmp_path, asf_rad, AMC, "r2"))
    np.testing.assert_allclose(m.joints, ref.joints, atol=1e-12)
    m = read_asf_amc(*_pair(tmp_path, asf_rad, amc_rad.replace(":RADIANS\n", ""), "r3"))
    np.testing.assert_allclose(m.joints, ref.joints, atol=1e-12)


def test_units_scale_and_the_leg_length_warning(tmp_path):
    ref = read_asf_amc(*_pair(tmp_path))
    inches = read_asf_amc(*_pair(tmp_path, ASF.replace("length 0.45", "length 1"), AMC, "inch"))
    np.testing.assert_allclose(inches.joints, ref.joints * 0.45, atol=1e-12)
    metres = read_asf_amc(*_pair(tmp_path), scale=0.1)
    np.testing.assert_allclose(metres.joints, ref.joints / UNIT * 0.1, atol=1e-12)
    assert metres.metadata["metres_per_unit"] == 0.1
    # femur + tibia of 2 + 2 units of 5.64 cm: a 0.23 m leg
    legs = ASF.replace("name up", "name lfemur").replace("name side", "name ltibia").replace("length 10", "length 2")
    legs = legs.replace("length 5\n", "length 2\n").replace("root up", "root lfemur").replace("up side", "lfemur ltibia")
    amc = AMC.replace("up ", "lfemur ")
    with pytest.warns(UserWarning, match="rest leg .* is 0.23 m .* probably wrong"):
        m = read_asf_amc(*_pair(tmp_path, legs, amc, "legs"))
    assert m.metadata["leg_length_m"] == pytest.approx(4 * UNIT)
    for bad in (0.0, -1.0):
        asf, amc_path = _pair(tmp_path)
        _refused(asf, amc_path, asf, None, "scale must be positive", scale=bad)


def test_joints_are_in_breadth_first_order_of_the_hierarchy(tmp_path):
    bones = "".join(f"  begin\n     name {n}\n     direction 1 0 0\n     length 1\n     axis 0 0 0 XYZ\n  end\n" for n in "abcd")
    asf = ASF.split(":bonedata")[0] + ":bonedata\n" + bones + ":hierarchy\n  begin\n    root a b\n    a c\n    b d\n  end\n"
    m = read_asf_amc(*_pair(tmp_path, asf, "1\nroot 0 0 0 0 0 0\n"))
    assert m.joint_names == ("root", "a", "b", "c", "d") and m.parents.tolist() == [-1, 0, 0, 1, 2]
    np.testing.assert_allclose(m.joints[0, :, 0], np.array([0, 1, 1, 2, 2]) * UNIT, atol=1e-12)


# ---------------------------------------------------------------------------------- AMC header


def test_the_amc_header_rate_and_frame_count_and_max_frames(tmp_path):
    header = "# Sampling rate: 60\n# Number of frames: 3\n"
    m = read_asf_amc(*_pair(tmp_path, ASF, header + AMC), fps=25.0)
    assert m.fps == 60.0 and m.num_frames == 3
    assert read_asf_amc(*_pair(tmp_path), fps=25.0).fps == 25.0  # no header comment: the argument
    two = read_asf_amc(*_pair(tmp_path, ASF, header + AMC), max_frames=2)
    np.testing.assert_array_equal(two.joints, m.joints[:2])
    assert read_asf_amc(*_pair(tmp_path), max_frames=0).num_frames == 1
    # the header declares more frames than the file holds
    cut = header.replace("3", "5") + AMC
    asf, amc = _pair(tmp_path, ASF, cut, "cut")
    _refused(asf, amc, amc, len(cut.splitlines()), "file ends after 3 of the 5 frames its header declares")
    assert read_asf_amc(asf, amc, max_frames=3).num_frames == 3  # fine when only those are asked for


def test_malformed_amc_files_are_refused_naming_the_line(tmp_path):
    number = lambda n: AMC.splitlines().index(str(n)) + 1  # noqa: E731  (the line of frame n's number)
    cases = [
        (AMC.replace("2\nroot", ":RADIANS\n2\nroot"), number(2), "header keyword ':RADIANS' among frames"),
        (AMC.replace("3\nroot", "5\nroot"), number(3), "frame 5 follows frame 2"),
        ("root 0 0 0 0 0 0\n1\n", 1, "expected a frame number, got 'root 0 0 0 0 0 0'"),
        (AMC.replace("up 90", "up 90 1"), _line_of(AMC, "up 90"), "frame 2: up has 2 values, expected 1"),
        (AMC.replace("up 90", "up ninety"), _line_of(AMC, "up 90"), "frame 2: up: not a number"),
        (AMC.replace("up 90", "down 90"), _line_of(AMC, "up 90"), "frame 2: unknown bone 'down'"),
        (AMC.replace("up 90\n", ""), number(3) - 1, r"frame 2 lacks up \(truncated\?\)"),
        (":FULLY-SPECIFIED\n:DEGREES\n", 2, "no frames"),
    ]
    for k, (text, line, match) in enumerate(cases):
        asf, amc = _pair(tmp_path, ASF, text, f"m{k}")
        _refused(asf, amc, amc, line, match)
    asf, _ = _pair(tmp_path)
    _refused(asf, tmp_path / "none.amc", tmp_path / "none.amc", None, "cannot read file")


def test_malformed_asf_files_are_refused_naming_the_line(tmp_path):
    at = lambda needle, nth=0: _line_of(ASF, needle, nth)  # noqa: E731
    end = len(ASF.splitlines())
    cases = [
        (ASF.replace("length 0.45", "length 0"), at("length 0.45"), "length unit must be positive, got 0.0"),
        (ASF.replace("length 0.45", "length half"), at("length 0.45"), "length unit: not a number in 'half'"),
        (ASF.replace("angle deg", "angle grad"), at("angle deg"), "angle unit must be deg or rad, got 'grad'"),
        (ASF.replace("RX RY RZ", "RX RY QZ"), at("order TX"), r"unknown root channel\(s\) \['qz'\]"),
        (ASF.replace("   axis XYZ", "   axis XXY"), at("   axis XYZ"), "bad rotation order 'XXY'"),
        (ASF.replace("orientation 0 0 0", "orientation 0 0"), at("orientation"), "root orientation: expected 3 numbers, got 2"),
        (ASF.replace("     id 2", "     id 2\n  begin"), at("id 2") + 1, "'begin' inside bone \\? \\(missing 'end'\\)"),
        (ASF.replace("  begin\n     id 2", "  end\n  begin\n     id 2"), at("id 2") - 1, "'end' without 'begin'"),
        (ASF.replace("     name side\n", ""), at("id 2") - 1, "bone without a name"),
        (ASF.replace("direction 2 0 0", "direction 0 0 0"), at("id 2") - 1, "bone side has a zero direction"),
        (ASF.replace("direction 2 0 0", "direction 2 0"), at("direction 2 0 0"), "direction: expected 3 numbers, got 2"),
        (ASF.replace("dof rx", "dof rx tx"), at("dof rx"), r"bone up: unsupported dof \['tx'\] \(only rx ry rz\)"),
        (ASF.replace("     id 2", "     colour red"), at("id 2"), "unexpected 'colour' in bone \\?"),
        (ASF.replace("     limits", "     colour red\n     limits"), at("limits"), "unexpected 'colour' in bone up"),
        (ASF.replace("  begin\n     id 1", "     id 1\n  begin"), at("id 1") - 1, "'id' outside a bone's begin/end"),
        (ASF.replace("    up side", "    up hand"), at("up side"), "hierarchy names unknown bone 'hand'"),
        (ASF.replace("    up side", "    arm side"), at("up side"), "hierarchy names unknown bone 'arm'"),
        (ASF.replace("    up side\n  end\n", "    up side\n  end\n  root side\n"), end + 1, "'root' outside the hierarchy's begin/end"),
        (ASF.replace("  end\n:hierarchy", ":hierarchy"), at(":hierarchy") - 1, r"bone side \(from line 25\) has no 'end'"),
        (ASF.split("  end\n:hierarchy")[0], at("axis 0 0 0"), "file ends inside bone side"),
        (ASF[: ASF.rindex("  end")], end - 1, "file ends inside :hierarchy"),
        (ASF.replace(":root", ":rooot"), end, r"no :root section \(not an ASF file, or truncated\?\)"),
        (ASF.split(":hierarchy")[0], at(":hierarchy") - 1, "no :hierarchy section"),
        (ASF.replace("up side", "up side\n    side up"), None, "bone 'up' appears twice in :hierarchy"),
    ]
    amc = tmp_path / "ok.amc"
    amc.write_text(AMC)
    for k, (text, line, match) in enumerate(cases):
        asf = tmp_path / f"a{k}.asf"
        asf.write_text(text)
        _refused(asf, amc, asf, line, match)
