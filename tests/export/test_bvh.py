"""``bundlebody.export.bvh``: the ZYX Euler decomposition and the BVH document of a skeleton motion.

``euler_zyx_deg`` is checked against scipy's intrinsic ZYX angles and by recomposing ``Rz Ry Rx`` (also at
gimbal lock). ``bvh_text`` is checked on a small hand-made ``SkeletonMotion`` (a branching tree whose bone
indices are not in depth-first order, so the channel columns must follow the hierarchy, not the indices):
the document is parsed back by the project's own reader (``bundlebody.motion.bvh.read_bvh``) and its joint
and end-site positions compared with forward kinematics written here. The end-to-end export of a real fit
(``write_bvh`` through ``export_fits``) is in ``test_export.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bundlebody.export.bvh import CM_PER_M, bvh_text, euler_zyx_deg
from bundlebody.export.skeleton import SkeletonMotion
from bundlebody.motion.bvh import read_bvh
from bundlebody.motion.types import Y_UP_TO_Z_UP, axis_rotation, rotmat_to_quat

# parents: 0 -> (1, 2); 1 -> (3, 5); 2 -> 4. Depth first: 0, 1, 3, 5, 2, 4.
PARENTS = np.array([-1, 0, 0, 1, 2, 1])
NAMES = ("hips", "spine", "left_leg", "head", "left_foot", "arm")
DEPTH_FIRST = [0, 1, 3, 5, 2, 4]
LEAVES = (3, 4, 5)


def _zyx(z, y, x) -> np.ndarray:
    z, y, x = (np.deg2rad(np.asarray(a, dtype=np.float64)) for a in (z, y, x))
    return axis_rotation("z", z) @ axis_rotation("y", y) @ axis_rotation("x", x)


def _skeleton(T: int = 5, seed: int = 0, root_z_deg: np.ndarray | None = None) -> SkeletonMotion:
    rng = np.random.default_rng(seed)
    B = len(NAMES)
    offsets = rng.uniform(-0.3, 0.3, (B, 3))
    offsets[0] = 0.0  # the root's offset is 0 (its head is the root position)
    rest = np.zeros((B, 3))
    for b in range(1, B):
        rest[b] = rest[PARENTS[b]] + offsets[b]
    local = Rotation.random(T * B, random_state=seed).as_matrix().reshape(T, B, 3, 3)
    if root_z_deg is not None:
        local[:, 0] = axis_rotation("z", np.deg2rad(root_z_deg))
    root = rng.uniform(-1.0, 1.0, (T, 3))
    end_sites = {b: rng.uniform(-0.1, 0.1, 3) for b in LEAVES if b != 5}  # bone 5 has no end site entry: zero
    return SkeletonMotion(
        names=NAMES, parents=PARENTS, offsets=offsets, rest_heads=rest, end_sites=end_sites,
        end_site_names={b: "tip" for b in end_sites}, local_rotations=local, root_positions=root,
        heads=np.zeros((T, B, 3)), to_world=np.eye(3), model_to_world=np.eye(3), up="y",
    )  # fmt: skip


def _forward(skel: SkeletonMotion) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Heads ``(T, B, 3)`` and end sites ``{leaf: (T, 3)}`` by the usual BVH kinematics, in file (Y-up) axes."""
    T, B = skel.local_rotations.shape[:2]
    G = np.zeros((T, B, 3, 3))
    heads = np.zeros((T, B, 3))
    for b in range(B):  # parents come first
        p = skel.parents[b]
        if p < 0:
            G[:, b] = skel.local_rotations[:, b]
            heads[:, b] = skel.root_positions
        else:
            G[:, b] = G[:, p] @ skel.local_rotations[:, b]
            heads[:, b] = heads[:, p] + G[:, p] @ skel.offsets[b]
    ends = {b: heads[:, b] + G[:, b] @ skel.end_sites.get(b, np.zeros(3)) for b in LEAVES}
    return heads, ends


def _write(tmp_path, skel, fps=30.0, scale=CM_PER_M, name="clip.bvh"):
    path = tmp_path / name
    path.write_text(bvh_text(skel, fps, scale))
    return path


# ----------------------------------------------------------------------------------------- euler_zyx_deg


def test_euler_zyx_matches_scipy_and_recomposes_random_rotations():
    R = Rotation.random(200, random_state=1).as_matrix()
    angles = euler_zyx_deg(R)
    assert angles.shape == (200, 3)
    np.testing.assert_allclose(angles, Rotation.from_matrix(R).as_euler("ZYX", degrees=True), atol=1e-9)
    np.testing.assert_allclose(_zyx(angles[:, 0], angles[:, 1], angles[:, 2]), R, atol=1e-12)
    assert (np.abs(angles[:, 1]) <= 90.0).all() and (np.abs(angles[:, [0, 2]]) <= 180.0).all()


def test_euler_zyx_gives_back_the_angles_it_was_built_from():
    z, y, x = np.meshgrid([-170.0, -45.0, 0.0, 30.0, 179.0], [-89.0, -20.0, 0.0, 60.0, 89.0], [-120.0, 0.0, 10.0, 175.0])
    angles = euler_zyx_deg(_zyx(z.ravel(), y.ravel(), x.ravel()))
    np.testing.assert_allclose(angles, np.stack([z.ravel(), y.ravel(), x.ravel()], 1), atol=1e-9)


@pytest.mark.parametrize("y", [90.0, -90.0])
def test_euler_zyx_at_gimbal_lock_puts_the_rest_in_z(y):
    R = _zyx([10.0, -75.0, 140.0], [y] * 3, [35.0, 20.0, -60.0])
    angles = euler_zyx_deg(R)
    np.testing.assert_array_equal(angles[:, 2], 0.0)
    np.testing.assert_allclose(angles[:, 1], y, atol=1e-6)
    np.testing.assert_allclose(_zyx(angles[:, 0], angles[:, 1], angles[:, 2]), R, atol=1e-9)


def test_euler_zyx_keeps_leading_dimensions():
    R = Rotation.random(20, random_state=2).as_matrix().reshape(4, 5, 3, 3)
    angles = euler_zyx_deg(R)
    assert angles.shape == (4, 5, 3)
    np.testing.assert_allclose(angles.reshape(20, 3), euler_zyx_deg(R.reshape(20, 3, 3)), atol=0)


# ---------------------------------------------------------------------------------------------- bvh_text


def test_bvh_text_parses_back_to_the_same_joint_and_end_site_positions(tmp_path):
    skel = _skeleton(T=6, seed=3)
    motion = read_bvh(_write(tmp_path, skel), unit="cm")
    heads, ends = _forward(skel)
    expected_names = []
    for b in DEPTH_FIRST:
        expected_names.append(NAMES[b])
        if b in LEAVES:
            expected_names.append(f"{NAMES[b]}_end")
    assert list(motion.joint_names) == expected_names
    assert motion.num_frames == 6
    for b in range(len(NAMES)):
        got = motion.joints[:, motion.joint_index(NAMES[b])]
        np.testing.assert_allclose(got, heads[:, b] @ Y_UP_TO_Z_UP.T, atol=1e-6, err_msg=NAMES[b])
    for b, end in ends.items():
        got = motion.joints[:, motion.joint_index(f"{NAMES[b]}_end")]
        np.testing.assert_allclose(got, end @ Y_UP_TO_Z_UP.T, atol=1e-6, err_msg=f"{NAMES[b]} end site")
    # the reader's parents follow the hierarchy
    for b in range(1, len(NAMES)):
        assert motion.joint_names[motion.parents[motion.joint_index(NAMES[b])]] == NAMES[PARENTS[b]]


def test_bvh_text_local_rotations_are_the_skeletons(tmp_path):
    skel = _skeleton(T=4, seed=4)
    motion = read_bvh(_write(tmp_path, skel), unit="cm")
    A = Y_UP_TO_Z_UP
    for b in range(len(NAMES)):
        want = rotmat_to_quat(A @ skel.local_rotations[:, b] @ A.T)
        got = motion.local_rotations[:, motion.joint_index(NAMES[b])]
        same = np.minimum(np.abs(got - want).max(-1), np.abs(got + want).max(-1))  # q and -q are one rotation
        assert same.max() < 1e-7, (NAMES[b], same.max())


def test_bvh_text_channels_offsets_and_frame_time(tmp_path):
    skel = _skeleton(T=3, seed=5)
    text = bvh_text(skel, 25.0)
    assert "Frame Time: 0.04000000\n" in text and "Frames: 3\n" in text
    assert text.count("CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation") == 1
    assert text.count("CHANNELS 3 Zrotation Yrotation Xrotation") == len(NAMES) - 1
    assert text.count("End Site") == len(LEAVES)
    motion = read_bvh(_write(tmp_path, skel, fps=25.0), unit="cm")
    assert motion.fps == 25.0 and motion.metadata["frame_time"] == pytest.approx(0.04)
    # offsets are written in centimetres: read as cm they are the skeleton's (the reader gives metres, Z up)
    for b in range(1, len(NAMES)):
        got = motion.metadata["offsets"][motion.joint_index(NAMES[b])]
        np.testing.assert_allclose(got, skel.offsets[b] @ Y_UP_TO_Z_UP.T, atol=1e-8, err_msg=NAMES[b])
    # one motion line per frame with 6 + 3 (B - 1) values
    rows = text.split("Frame Time: 0.04000000\n", 1)[1].strip().splitlines()
    assert len(rows) == 3 and all(len(r.split()) == 6 + 3 * (len(NAMES) - 1) for r in rows)


def test_bvh_text_scale_sets_the_file_unit(tmp_path):
    skel = _skeleton(T=3, seed=6)
    in_cm = read_bvh(_write(tmp_path, skel, name="cm.bvh"), unit="cm")
    in_m = read_bvh(_write(tmp_path, skel, scale=1.0, name="m.bvh"), unit="m")
    np.testing.assert_allclose(in_m.joints, in_cm.joints, atol=2e-6)
    first_row = bvh_text(skel, 30.0, scale=1000.0).split("Frame Time:", 1)[1].splitlines()[1].split()
    np.testing.assert_allclose([float(v) for v in first_row[:3]], skel.root_positions[0] * 1000.0, atol=1e-6)


def test_bvh_text_unwraps_a_root_spinning_past_180_degrees(tmp_path):
    spin = np.arange(0.0, 721.0, 30.0)  # two full turns about the file's z axis
    skel = _skeleton(T=len(spin), seed=7, root_z_deg=spin)
    text = bvh_text(skel, 30.0)
    rows = text.split("Frame Time:", 1)[1].strip().splitlines()[1:]
    z = np.array([float(r.split()[3]) for r in rows])  # the root's Zrotation channel
    np.testing.assert_allclose(z, spin, atol=1e-6)
    for r in rows:  # every other channel of the root's rotation stays zero
        np.testing.assert_allclose([float(v) for v in r.split()[4:6]], 0.0, atol=1e-6)
    # unwrapping changes no pose: the positions still match the kinematics
    motion = read_bvh(_write(tmp_path, skel), unit="cm")
    heads, _ = _forward(skel)
    got = motion.joints[:, [motion.joint_index(n) for n in NAMES]]
    np.testing.assert_allclose(got, heads @ Y_UP_TO_Z_UP.T, atol=1e-6)
