"""``bundlebody.motion.types`` beyond what tests/motion/test_readers.py checks: the Y-up/Z-up conversions
(exact inverses, proper rotations, a quaternion homomorphism), ``axis_rotation`` and ``rotmat_to_quat``
against independent formulas, ``std17_from_joints``, the glitch rule's edge cases, and ``Motion``'s
validation, copies, ``frames``, ``resample`` (std17, rotations, chained resampling, refusals) and
``joint_index``."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bundlebody.body.model import STD17_NAMES
from bundlebody.errors import BundleBodyError
from bundlebody.motion.types import (
    Y_UP_TO_Z_UP,
    Motion,
    axis_rotation,
    glitch_mask_from_std17,
    quat_y_up_to_z_up,
    rotmat_to_quat,
    std17_from_joints,
    y_up_to_z_up,
)


def _motion(F: int = 10, fps: float = 30.0, **kw) -> Motion:
    t = np.arange(F, dtype=np.float64)
    joints = np.stack([np.stack([t, -t, 2 * t], -1), np.stack([t, t, t], -1) + 1, np.zeros((F, 3))], axis=1) * 0.01
    return Motion(joints=joints, fps=fps, joint_names=("root", "a", "b"), parents=[-1, 0, 1], name="toy", **kw)


def _std17(F: int, fps_speed: float = 0.0) -> np.ndarray:
    t = np.arange(F, dtype=np.float64)[:, None, None]
    base = np.random.default_rng(0).uniform(-0.5, 0.5, (1, 17, 3))
    return base + t * np.array([fps_speed, 0.0, 0.0])


# ------------------------------------------------------------------------------------------------ axes


def test_y_up_to_z_up_and_its_transpose_are_exact_inverses():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(20, 3))
    back = y_up_to_z_up(p) @ Y_UP_TO_Z_UP  # the inverse map: p @ A (= A^T applied to each point)
    np.testing.assert_array_equal(back, p)  # a signed permutation: exact, not only to rounding
    np.testing.assert_array_equal(y_up_to_z_up(p), np.stack([p[:, 0], -p[:, 2], p[:, 1]], -1))
    # four quarter turns are the identity; two are a half turn about x
    A = Y_UP_TO_Z_UP
    np.testing.assert_array_equal(A @ A @ A @ A, np.eye(3))
    np.testing.assert_array_equal(A @ A, np.diag([1.0, -1.0, -1.0]))
    np.testing.assert_allclose(A, Rotation.from_rotvec([np.pi / 2, 0, 0]).as_matrix(), atol=1e-15)
    assert not Y_UP_TO_Z_UP.flags.writeable


def test_y_up_to_z_up_keeps_lengths_angles_and_handedness():
    rng = np.random.default_rng(2)
    u, v = rng.normal(size=(2, 50, 3))
    U, V = y_up_to_z_up(u), y_up_to_z_up(v)
    np.testing.assert_allclose((U * V).sum(-1), (u * v).sum(-1), atol=1e-12)
    np.testing.assert_allclose(np.cross(U, V), y_up_to_z_up(np.cross(u, v)), atol=1e-12)  # not a mirror


def test_quaternion_conversion_is_a_homomorphism_and_keeps_unit_norm():
    rng = np.random.default_rng(3)
    a, b = Rotation.random(30, random_state=4), Rotation.random(30, random_state=5)
    qa, qb = quat_y_up_to_z_up(a.as_quat()), quat_y_up_to_z_up(b.as_quat())  # scipy's quats are xyzw
    np.testing.assert_allclose(np.linalg.norm(qa, axis=-1), 1.0, atol=1e-12)
    # converting a product is the product of the converted rotations
    composed = quat_y_up_to_z_up((a * b).as_quat())
    np.testing.assert_allclose(Rotation.from_quat(composed).as_matrix(), (Rotation.from_quat(qa) * Rotation.from_quat(qb)).as_matrix(), atol=1e-12)
    # and a converted rotation maps converted points to converted points
    p = rng.normal(size=(30, 3))
    np.testing.assert_allclose(Rotation.from_quat(qa).apply(y_up_to_z_up(p)), y_up_to_z_up(a.apply(p)), atol=1e-12)
    # converting back (the inverse conjugation) recovers the quaternion exactly
    back = np.concatenate([qa[:, :3] @ Y_UP_TO_Z_UP, qa[:, 3:]], -1)
    np.testing.assert_array_equal(back, a.as_quat())


# ------------------------------------------------------------------------------------ rotation helpers


@pytest.mark.parametrize("axis, unit", [("x", [1, 0, 0]), ("y", [0, 1, 0]), ("z", [0, 0, 1])])
def test_axis_rotation_is_the_right_handed_rotation_about_the_axis(axis, unit):
    angles = np.linspace(-3.0, 3.0, 7).reshape(7, 1)  # any leading shape
    R = axis_rotation(axis, angles)
    assert R.shape == (7, 1, 3, 3)
    expected = Rotation.from_rotvec(angles.reshape(-1, 1) * np.array(unit, float)).as_matrix().reshape(7, 1, 3, 3)
    np.testing.assert_allclose(R, expected, atol=1e-12)
    # +90 degrees about z takes x to y (right-handed)
    np.testing.assert_allclose(axis_rotation("z", np.pi / 2) @ [1.0, 0, 0], [0, 1, 0], atol=1e-15)


def test_rotmat_to_quat_round_trips_with_a_non_negative_w():
    rotations = Rotation.random(40, random_state=6)
    q = rotmat_to_quat(rotations.as_matrix().reshape(8, 5, 3, 3))
    assert q.shape == (8, 5, 4) and (q[..., 3] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    expected = rotations.as_quat().reshape(8, 5, 4)
    expected = np.where(expected[..., 3:] < 0, -expected, expected)
    np.testing.assert_allclose(q, expected, atol=1e-9)
    assert rotmat_to_quat(np.zeros((0, 7, 3, 3))).shape == (0, 7, 4)


def test_std17_from_joints_picks_mapped_joints_and_leaves_the_rest_nan():
    F = 4
    joints = np.random.default_rng(7).normal(size=(F, 3, 3))
    out = std17_from_joints(joints, ("Hips", "LeftUpLeg", "Head"), {"pelvis": "Hips", "l_hip": "LeftUpLeg", "head": "Head"})
    assert out.shape == (F, 17, 3)
    for std_name, j in (("pelvis", 0), ("l_hip", 1), ("head", 2)):
        np.testing.assert_array_equal(out[:, STD17_NAMES.index(std_name)], joints[:, j])
    others = [k for k, n in enumerate(STD17_NAMES) if n not in ("pelvis", "l_hip", "head")]
    assert np.isnan(out[:, others]).all()


# -------------------------------------------------------------------------------------------- glitches


def test_the_glitch_rule_ignores_nan_and_a_speed_at_exactly_the_limit():
    std = _std17(5)
    std[2, 3] = np.nan  # a missing joint is no jump
    assert not glitch_mask_from_std17(std, 30).any()
    exact = np.zeros((4, 17, 3))
    exact[2:, 0, 0] += 0.5  # 0.5 m in one frame at 40 fps = exactly 20 m/s: not faster than the limit
    assert not glitch_mask_from_std17(exact, 40).any()
    assert glitch_mask_from_std17(exact, 40, max_speed=19.9).tolist() == [False, True, True, False]
    assert glitch_mask_from_std17(_std17(1), 30).tolist() == [False]  # one frame: nothing to compare


def test_motion_derives_its_glitch_mask_from_std17_unless_given():
    std = _std17(6)
    std[4:, 7, 2] += 1.0  # 1 m between frames 3 and 4 at 30 fps
    m = _motion(F=6, std17=std)
    assert np.flatnonzero(m.glitch_mask).tolist() == [3, 4]
    given = np.zeros(6, bool)
    given[0] = True
    assert np.flatnonzero(_motion(F=6, std17=std, glitch_mask=given).glitch_mask).tolist() == [0]
    assert not _motion(F=6).glitch_mask.any()  # no std17: all False


# -------------------------------------------------------------------------------------------- Motion


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"joints": np.zeros((4, 3))}, r"joints must be \(F, J, 3\)"),
        ({"joints": np.zeros((0, 3, 3))}, "at least one frame"),
        ({"fps": float("nan")}, "fps must be positive"),
        ({"fps": float("inf")}, "fps must be positive"),
        ({"parents": [-1, 0]}, r"parents must be \(3,\)"),
        ({"parents": [-1, 1, 0]}, "before its child"),
        ({"parents": [-2, 0, 1]}, "before its child"),
        ({"local_rotations": np.zeros((10, 3, 3))}, r"local_rotations must be \(10, 3, 4\)"),
        ({"glitch_mask": np.zeros(9, bool)}, r"glitch_mask must be \(10,\)"),
    ],
)
def test_motion_refuses_bad_fields_naming_the_sequence(changes, match):
    fields = dict(joints=_motion().joints, fps=30.0, joint_names=("root", "a", "b"), parents=[-1, 0, 1], name="walk_07")
    fields.update(changes)
    with pytest.raises(BundleBodyError, match=rf"^walk_07: .*{match}"):
        Motion(**fields)


def test_motion_copies_its_inputs_and_its_metadata():
    joints = _motion().joints.copy()
    meta = {"units": "m"}
    m = Motion(joints=joints, fps=30, joint_names=["root", "a", "b"], parents=[-1, 0, 1], metadata=meta)
    joints[0, 0, 0] = 99.0
    meta["units"] = "cm"
    assert m.joints[0, 0, 0] == 0.0 and m.metadata == {"units": "m"}
    assert m.joint_names == ("root", "a", "b") and m.parents.dtype == np.int64
    with pytest.raises(ValueError):
        m.joints[0, 0, 0] = 1.0  # read-only


def test_joint_index_finds_names_and_refuses_unknown_ones():
    m = _motion()
    assert [m.joint_index(n) for n in ("root", "a", "b")] == [0, 1, 2]
    with pytest.raises(BundleBodyError, match="toy: no joint named 'knee'"):
        m.joint_index("knee")


def test_frames_slices_every_per_frame_field_together():
    std = _std17(10)
    rot = np.tile([0.0, 0.0, 0.0, 1.0], (10, 3, 1))
    rot[:, 1] = Rotation.from_rotvec(np.c_[np.zeros(10), np.zeros(10), np.linspace(0, 1, 10)]).as_quat()
    mask = np.zeros(10, bool)
    mask[[2, 7]] = True
    m = _motion(std17=std, local_rotations=rot, glitch_mask=mask, metadata={"k": 1})
    s = m.frames(-4, None)
    np.testing.assert_array_equal(s.joints, m.joints[6:])
    np.testing.assert_array_equal(s.std17, std[6:])
    np.testing.assert_array_equal(s.local_rotations, rot[6:])
    assert s.glitch_mask.tolist() == [False, True, False, False]
    assert (s.fps, s.name, s.metadata, s.joint_names) == (30.0, "toy", {"k": 1}, m.joint_names)
    with pytest.raises(BundleBodyError, match=r"toy: frames\(20, None\) of 10 frames is empty"):
        m.frames(20)


def test_resample_at_the_same_rate_is_the_same_motion():
    m = _motion()
    assert m.resample(30.0) is m


@pytest.mark.parametrize("fps", [0.0, -10.0, float("nan"), float("inf")])
def test_resample_refuses_a_rate_that_is_not_positive_and_finite(fps):
    with pytest.raises(BundleBodyError, match="toy: resample fps must be positive"):
        _motion().resample(fps)


def test_resample_refuses_a_rate_whose_frames_would_not_fit_in_memory(monkeypatch):
    """A hostile rate (``--fps 1e9``) is refused with the frame count before anything is allocated; the bound is
    on bytes, so the same motion resamples fine under it."""
    import bundlebody.motion.types as types

    with pytest.raises(BundleBodyError, match=r"toy: resampling 10 frames at 30 fps to 1e\+09 fps makes 300,000,001 frames"):
        _motion().resample(1e9)
    m = _motion()
    monkeypatch.setattr(types, "MAX_RESAMPLE_BYTES", 4 * m.joints[0].nbytes * 19)  # 19 frames at 60 fps fit, not 20
    assert m.resample(60.0).num_frames == 19
    monkeypatch.setattr(types, "MAX_RESAMPLE_BYTES", 4 * m.joints[0].nbytes * 18)
    with pytest.raises(BundleBodyError, match="makes 19 frames"):
        m.resample(60.0)


def test_resample_interpolates_std17_and_slerps_rotations_between_the_nearest_frames():
    F = 9
    std = _std17(F, fps_speed=0.01)
    angles = np.deg2rad(4.0) * np.arange(F)
    rot = np.tile([0.0, 0.0, 0.0, 1.0], (F, 3, 1))
    rot[:, 2] = Rotation.from_rotvec(np.c_[angles, np.zeros(F), np.zeros(F)]).as_quat()
    m = _motion(F=F, fps=40.0, std17=std, local_rotations=rot)
    r = m.resample(25.0)  # ratio 1.6: output frame k at input frame 1.6 k
    assert r.num_frames == 6  # 0, 1.6, 3.2, 4.8, 6.4, 8.0
    np.testing.assert_allclose(r.std17[2], 0.8 * std[3] + 0.2 * std[4], atol=1e-12)
    np.testing.assert_allclose(r.joints[5], m.joints[8], atol=1e-12)  # the last input frame, exactly reached
    got = Rotation.from_quat(r.local_rotations[:, 2]).as_rotvec()[:, 0]
    np.testing.assert_allclose(np.rad2deg(got), 4.0 * 1.6 * np.arange(6), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(r.local_rotations, axis=-1), 1.0, atol=1e-12)
    assert r.duration == pytest.approx(5 / 25.0)


def test_resampling_twice_remembers_the_original_rate():
    m = _motion(F=25, fps=120.0)
    twice = m.resample(60.0).resample(30.0)
    assert twice.metadata["resampled_from_fps"] == 120.0
    np.testing.assert_array_equal(twice.joints, m.resample(30.0).joints)
    assert "resampled_from_fps" not in m.metadata  # the original is untouched


def test_upsampling_keeps_every_input_frame_and_marks_glitches_within_one_input_step():
    mask = np.zeros(5, bool)
    mask[2] = True
    m = _motion(F=5, fps=10.0, glitch_mask=mask)
    r = m.resample(20.0)  # output frame k at input frame k / 2
    assert r.num_frames == 9
    np.testing.assert_allclose(r.joints[::2], m.joints, atol=1e-12)
    np.testing.assert_allclose(r.joints[3], 0.5 * (m.joints[1] + m.joints[2]), atol=1e-12)
    assert np.flatnonzero(r.glitch_mask).tolist() == [3, 4, 5]  # input positions 1.5, 2, 2.5
