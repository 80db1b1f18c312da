"""bundlebody.motion.bvh.read_bvh beyond tests/motion/test_readers.py: position channels after rotations,
several roots, End Site offsets, unit detection, frame-rate rounding, max_frames, trailing lines, the
std17 skeleton families, and malformed headers/hierarchies refused with the file and line named.

Every expected position is worked out by hand in the file's Y-up axes and mapped to the world with
``(x, y, z) -> (x, -z, y)`` (``Y_UP_TO_Z_UP``, +90 degrees about +X)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from bundlebody.body.model import STD17_NAMES
from bundlebody.errors import BundleBodyError
from bundlebody.motion.bvh import STD17_MAPS, UNITS, read_bvh


def _world(p) -> np.ndarray:
    """File (Y-up) coordinates -> the Z-up world."""
    p = np.asarray(p, dtype=np.float64)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


def _write(tmp_path: Path, text: str, name: str = "t.bvh") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _line_of(text: str, needle: str, nth: int = 0) -> int:
    """1-based line number of the ``nth`` line of ``text`` containing ``needle``."""
    hits = [i + 1 for i, line in enumerate(text.splitlines()) if needle in line]
    return hits[nth]


def _refused(path: Path, line: int | str | None, match: str, **kwargs) -> str:
    """The one-line error of ``read_bvh(path)``: ``PATH:LINE: ...`` (``line`` None: ``PATH: ...``, \"any\": some line)."""
    with pytest.raises(BundleBodyError, match=match) as info:
        read_bvh(path, **kwargs)
    msg = str(info.value)
    assert "\n" not in msg
    if line is None:
        assert msg.startswith(f"{path}: "), msg
    elif line == "any":
        assert msg.startswith(f"{path}:") and msg.split(":")[1].isdigit(), msg
    else:
        assert msg.startswith(f"{path}:{line}: "), msg
    return msg


def _bvh(hierarchy: str, rows: list[str], frame_time: str = "0.01") -> str:
    return f"HIERARCHY\n{hierarchy}MOTION\nFrames: {len(rows)}\nFrame Time: {frame_time}\n" + "\n".join(rows) + "\n"


CHAIN = """ROOT Hips
{
  OFFSET 1 2 3
  CHANNELS 2 Zrotation Xposition
  JOINT Arm
  {
    OFFSET 0 10 0
    End Site
    {
      OFFSET 0 0 4
    }
  }
}
"""


# ------------------------------------------------------------------------------------ kinematics


def test_a_position_channel_after_a_rotation_moves_along_the_rotated_axis(tmp_path):
    # Zrotation then Xposition: root = OFFSET + Rz(90) (5, 0, 0) = (1, 2, 3) + (0, 5, 0) = (1, 7, 3).
    # Arm = root + Rz(90) (0, 10, 0) = (1, 7, 3) + (-10, 0, 0) = (-9, 7, 3); its End Site (no rotation
    # of its own) = Arm + Rz(90) (0, 0, 4) = (-9, 7, 7).
    m = read_bvh(_write(tmp_path, _bvh(CHAIN, ["90 5", "0 0"])), unit="m")
    np.testing.assert_allclose(m.joints[0], _world([[1, 7, 3], [-9, 7, 3], [-9, 7, 7]]), atol=1e-12)
    np.testing.assert_allclose(m.joints[1], _world([[1, 2, 3], [1, 12, 3], [1, 12, 7]]), atol=1e-12)
    # Xposition then Zrotation: the translation happens before the rotation, along the parent's x.
    swapped = CHAIN.replace("Zrotation Xposition", "Xposition Zrotation")
    s = read_bvh(_write(tmp_path, _bvh(swapped, ["5 90"]), "s.bvh"), unit="m")
    np.testing.assert_allclose(s.joints[0], _world([[6, 2, 3], [-4, 2, 3], [-4, 2, 7]]), atol=1e-12)
    assert m.metadata["channels"] == (("Zrotation", "Xposition"), (), ())
    assert s.metadata["channels"][0] == ("Xposition", "Zrotation")


def test_end_sites_become_named_joints_with_their_offsets_in_the_metadata(tmp_path):
    m = read_bvh(_write(tmp_path, _bvh(CHAIN, ["0 0"])), unit="cm")
    assert m.joint_names == ("Hips", "Arm", "Arm_end") and m.parents.tolist() == [-1, 0, 1]
    assert m.metadata["is_end_site"] == (False, False, True)
    np.testing.assert_allclose(m.metadata["offsets"], _world([[1, 2, 3], [0, 10, 0], [0, 0, 4]]) * 0.01, atol=1e-15)
    assert not m.metadata["offsets"].flags.writeable
    assert m.metadata["frames_in_file"] == 1 and m.metadata["metres_per_unit"] == 0.01


def test_several_roots_are_independent_trees(tmp_path):
    two = CHAIN + CHAIN.replace("Hips", "Prop").replace("Arm", "Stick").replace("OFFSET 1 2 3", "OFFSET 0 0 0")
    # 2 channels per root; second tree: Zrotation 0, Xposition 2 -> Prop (2, 0, 0), Stick (2, 10, 0).
    m = read_bvh(_write(tmp_path, _bvh(two, ["90 5 0 2"])), unit="m")
    assert m.joint_names == ("Hips", "Arm", "Arm_end", "Prop", "Stick", "Stick_end")
    assert m.parents.tolist() == [-1, 0, 1, -1, 3, 4]
    np.testing.assert_allclose(m.joints[0, :3], _world([[1, 7, 3], [-9, 7, 3], [-9, 7, 7]]), atol=1e-12)
    np.testing.assert_allclose(m.joints[0, 3:], _world([[2, 0, 0], [2, 10, 0], [2, 10, 4]]), atol=1e-12)


def test_braces_on_the_keyword_lines_and_lowercase_keywords_parse_the_same(tmp_path):
    compact = "root Hips {OFFSET 1 2 3\nCHANNELS 2 Zrotation Xposition\njoint Arm { offset 0 10 0\nEnd site {OFFSET 0 0 4}}}\n"
    a = read_bvh(_write(tmp_path, _bvh(CHAIN, ["90 5", "30 -2"]), "a.bvh"), unit="m")
    b = read_bvh(_write(tmp_path, _bvh(compact, ["90 5", "30 -2"]), "b.bvh"), unit="m")
    assert a.joint_names == b.joint_names
    np.testing.assert_array_equal(a.joints, b.joints)


# --------------------------------------------------------------------------------- units and rate


@pytest.mark.parametrize("unit", sorted(UNITS))
def test_the_unit_is_detected_from_a_170_cm_rest_skeleton(tmp_path, unit):
    height = 1.7 / UNITS[unit]  # a 1.7 m stick in that unit
    text = _bvh(f"ROOT Hips\n{{\n  OFFSET 0 0 0\n  CHANNELS 1 Yrotation\n  End Site\n  {{\n    OFFSET 0 {height!r} 0\n  }}\n}}\n", ["0"])
    m = read_bvh(_write(tmp_path, text))
    assert m.metadata["unit"] == unit and m.metadata["unit_detected"] is True
    assert m.joints[0, 1, 2] == pytest.approx(1.7)
    forced = read_bvh(_write(tmp_path, text), unit="m")
    assert forced.metadata["unit_detected"] is False and forced.joints[0, 1, 2] == pytest.approx(height)


def test_a_skeleton_of_zero_extent_is_read_in_metres(tmp_path):
    text = _bvh("ROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 1 Xposition\n}\n", ["0.5"])
    m = read_bvh(_write(tmp_path, text))
    assert m.metadata["unit"] == "m" and m.joints[0, 0, 0] == pytest.approx(0.5)


@pytest.mark.parametrize("frame_time, fps", [("0.0333333", 30.0), ("0.008333", 120.0), ("0.03", 1 / 0.03), ("0.5", 2.0)])
def test_the_frame_rate_is_rounded_only_when_within_0_05_percent(tmp_path, frame_time, fps):
    m = read_bvh(_write(tmp_path, _bvh(CHAIN, ["0 0"], frame_time)), unit="m")
    assert m.fps == pytest.approx(fps, rel=1e-12) and m.metadata["frame_time"] == float(frame_time)


def test_max_frames_reads_a_prefix_and_trailing_lines_warn(tmp_path):
    rows = [f"{10 * k} {k}" for k in range(5)]
    path = _write(tmp_path, _bvh(CHAIN, rows).replace("Frames: 5", "Frames: 3") + "junk after the frames\n")
    with pytest.warns(UserWarning, match="3 lines after the 3 declared frames were ignored"):
        full = read_bvh(path, unit="m")
    assert full.num_frames == 3 and full.metadata["frames_in_file"] == 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a prefix read does not look at (or warn about) the rest
        two = read_bvh(path, unit="m", max_frames=2)
        assert read_bvh(path, unit="m", max_frames=0).num_frames == 1
        assert read_bvh(path, unit="m", max_frames=99).num_frames == 3
    np.testing.assert_array_equal(two.joints, full.joints[:2])


# ------------------------------------------------------------------------------------------ std17


def _named_skeleton(names: list[str]) -> str:
    """A star skeleton: the first name is the root, every other joint its child at a distinct offset."""
    body = "".join(f"  JOINT {n}\n  {{\n    OFFSET {k} {2 * k} {-k}\n    CHANNELS 1 Xrotation\n  }}\n" for k, n in enumerate(names[1:], 1))
    return f"ROOT {names[0]}\n{{\n  OFFSET 0 0 0\n  CHANNELS 3 Xposition Yposition Zposition\n{body}}}\n"


@pytest.mark.parametrize("family", list(STD17_MAPS))
def test_each_known_skeleton_family_maps_its_joints_to_std17(tmp_path, family):
    mapping = STD17_MAPS[family]
    names = [mapping["pelvis"]] + [mapping[n] for n in STD17_NAMES if n != "pelvis" and not mapping[n].endswith("_end")]
    hierarchy = _named_skeleton(names)
    if family == "daz":  # the toes are the feet's End Sites: give the feet one
        for foot in ("lFoot", "rFoot"):
            end_site = "    End Site\n    {\n      OFFSET 0 -3 7\n    }\n"
            hierarchy = hierarchy.replace(f"JOINT {foot}\n  {{\n", f"JOINT {foot}\n  {{\n{end_site}")
    rows = ["1 2 3 " + " ".join(str(5 * k) for k in range(1, len(names)))]
    m = read_bvh(_write(tmp_path, _bvh(hierarchy, rows)), unit="cm")
    assert m.metadata["std17_family"] == family and m.metadata["std17_map"] == mapping
    index = {n: i for i, n in enumerate(m.joint_names)}
    for k, std_name in enumerate(STD17_NAMES):
        np.testing.assert_array_equal(m.std17[:, k], m.joints[:, index[mapping[std_name]]])


def test_an_unknown_skeleton_has_no_std17_and_a_bad_custom_map_is_refused(tmp_path):
    path = _write(tmp_path, _bvh(CHAIN, ["0 0"]))
    m = read_bvh(path, unit="m")
    assert m.std17 is None and m.metadata["std17_family"] is None
    msg = _refused(path, None, "std17_map", unit="m", std17_map={"nose": "Hips", "pelvis": "Leg"})
    assert "['nose']" in msg and "['Leg']" in msg


# ------------------------------------------------------------------------------------------ errors


def test_malformed_hierarchies_are_refused_naming_the_line(tmp_path):
    good = _bvh(CHAIN, ["0 0"])
    cases = [
        # (text, line, match)
        (good.replace("HIERARCHY", "HIERARCH"), 1, "expected 'HIERARCHY', got 'HIERARCH'"),
        (good.replace("ROOT Hips", "JOINT Hips"), 2, "expected ROOT, got 'JOINT'"),
        ("HIERARCHY\nMOTION\nFrames: 1\nFrame Time: 0.1\n\n", "any", "HIERARCHY has no ROOT"),
        (good.replace("  OFFSET 0 10 0\n", ""), "any", "joint 'Arm' has no OFFSET"),
        (good.replace("OFFSET 0 0 4", "OFFSET 0 0 4\n      CHANNELS 1 Xrotation"), _line_of(good, "OFFSET 0 0 4") + 1,
         "unexpected 'CHANNELS' in joint 'Arm_end'"),
        (good.replace("CHANNELS 2", "CHANNELS two"), _line_of(good, "CHANNELS"), "expected a channel count, got 'two'"),
        (good.replace("JOINT Arm\n  {", "JOINT Arm\n  OFFSET"), _line_of(good, "JOINT Arm") + 1, "expected '\\{', got 'OFFSET'"),
        (good.replace("Arm", "Hips"), 1, r"duplicate joint names \['Hips'\]"),
        (good.replace("Zrotation Xposition", "Zrotation Wposition"), _line_of(good, "CHANNELS"),
         "unknown channel 'Wposition' of joint 'Hips'"),
    ]
    for k, (text, line, match) in enumerate(cases):
        _refused(_write(tmp_path, text, f"h{k}.bvh"), line, match, unit="m")


def test_a_joint_without_offset_names_a_line_of_that_joint(tmp_path):
    # Arm (lines 6-12 once its OFFSET line is gone) has no OFFSET; the error names line 13, Hips' closing brace.
    text = _bvh(CHAIN, ["0 0"]).replace("  OFFSET 0 10 0\n", "")
    msg = _refused(_write(tmp_path, text), "any", "joint 'Arm' has no OFFSET", unit="m")
    assert 6 <= int(msg.split(":")[1]) <= 12, msg


def test_a_hierarchy_without_root_names_the_motion_line(tmp_path):
    text = "HIERARCHY\nMOTION\nFrames: 1\nFrame Time: 0.1\n0\n"  # ROOT was expected where MOTION is, line 2
    _refused(_write(tmp_path, text), 2, "HIERARCHY has no ROOT", unit="m")


def test_malformed_motion_sections_are_refused_naming_the_line(tmp_path):
    good = _bvh(CHAIN, ["0 0", "1 1"])
    frames_line, time_line = _line_of(good, "Frames:"), _line_of(good, "Frame Time:")
    cases = [
        (good.replace("Frames: 2", "Frame: 2"), frames_line, "expected 'Frames: <value>', got 'Frame: 2'"),
        (good.replace("Frames: 2", "Frames: 0"), frames_line, "need Frames >= 1 and Frame Time > 0, got 0 and 0.01"),
        (good.replace("Frame Time: 0.01", "Frame Time: 0"), frames_line, "need Frames >= 1 and Frame Time > 0, got 2 and 0.0"),
        (good.replace("Frame Time: 0.01", "Frame Time: fast"), time_line, "bad frame time 'Frame Time: fast'"),
        (good.split("Frames:")[0] + "Frames: 2\n", frames_line, "file ends inside the MOTION header"),
        (good.replace("1 1", "1 1 1"), time_line + 2, "frame 2 has 3 values, expected 2"),
    ]
    for k, (text, line, match) in enumerate(cases):
        _refused(_write(tmp_path, text, f"m{k}.bvh"), line, match, unit="m")
    # a frame holding nan or inf parses as a number but is refused, naming the frame
    _refused(_write(tmp_path, good.replace("1 1", "1 nan"), "nan.bvh"), None, "frame 2 holds a non-finite value", unit="m")
    _refused(_write(tmp_path, good.replace("1 1", "inf 1"), "inf.bvh"), None, "frame 2 holds a non-finite value", unit="m")


def test_bad_units_and_scales_are_refused_naming_the_file(tmp_path):
    path = _write(tmp_path, _bvh(CHAIN, ["0 0"]))
    _refused(path, None, r"unknown unit 'feet'; known: \['cm', 'cmu', 'inch', 'm', 'mm'\]", unit="feet")
    for bad in (0.0, -1.0, float("nan")):
        _refused(path, None, "scale must be positive", scale=bad)
    assert read_bvh(path, scale=2.0, unit="feet").metadata["unit"] == "custom"  # scale wins over unit
