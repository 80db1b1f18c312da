"""Tests of bundlebody.motion: the Motion type, Z-up conversion, and the npz, BVH and ASF/AMC readers.

The readers are checked against the shared corpus (shared/data/mocap): each raw file in ``raw/`` has
an npz in ``npz/`` converted independently (``index.csv``'s ``raw_file`` column maps one to the
other). The npz stores float32 metres, so a correct reader agrees with it to float32 rounding: at
most half a float32 ulp of the largest coordinate (~0.24 um at 4 m) plus the rounding of the npz
writer's own arithmetic. Measured (max over every joint of the first 300 frames): BVH 0.0001 mm,
ASF/AMC 0.0003 mm (0.0004 mm over whole files); rotations 5e-6 degrees. The tolerance
``POS_TOL_MM = 0.01`` is 25x that, and 100x below the smallest error a unit, axis, rotation-order or
bone-end mistake produces (millimetres or more).
"""

from __future__ import annotations

import csv
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bundlebody.body.model import STD17_NAMES
from bundlebody.errors import BundleBodyError
from bundlebody.motion import (
    STD17_MAPS,
    UNITS,
    Y_UP_TO_Z_UP,
    Motion,
    find_asf,
    glitch_mask_from_std17,
    quat_y_up_to_z_up,
    read_asf_amc,
    read_bvh,
    read_motion,
    read_npz,
    y_up_to_z_up,
)

MOCAP = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "mocap"
needs_data = pytest.mark.skipif(not MOCAP.is_dir(), reason=f"shared mocap data not found at {MOCAP}")

POS_TOL_MM = 0.01  # see the module docstring: float32 storage bounds the agreement to < 0.001 mm
ROT_TOL_DEG = 0.01  # float32 quaternion components (~6e-8) bound the angle difference to ~1e-5 deg
FRAMES = 300  # frames read from the big raw files, to keep the tests fast

# (asf, amc, npz, scale): the HDM_bk IK re-export says "length 0.45" but its values are 0.45 times
# smaller than Vicon units (see the corpus notice), hence 0.0254 / 0.45**2 metres per unit.
ASF_CASES = [
    ("cmu_usc_csci520/07-walk.asf", "cmu_usc_csci520/07_05-walk.amc", "cmu_usc_csci520/07_05.npz", None),
    ("cmu_usc_csci520/09-run.asf", "cmu_usc_csci520/09_06-run.amc", "cmu_usc_csci520/09_06.npz", None),
    ("cmu_usc_csci520/131-dance.asf", "cmu_usc_csci520/131_04-dance.amc", "cmu_usc_csci520/131_04.npz", None),
    ("hdm05_takes/HDM_bd.asf", "hdm05_takes/HDM_bd_03-03_01_120.amc", "hdm05/HDM_bd_03-03_01_120.npz", None),
    ("hdm05_takes/HDM_bk_IKreexport_inches.asf", "hdm05_takes/HDM_bk_walk.amc", "hdm05/HDM_bk_walk.npz", 0.0254 / 0.45**2),
]  # fmt: skip
BVH_CASES = [("cmu_bvh11/131_01.bvh", "cmu_bvh11/131_01.npz"), ("cmu_bvh11/131_02.bvh", "cmu_bvh11/131_02.npz")]


def _max_mm(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.nanmax(np.linalg.norm(a - b, axis=-1)) * 1000)


def _quat_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees of the rotation ``a^-1 b`` for ``(..., 4)`` xyzw quaternions (either sign)."""
    ra, rb = Rotation.from_quat(np.reshape(a, (-1, 4))), Rotation.from_quat(np.reshape(b, (-1, 4)))
    return np.degrees((ra.inv() * rb).magnitude()).reshape(np.shape(a)[:-1])


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(np.reshape(q, (-1, 4))).as_matrix().reshape(*np.shape(q)[:-1], 3, 3)


def _fk(m: Motion) -> np.ndarray:
    """Forward kinematics from local_rotations + metadata offsets, per metadata['fk_convention']."""
    L = _quat_to_mat(m.local_rotations)
    off = m.metadata["offsets"]
    asf = m.metadata["fk_convention"].startswith("asf")
    G = np.empty_like(L)
    pos = np.empty_like(m.joints)
    for j, p in enumerate(m.parents):
        if p < 0:
            G[:, j], pos[:, j] = L[:, j], m.joints[:, j]
            continue
        G[:, j] = G[:, p] @ L[:, j]
        pos[:, j] = pos[:, p] + (G[:, j] if asf else G[:, p]) @ off[j]
    return pos


def _facing_sign(m: Motion) -> float:
    """Median of cross(left, up) . velocity over moving frames: > 0 iff the world is right-handed."""
    idx = {n: i for i, n in enumerate(STD17_NAMES)}
    s = m.std17
    left = s[:, idx["l_hip"]] - s[:, idx["r_hip"]]
    up = s[:, idx["head"]] - s[:, idx["pelvis"]]
    vel = np.gradient(s[:, idx["pelvis"]], axis=0) * m.fps
    fwd = np.cross(left, up)
    fwd /= np.linalg.norm(fwd, axis=-1, keepdims=True)
    moving = np.linalg.norm(vel[:, :2], axis=-1) > 0.3
    return float(np.median(np.sum(fwd[moving] * vel[moving], axis=-1)))


# ------------------------------------------------------------------------------- axes and Motion


def test_y_up_to_z_up_is_a_proper_rotation() -> None:
    A = Y_UP_TO_Z_UP
    np.testing.assert_allclose(A @ A.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(A) == pytest.approx(1.0)  # right-handed: a rotation, not a mirror
    np.testing.assert_array_equal(y_up_to_z_up(np.array([0.0, 1.0, 0.0])), [0, 0, 1])  # up -> +Z
    np.testing.assert_array_equal(y_up_to_z_up(np.array([0.0, 0.0, 1.0])), [0, -1, 0])  # CMU forward -> -Y
    np.testing.assert_array_equal(y_up_to_z_up(np.array([1.0, 0.0, 0.0])), [1, 0, 0])  # subject's left stays +X
    # Conjugated quaternions are the conjugated matrices.
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    np.testing.assert_allclose(_quat_to_mat(quat_y_up_to_z_up(q)), A @ _quat_to_mat(q) @ A.T, atol=1e-12)


def _toy(F: int = 13, fps: float = 120.0) -> Motion:
    t = np.arange(F, dtype=np.float64)
    joints = np.stack([np.stack([t, 2 * t, -t], -1), np.stack([t, t, t], -1) + 1], axis=1)  # (F, 2, 3)
    angle = np.deg2rad(5.0) * t
    rot = np.zeros((F, 2, 4))
    rot[..., 3] = 1.0
    rot[:, 1, 2], rot[:, 1, 3] = np.sin(angle / 2), np.cos(angle / 2)
    mask = np.zeros(F, dtype=bool)
    mask[6] = True
    return Motion(
        joints=joints, fps=fps, joint_names=("a", "b"), parents=[-1, 0], local_rotations=rot, glitch_mask=mask, name="toy"
    )


def test_motion_validates_and_is_read_only() -> None:
    m = _toy()
    assert (m.num_frames, m.num_joints, m.duration) == (13, 2, pytest.approx(12 / 120))
    assert not m.joints.flags.writeable and not m.glitch_mask.flags.writeable
    with pytest.raises(Exception):
        m.fps = 30.0  # frozen
    with pytest.raises(BundleBodyError, match="joint names"):
        Motion(joints=np.zeros((2, 2, 3)), fps=30, joint_names=("a",), parents=[-1, 0])
    with pytest.raises(BundleBodyError, match="parent"):
        Motion(joints=np.zeros((2, 2, 3)), fps=30, joint_names=("a", "b"), parents=[1, -1])
    with pytest.raises(BundleBodyError, match="std17"):
        Motion(joints=np.zeros((2, 2, 3)), fps=30, joint_names=("a", "b"), parents=[-1, 0], std17=np.zeros((2, 16, 3)))
    with pytest.raises(BundleBodyError, match="fps"):
        Motion(joints=np.zeros((2, 2, 3)), fps=0, joint_names=("a", "b"), parents=[-1, 0])


def test_resample_counts_and_values() -> None:
    m = _toy(F=121)
    for fps, n in ((30, 31), (10, 11), (120, 121), (50, 51), (240, 241)):
        assert m.resample(fps).num_frames == n, fps
    # Integer ratios pick frames: nothing is invented.
    np.testing.assert_array_equal(m.resample(30).joints, m.joints[::4])
    np.testing.assert_array_equal(m.resample(10).local_rotations, m.local_rotations[::12])
    # 120 -> 50: output frame 1 sits at input frame 2.4.
    r = m.resample(50)
    np.testing.assert_allclose(r.joints[1], 0.6 * m.joints[2] + 0.4 * m.joints[3], atol=1e-12)
    expected = np.array([0, 0, np.sin(np.deg2rad(6)), np.cos(np.deg2rad(6))])  # slerp: 2.4 * 5 deg about z
    assert _quat_angle_deg(r.local_rotations[1, 1], expected) < 1e-6
    # Glitch frame 6 marks the output frames within one step of it.
    assert np.flatnonzero(m.resample(30).glitch_mask).tolist() == [1, 2]  # input frames 4 and 8
    assert np.flatnonzero(_toy(F=121).resample(240).glitch_mask).tolist() == [11, 12, 13]
    assert r.fps == 50 and r.metadata["resampled_from_fps"] == 120


def test_frames_slices() -> None:
    m = _toy()
    s = m.frames(2, 8)
    assert s.num_frames == 6 and s.glitch_mask[4]
    np.testing.assert_array_equal(s.joints, m.joints[2:8])
    assert m.frames(-3).num_frames == 3
    with pytest.raises(BundleBodyError, match="empty"):
        m.frames(5, 5)


def test_glitch_rule() -> None:
    std = np.zeros((6, 17, 3))
    std[3:, 4, 0] = 0.2  # 0.2 m in one frame at 120 fps = 24 m/s
    assert np.flatnonzero(glitch_mask_from_std17(std, 120)).tolist() == [2, 3]
    assert not glitch_mask_from_std17(std, 60).any()  # 12 m/s


# --------------------------------------------------------------------------------- synthetic BVH

TINY_BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Arm
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.0333333
0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 90 0
0 0 0 90 0 90 0 0 0
"""


def test_tiny_bvh_hand_computed(tmp_path: Path) -> None:
    path = tmp_path / "tiny.bvh"
    path.write_text(TINY_BVH)
    m = read_bvh(path, unit="cm")
    assert m.joint_names == ("Hips", "Arm", "Arm_end") and m.parents.tolist() == [-1, 0, 1]
    assert m.fps == 30.0 and m.num_frames == 3
    # Frame 0, rest: a vertical chain, file +Y (cm) -> world +Z (m).
    np.testing.assert_allclose(m.joints[0], [[0, 0, 0], [0, 0, 0.10], [0, 0, 0.15]], atol=1e-12)
    # Frame 1 in file cm: root at (1, 2, 3), Rz(90) sends the arm offset (0, 10, 0) to (-10, 0, 0), so
    # Arm = (-9, 2, 3); Arm's Rx(90) sends (0, 5, 0) to (0, 0, 5), Rz(90) keeps it: end = (-9, 2, 8).
    # World (x, -z, y) in metres:
    np.testing.assert_allclose(m.joints[1], [[0.01, -0.03, 0.02], [-0.09, -0.03, 0.02], [-0.09, -0.08, 0.02]], atol=1e-12)
    # Frame 2: "Zrotation Yrotation Xrotation" is Rz Ry Rx, so Rz(90) Rx(90) (0, 10, 0) = (0, 0, 10)
    # (the other order would give (-10, 0, 0)); end = (0, 0, 15). World: (0, -0.1, 0), (0, -0.15, 0).
    np.testing.assert_allclose(m.joints[2, 1:], [[0, -0.10, 0], [0, -0.15, 0]], atol=1e-12)
    # Root rotation of frame 1, Rz(90) in file axes, is a rotation about A z = -Y in the world.
    h = np.sqrt(0.5)
    assert _quat_angle_deg(m.local_rotations[1, 0], np.array([0, -h, 0, h])) < 1e-9
    np.testing.assert_allclose(m.local_rotations[:, 2], [[0, 0, 0, 1]] * 3, atol=1e-15)  # End Site
    np.testing.assert_allclose(_fk(m), m.joints, atol=1e-12)
    assert m.std17 is None and m.metadata["unit"] == "cm"
    assert read_bvh(path, scale=0.01).joints[1] == pytest.approx(m.joints[1])
    assert read_bvh(path, unit="m").joints[1, 2, 2] == pytest.approx(100 * m.joints[1, 2, 2])


def test_bvh_custom_std17_map_and_position_channels(tmp_path: Path) -> None:
    head = TINY_BVH.split("MOTION")[0]
    head = head.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 4 Xposition Zrotation Xrotation Yrotation")
    rows = ["0 0 0 0 0 0 7 0 0 0", "1 2 3 90 0 0 7 0 90 0"]  # Arm's Xposition = 7 after the root's 6 values
    path = tmp_path / "pos.bvh"
    path.write_text(head + "MOTION\nFrames: 2\nFrame Time: 0.0333333\n" + "\n".join(rows) + "\n")
    m = read_bvh(path, unit="cm", std17_map={"pelvis": "Hips", "l_wrist": "Arm_end"})
    # Arm origin = offset (0, 10, 0) + Xposition 7 -> (7, 10, 0) cm at rest -> world (0.07, 0, 0.10).
    np.testing.assert_allclose(m.joints[0, 1], [0.07, 0, 0.10], atol=1e-12)
    assert np.isnan(m.std17[:, 1]).all() and np.allclose(m.std17[:, 13], m.joints[:, 2])
    with pytest.raises(BundleBodyError, match="std17_map"):
        read_bvh(path, unit="cm", std17_map={"pelvis": "Nope"})


# ----------------------------------------------------------------------------------- real files


@needs_data
@pytest.mark.parametrize("raw, npz", BVH_CASES)
def test_bvh_matches_npz(raw: str, npz: str) -> None:
    m = read_bvh(MOCAP / "raw" / raw, max_frames=FRAMES)
    ref = read_npz(MOCAP / "npz" / npz)
    assert m.metadata["unit"] == "cmu" and m.metadata["unit_detected"]  # 1 unit = 1/0.45 inch
    assert m.joint_names == ref.joint_names and np.array_equal(m.parents, ref.parents)
    assert m.num_frames == FRAMES and m.fps == ref.fps == 120
    joints_mm = _max_mm(m.joints, ref.joints[:FRAMES])
    std_mm = _max_mm(m.std17, ref.std17[:FRAMES])
    rot_deg = float(_quat_angle_deg(m.local_rotations, ref.local_rotations[:FRAMES]).max())
    print(f"\n{raw}: joints max {joints_mm:.4f} mm, std17 max {std_mm:.4f} mm, rotations max {rot_deg:.2e} deg")
    assert joints_mm < POS_TOL_MM and std_mm < POS_TOL_MM and rot_deg < ROT_TOL_DEG
    assert m.metadata["std17_family"] == "cmu_3dsmax"
    np.testing.assert_array_equal(m.glitch_mask, ref.glitch_mask[:FRAMES])
    np.testing.assert_allclose(_fk(m.frames(0, 40)), m.joints[:40], atol=1e-9)
    # Another unit rescales everything about the origin.
    inch = read_bvh(MOCAP / "raw" / raw, unit="inch", max_frames=5)
    np.testing.assert_allclose(inch.joints, m.joints[:5] * UNITS["inch"] / UNITS["cmu"], atol=1e-12)


@needs_data
@pytest.mark.parametrize("asf, amc, npz, scale", ASF_CASES, ids=[c[1].split("/")[1] for c in ASF_CASES])
def test_asf_amc_matches_npz(asf: str, amc: str, npz: str, scale: float | None) -> None:
    m = read_asf_amc(MOCAP / "raw" / asf, MOCAP / "raw" / amc, scale=scale, max_frames=FRAMES)
    ref = read_npz(MOCAP / "npz" / npz)
    n = min(FRAMES, ref.num_frames)
    assert m.num_frames == n and m.fps == 120
    assert m.joint_names == ref.joint_names and np.array_equal(m.parents, ref.parents)
    joints_mm = _max_mm(m.joints, ref.joints[:n])
    std_mm = _max_mm(m.std17, ref.std17[:n])
    rot_deg = float(_quat_angle_deg(m.local_rotations, ref.local_rotations[:n]).max())
    print(f"\n{amc}: joints max {joints_mm:.4f} mm, std17 max {std_mm:.4f} mm, rotations max {rot_deg:.2e} deg")
    assert joints_mm < POS_TOL_MM and std_mm < POS_TOL_MM and rot_deg < ROT_TOL_DEG
    np.testing.assert_array_equal(m.glitch_mask, ref.glitch_mask[:n])
    np.testing.assert_allclose(_fk(m.frames(0, 40)), m.joints[:40], atol=1e-9)


@needs_data
def test_hdm_bk_header_units_warn() -> None:
    # The re-export's header says length 0.45, which gives a 0.41 m leg: the reader warns.
    raw = MOCAP / "raw" / "hdm05_takes"
    with pytest.warns(UserWarning, match="unit is probably wrong"):
        m = read_asf_amc(raw / "HDM_bk_IKreexport_inches.asf", raw / "HDM_bk_walk.amc", max_frames=3)
    assert m.metadata["leg_length_m"] == pytest.approx(0.41, abs=0.01)


@needs_data
def test_index_maps_raw_files_to_npz() -> None:
    rows = {r["raw_file"]: r for r in csv.DictReader(open(MOCAP / "index.csv", newline=""))}
    for raw, npz in BVH_CASES:
        assert rows[f"data/{raw}"]["file"] == f"npz/{npz}"
    for _, amc, npz, _ in ASF_CASES:
        assert rows[f"data/{amc}"]["file"] == f"npz/{npz}"


@needs_data
@pytest.mark.parametrize(
    "path, kwargs",
    [
        ("raw/cmu_usc_csci520/07_05-walk.amc", {}),
        ("raw/hdm05_takes/HDM_bk_walk.amc", {"scale": 0.0254 / 0.45**2}),
        ("raw/cmu_bvh11/131_01.bvh", {}),
        ("npz/cmu_usc_csci520/09_06.npz", {}),
    ],
)
def test_z_up_and_right_handed(path: str, kwargs: dict) -> None:
    m = read_motion(MOCAP / path, max_frames=FRAMES, **kwargs)
    idx = STD17_NAMES.index
    up = m.std17[:, idx("head")] - m.std17[:, idx("pelvis")]
    assert np.median(up[:, 2]) > 0.4  # head above pelvis along +Z ...
    assert np.median(np.abs(up[:, :2])) < 0.15  # ... and upright
    assert np.median(m.std17[:, idx("l_ankle"), 2]) < np.median(m.std17[:, idx("pelvis"), 2]) - 0.5
    if "131_01" not in path:  # Michael-Jackson-styled walks include backward steps
        sign = _facing_sign(m)
        print(f"\n{path}: median forward speed along cross(left, up) = {sign:.2f} m/s")
        assert sign > 0.3  # walking forward: the world is right-handed (a mirror flips the sign)


@needs_data
def test_read_npz_fields() -> None:
    path = MOCAP / "npz" / "cmu_bvh11" / "131_01.npz"
    m = read_npz(path)
    with np.load(path) as raw:
        np.testing.assert_allclose(m.joints, y_up_to_z_up(raw["joints3d"].astype(np.float64)), atol=0)
        np.testing.assert_allclose(m.local_rotations, quat_y_up_to_z_up(raw["local_quat_xyzw"].astype(np.float64)), atol=0)
        np.testing.assert_array_equal(m.glitch_mask, raw["glitch_mask"])
        assert tuple(raw["std17_names"]) == STD17_NAMES
    assert (m.source, m.name, m.subject, m.fps) == ("cmu_bvh11", "131_01", "cmu_131", 120.0)
    assert m.metadata["license"].startswith("CMU") and m.metadata["raw_file"] == "data/cmu_bvh11/131_01.bvh"
    assert m.metadata["up_axis"] == "z" and m.metadata["file_up_axis"] == "y"
    # AIST++: keypoints only, no rotations, NaN toes.
    a = read_npz(MOCAP / "npz" / "aistpp" / "aist_sample.npz")
    assert a.local_rotations is None and (a.parents == -1).all() and a.fps == 60
    toes = [STD17_NAMES.index("l_toe"), STD17_NAMES.index("r_toe")]
    assert np.isnan(a.std17[:, toes]).all() and not np.isnan(np.delete(a.std17, toes, axis=1)).any()
    assert read_motion(MOCAP / "npz" / "aistpp" / "aist_sample.npz").num_frames == a.num_frames


@needs_data
def test_bvh_std17_maps_match_corpus_conversions() -> None:
    # The MotionBuilder and DAZ maps reproduce the corpus's own std17 from its joints3d.
    fbx = read_npz(MOCAP / "npz" / "cmu_isaacgymenvs_fbx" / "07_01.npz")
    idx = {n: i for i, n in enumerate(fbx.joint_names)}
    mb = np.stack([fbx.joints[:, idx[STD17_MAPS["motionbuilder"][n]]] for n in STD17_NAMES], 1)
    np.testing.assert_array_equal(mb, fbx.std17)
    # cmu_daz_retargeted files keep std17/glitch_mask at 4x the frames of joints3d: read_npz decimates
    # them (after proving std17[::4] is joints3d) and warns.
    with pytest.warns(UserWarning, match="decimated by 4"):
        daz = read_npz(MOCAP / "npz" / "cmu_daz_retargeted" / "indian_04.npz")
    idx = {n: i for i, n in enumerate(daz.joint_names)}
    dz = np.stack([daz.joints[:, idx[STD17_MAPS["daz"][n]]] for n in STD17_NAMES], 1)
    np.testing.assert_array_equal(dz, daz.std17)
    assert daz.glitch_mask.shape == (daz.num_frames,)


@needs_data
def test_find_asf() -> None:
    raw = MOCAP / "raw"
    assert find_asf(raw / "cmu_usc_csci520" / "07_05-walk.amc").name == "07-walk.asf"
    assert find_asf(raw / "cmu_usc_csci520" / "131_04-dance.amc").name == "131-dance.asf"
    assert find_asf(raw / "hdm05_takes" / "HDM_bd_03-03_01_120.amc").name == "HDM_bd.asf"
    assert find_asf(raw / "hdm05_takes" / "HDM_bk_walk.amc").name == "HDM_bk_IKreexport_inches.asf"


# ------------------------------------------------------------------------------------------ errors


def _raises_at(fn, path: Path, line: int | None = None, match: str = "") -> BundleBodyError:
    with pytest.raises(BundleBodyError, match=match) as info:
        fn()
    msg = str(info.value)
    assert str(path) in msg, msg
    if line is not None:
        assert f"{path}:{line}:" in msg, msg
    return info.value


def test_bvh_errors(tmp_path: Path) -> None:
    lines = TINY_BVH.splitlines()  # line 8: Arm's OFFSET, 9: its CHANNELS, 17: Frames, 19-21: the 3 frames
    cases = {
        "truncated_motion.bvh": ("\n".join(lines[:-1]) + "\n", 20, "ends after 2 of 3 frames"),
        "truncated_hierarchy.bvh": ("\n".join(lines[:9]) + "\n", 9, "ends inside HIERARCHY"),
        "no_motion.bvh": ("\n".join(lines[:15]) + "\n", 15, "no MOTION"),
        "bad_value.bvh": (TINY_BVH.replace("1 2 3 90", "1 2 x 90"), 20, "'x' is not a number"),
        "short_row.bvh": (TINY_BVH.replace("0 0 0 90 0 90 0 0 0", "0 0 0 90 0 90 0 0"), 21, "8 values, expected 9"),
        "bad_channel.bvh": (TINY_BVH.replace("Xrotation Yrotation\n", "Xrotation Wrotation\n"), 9, "unknown channel"),
        "bad_offset.bvh": (TINY_BVH.replace("OFFSET 0 10 0", "OFFSET 0 ten 0"), 8, "expected a number"),
        "bad_frames.bvh": (TINY_BVH.replace("Frames: 3", "Frames: three"), 17, "frame count"),
    }
    for fname, (text, line, match) in cases.items():
        path = tmp_path / fname
        path.write_text(text)
        _raises_at(lambda: read_bvh(path, unit="cm"), path, line, match)
    _raises_at(lambda: read_bvh(tmp_path / "missing.bvh"), tmp_path / "missing.bvh", match="cannot read")


@needs_data
def test_real_bvh_truncated(tmp_path: Path) -> None:
    lines = (MOCAP / "raw" / "cmu_bvh11" / "131_01.bvh").read_text(encoding="latin-1").splitlines()
    path = tmp_path / "131_01_cut.bvh"
    path.write_text("\n".join(lines[:250]) + "\n" + lines[250][:40])  # cut inside a frame's line
    _raises_at(lambda: read_bvh(path), path, 251, "values, expected")
    path.write_text("\n".join(lines[:250]) + "\n")
    err = _raises_at(lambda: read_bvh(path), path, 250, "of 994 frames")
    assert "truncated" in str(err)
    assert read_bvh(path, max_frames=20).num_frames == 20  # the frames before the cut are fine


@needs_data
def test_asf_amc_errors(tmp_path: Path) -> None:
    src = MOCAP / "raw" / "cmu_usc_csci520"
    asf_text = (src / "07-walk.asf").read_text(encoding="latin-1")
    amc_lines = (src / "07_05-walk.amc").read_text(encoding="latin-1").splitlines()
    asf = tmp_path / "07-walk.asf"
    asf.write_text(asf_text)
    amc = tmp_path / "07_05-walk.amc"
    amc.write_text("\n".join(amc_lines[:100]) + "\n")  # cut inside a frame (30 lines per frame)
    n_done = sum(1 for ln in amc_lines[:100] if ln.strip().isdigit())
    _raises_at(lambda: read_asf_amc(asf, amc), amc, 100, f"frame {n_done} lacks")
    amc.write_text("\n".join(amc_lines[:40]).replace("ltibia 43.9106", "ltibia 43.9106 1.0") + "\n")
    _raises_at(lambda: read_asf_amc(asf, amc), amc, amc_lines.index("ltibia 43.9106") + 1, "2 values, expected 1")
    amc.write_text("\n".join(amc_lines[:40]).replace("ltibia 43.9106", "ltibia 4x.9") + "\n")
    _raises_at(lambda: read_asf_amc(asf, amc), amc, amc_lines.index("ltibia 43.9106") + 1, "not a number")
    amc.write_text("\n".join(amc_lines[:40]).replace("ltibia 43.9106", "lknee 43.9106") + "\n")
    _raises_at(lambda: read_asf_amc(asf, amc), amc, None, "unknown bone 'lknee'")
    amc.write_text("\n".join(amc_lines[:3]) + "\n")  # the header only
    _raises_at(lambda: read_asf_amc(asf, amc), amc, None, "no frames")
    amc.write_text("\n".join(amc_lines[:4]) + "\n")  # frame 1's number, then nothing
    _raises_at(lambda: read_asf_amc(asf, amc), amc, 4, "frame 1 lacks head, lclavicle, lfemur, lfingers and 25 more")
    # ASF: corrupt number, truncated inside a bone, no hierarchy.
    good_amc = tmp_path / "ok.amc"
    good_amc.write_text("\n".join(amc_lines[:40]) + "\n")
    asf_lines = asf_text.splitlines()
    bad = asf_lines.copy()
    k = next(i for i, ln in enumerate(bad) if ln.strip().startswith("length 6.92462"))
    bad[k] = "     length six"
    asf.write_text("\n".join(bad) + "\n")
    _raises_at(lambda: read_asf_amc(asf, good_amc), asf, k + 1, "not a number")
    asf.write_text("\n".join(asf_lines[:30]) + "\n")
    _raises_at(lambda: read_asf_amc(asf, good_amc), asf, 30, "ends inside bone lfemur")
    cut = asf_text.index(":hierarchy")
    asf.write_text(asf_text[:cut])
    _raises_at(lambda: read_asf_amc(asf, good_amc), asf, None, "no :hierarchy")
    # AMC with a header frame count (HDM05 writer) cut at a frame boundary.
    hdm = (MOCAP / "raw" / "hdm05_takes" / "HDM_bk_walk.amc").read_text(encoding="latin-1").splitlines()
    end = hdm.index("3")  # frames 1 and 2 complete
    cut_amc = tmp_path / "HDM_bk_walk.amc"
    cut_amc.write_text("\n".join(hdm[:end]) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        hdm_asf = MOCAP / "raw" / "hdm05_takes" / "HDM_bk_IKreexport_inches.asf"
        _raises_at(lambda: read_asf_amc(hdm_asf, cut_amc), cut_amc, None, "after 2 of the 542 frames")


def test_npz_errors(tmp_path: Path) -> None:
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file at all")
    _raises_at(lambda: read_npz(junk), junk, match="not an .npz file")
    good = tmp_path / "good.npz"
    F = 5
    joints = np.zeros((F, 2, 3), np.float32)
    np.savez(good, joints3d=joints, fps=np.float32(30), joint_names=np.array(["a", "b"]), parents=np.array([-1, 0]))
    assert read_npz(good).num_frames == F
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[:200])
    _raises_at(lambda: read_npz(cut), cut, match="not an .npz file|not a readable .npz")
    # a member that declares more than a motion file may hold is refused before it is inflated
    import bundlebody.motion.npz as motion_npz

    big = tmp_path / "big.npz"
    np.savez(big, joints3d=np.zeros((F, 2, 3)), fps=30.0, extra=np.zeros(4096))
    limit = motion_npz.MAX_FILE_BYTES
    motion_npz.MAX_FILE_BYTES = 4096
    try:
        _raises_at(lambda: read_npz(big), big, match="declare .* bytes in all")
    finally:
        motion_npz.MAX_FILE_BYTES = limit
    nojoints = tmp_path / "nojoints.npz"
    np.savez(nojoints, fps=np.float32(30))
    _raises_at(lambda: read_npz(nojoints), nojoints, match="missing field 'joints3d'")
    mismatch = tmp_path / "mismatch.npz"
    np.savez(mismatch, joints3d=np.zeros((F, 2, 3)), fps=30.0, glitch_mask=np.zeros(F + 1, bool))
    _raises_at(lambda: read_npz(mismatch), mismatch, match="glitch_mask")
    assert zipfile.is_zipfile(good)
    _raises_at(lambda: read_npz(tmp_path / "absent.npz"), tmp_path / "absent.npz", match="motion file not found")
    import os

    fifo = tmp_path / "pipe.npz"
    os.mkfifo(fifo)
    _raises_at(lambda: read_npz(fifo), fifo, match="is a FIFO")


def test_read_motion_dispatch(tmp_path: Path) -> None:
    for name, match in (("x.c3d", "unknown motion file type"), ("x.asf", "skeleton without motion")):
        p = tmp_path / name
        p.write_text("")
        _raises_at(lambda: read_motion(p), p, match=match)
    (tmp_path / "a-walk.asf").write_text("")
    (tmp_path / "a-run.asf").write_text("")
    amc = tmp_path / "a_01.amc"
    amc.write_text("")
    _raises_at(lambda: read_motion(amc), amc, match="ambiguous")
    lonely = tmp_path / "sub" / "b_01.amc"
    lonely.parent.mkdir()
    lonely.write_text("")
    _raises_at(lambda: read_motion(lonely), lonely, match="no ASF skeleton")
    tiny = tmp_path / "tiny.bvh"
    tiny.write_text(TINY_BVH)
    assert read_motion(tiny, unit="cm", max_frames=2).num_frames == 2
