"""SMPL-family models from user files: chumpy-free loading, full SMPL vs a textbook reference, the fast path.

Every model here is synthetic and random (``smpl_synthetic``); no real SMPL file is used or needed.
"""

from __future__ import annotations

import os
import pickle
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from smpl_synthetic import FACE_IDS, dense_arrays, synthetic_arrays, write_chumpy_pickle, write_npz  # noqa: E402

from bundlebody.body.model import COCO17_NAMES, STD17_NAMES, BodyModel  # noqa: E402
from bundlebody.body.rig import pose_rig, rig_jacobians, rig_keypoints  # noqa: E402
from bundlebody.body.smpl import SmplBody, load_smpl_arrays  # noqa: E402
from bundlebody.errors import BundleBodyError  # noqa: E402

OFFICIAL_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f", "J")
C = np.diag([1.0, -1.0, -1.0])  # SMPL axes -> camera axes

# Independent of the module under test: COCO limb joints and std17 joints as SMPL joint indices.
COCO_LIMB_JOINTS = {
    "left_shoulder": 16, "right_shoulder": 17, "left_elbow": 18, "right_elbow": 19, "left_wrist": 20,
    "right_wrist": 21, "left_hip": 1, "right_hip": 2, "left_knee": 4, "right_knee": 5, "left_ankle": 7,
    "right_ankle": 8,
}  # fmt: skip
STD17_JOINTS = (0, 1, 4, 7, 10, 2, 5, 8, 11, 12, 15, 16, 18, 20, 17, 19, 21)


@pytest.fixture(scope="module")
def arrays():
    return synthetic_arrays(24)


@pytest.fixture(scope="module")
def files(arrays, tmp_path_factory):
    folder = tmp_path_factory.mktemp("smpl")
    return {
        "pkl": write_chumpy_pickle(arrays, folder / "SYNTH_SMPL.pkl"),
        "pkl_py2": write_chumpy_pickle(arrays, folder / "SYNTH_SMPL_PY2.pkl", python2_names=True),
        "npz": write_npz(arrays, folder / "SYNTH_SMPL.npz"),
        "folder": folder,
    }


def _inputs(body, T=3, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    shape = torch.randn(body.shape_dim, generator=g, dtype=dtype)
    pose = 0.4 * torch.randn(T, len(body.optimised_bones), 3, generator=g, dtype=dtype)
    translation = torch.randn(T, 3, generator=g, dtype=dtype)
    return shape, pose, translation


def reference_smpl(arrays, betas, pose, translation):
    """Textbook SMPL (Loper et al. 2015) with 4x4 transforms, looped, in SMPL axes, then mapped to the camera.

    ``pose (T, B, 3)``: the root's rotation is in camera axes, the other B-1 are local SMPL-axes rotations;
    joints past B stay at rest. Returns vertices ``(T, N, 3)`` and posed joints ``(T, J, 3)``, camera frame.
    """
    vt, W = arrays["v_template"], arrays["weights"]
    JR = arrays["J_regressor"].toarray() if hasattr(arrays["J_regressor"], "toarray") else arrays["J_regressor"]
    kintree = arrays["kintree_table"].astype(np.int64)
    N, J = W.shape
    parents = [-1] + [int(p) for p in kintree[0, 1:]]
    v_shaped = vt + arrays["shapedirs"][:, :, : len(betas)] @ betas
    joints = JR @ v_shaped
    all_verts, all_joints = [], []
    for t in range(pose.shape[0]):
        local = np.zeros((J, 3))
        local[: pose.shape[1]] = pose[t]
        R = [Rotation.from_rotvec(local[j]).as_matrix() for j in range(J)]
        R[0] = C @ R[0] @ C  # the root rotation expressed in SMPL axes
        features = np.concatenate([(R[j] - np.eye(3)).ravel() for j in range(1, J)])
        v_posed = v_shaped + arrays["posedirs"] @ features
        G = np.zeros((J, 4, 4))
        for j in range(J):
            step = np.eye(4)
            step[:3, :3] = R[j]
            step[:3, 3] = joints[j] - (joints[parents[j]] if j else 0.0)
            G[j] = step if j == 0 else G[parents[j]] @ step
        G_rel = G.copy()
        for j in range(J):
            G_rel[j, :3, 3] -= G[j, :3, :3] @ joints[j]
        verts = np.zeros((N, 3))
        for v in range(N):
            Tv = np.einsum("j,jab->ab", W[v], G_rel)
            verts[v] = Tv[:3, :3] @ v_posed[v] + Tv[:3, 3]
        all_verts.append((verts - joints[0]) @ C.T + translation[t])
        all_joints.append((G[:, :3, 3] - joints[0]) @ C.T + translation[t])
    return np.stack(all_verts), np.stack(all_joints)


def reference_keypoints(verts, joints, face_ids, keypoint_set):
    if keypoint_set == "std17":
        return joints[:, list(STD17_JOINTS)]
    return np.stack(
        [verts[:, face_ids[n]] if n in face_ids else joints[:, COCO_LIMB_JOINTS[n]] for n in COCO17_NAMES], axis=1
    )


# ------------------------------------------------------------------ loading


def test_loader_chumpy_pickle_and_npz_agree(arrays, files):
    expected = dense_arrays(arrays, betas=10)
    loaded = {kind: load_smpl_arrays(files[kind]) for kind in ("pkl", "pkl_py2", "npz")}
    assert "chumpy" not in sys.modules and "chumpy.ch" not in sys.modules
    for kind, got in loaded.items():
        for key in OFFICIAL_KEYS:
            assert isinstance(got[key], np.ndarray), (kind, key)
            assert got[key].shape == expected[key].shape, (kind, key)
            np.testing.assert_array_equal(got[key], expected[key], err_msg=f"{kind} {key}")
        assert got["bs_style"] == "lbs" and got["bs_type"] == "lrotmin"
    got = loaded["pkl"]
    assert got["v_template"].shape == (500, 3) and got["shapedirs"].shape == (500, 3, 10)
    assert got["posedirs"].shape == (500, 3, 207) and got["J_regressor"].shape == (24, 500)
    assert got["weights"].shape == (500, 24) and got["kintree_table"].shape == (2, 24)
    assert int(got["kintree_table"][0, 0]) == 4294967295
    # the Select really picked the first 10 of 300 columns
    np.testing.assert_array_equal(got["shapedirs"], arrays["shapedirs"][:, :, :10])


def test_models_from_pickle_and_npz_are_identical(files):
    outs = []
    for kind in ("pkl", "pkl_py2", "npz"):
        body = SmplBody(files[kind], face_vertex_ids=FACE_IDS, dtype=torch.float64)
        shape, pose, translation = _inputs(body, T=2)
        outs.append(body.forward(shape, pose, translation).vertices)
    assert torch.equal(outs[0], outs[1]) and torch.equal(outs[0], outs[2])


def test_protocol_and_metadata(files):
    body = SmplBody(files["pkl"], face_vertex_ids=FACE_IDS)
    assert isinstance(body, BodyModel)
    assert body.name == "smpl" and body.dtype == torch.float32
    assert body.bone_names[:4] == ("pelvis", "left_hip", "right_hip", "spine1") and len(body.bone_names) == 24
    assert body.bone_parents[:5] == (-1, 0, 0, 0, 1)
    assert body.optimised_bones == body.bone_names
    assert body.shape_names == tuple(f"beta{i}" for i in range(10)) and body.shape_dim == 10
    lo, hi = body.native_shape_range
    assert torch.all(torch.isinf(lo) & (lo < 0)) and torch.all(torch.isinf(hi) & (hi > 0))
    z = torch.randn(10)
    assert torch.equal(body.native_shape(z), z) and torch.equal(body.shape_from_native(z), z)
    assert body.keypoint_sets == {"coco17": COCO17_NAMES, "std17": STD17_NAMES}
    assert SmplBody(files["pkl"], face_vertex_ids=FACE_IDS, num_betas=4).shape_dim == 4
    assert SmplBody(files["pkl"], face_vertex_ids=FACE_IDS, num_betas=50).shape_dim == 10  # the file has 10
    out = body.forward(torch.zeros(10), torch.zeros(2, 24, 3), keypoint_set="std17")
    assert out.vertices.shape == (2, 500, 3) and out.keypoints.shape == (2, 17, 3)
    assert out.vertices.dtype == torch.float32 and out.faces.dtype == torch.int64 and out.faces.shape == (1000, 3)


def test_families_by_joint_count(tmp_path):
    smplh = SmplBody(write_npz(synthetic_arrays(52), tmp_path / "h.npz"), face_vertex_ids=FACE_IDS)
    assert smplh.family == "smplh" and len(smplh.bone_names) == 52 and len(smplh.optimised_bones) == 22
    assert smplh.bone_names[22] == "left_index1" and smplh.bone_parents[22] == 20
    smplx = SmplBody(write_chumpy_pickle(synthetic_arrays(55), tmp_path / "x.pkl"), face_vertex_ids=FACE_IDS)
    assert smplx.family == "smplx" and smplx.bone_names[22:25] == ("jaw", "left_eyeball", "right_eyeball")
    assert len(smplx.optimised_bones) == 22 and smplx.optimised_bones[-1] == "right_wrist"
    # SMPL-X keeps expressions after the shape basis: 300 shape columns of >= 400, else 10.
    a = dense_arrays(synthetic_arrays(55, n_shape=400), betas=400)
    assert SmplBody.from_arrays(a, num_betas=20, face_vertex_ids=FACE_IDS).shape_dim == 20
    a["shapedirs"] = a["shapedirs"][:, :, :20]
    assert SmplBody.from_arrays(a, num_betas=20, face_vertex_ids=FACE_IDS).shape_dim == 10


@pytest.mark.parametrize(
    ("joints", "n", "ids"), [(24, 6890, (332, 2800, 6260, 583, 4071)), (55, 10475, (9120, 9448, 9929, 6, 616))]
)
def test_default_face_vertices(joints, n, ids):
    a = dense_arrays(synthetic_arrays(joints, n_vertices=n, n_shape=10, pose_correctives=False))
    body = SmplBody.from_arrays(a, dtype=torch.float64)
    out = body.forward(torch.zeros(10), 0.3 * torch.ones(1, len(body.optimised_bones), 3, dtype=torch.float64))
    torch.testing.assert_close(out.keypoints[0, :5], out.vertices[0, list(ids)], rtol=0, atol=0)


# ------------------------------------------------------------------ full forward


def test_zero_pose_is_upright_facing_camera_and_translation_is_the_root(files):
    body = SmplBody(files["pkl"], face_vertex_ids=FACE_IDS)
    t = torch.tensor([[0.3, -0.2, 4.0]])
    kp = body.forward(torch.zeros(10), torch.zeros(1, 24, 3), t).keypoints[0]
    names = COCO17_NAMES
    nose, ankle = kp[names.index("nose")], kp[names.index("left_ankle")]
    ls, rs = kp[names.index("left_shoulder")], kp[names.index("right_shoulder")]
    assert nose[1] < ankle[1] - 1.0  # y down
    assert ls[0] > rs[0]  # the subject's left is on the image right
    assert nose[2] < 0.5 * (ls[2] + rs[2])  # the nose is nearer the camera
    std = body.forward(torch.zeros(10), 0.5 * torch.ones(1, 24, 3), t, keypoint_set="std17").keypoints[0]
    torch.testing.assert_close(std[STD17_NAMES.index("pelvis")], t[0], rtol=0, atol=1e-6)


@pytest.mark.parametrize("joints", [24, 52, 55])
def test_forward_matches_textbook_smpl(joints, tmp_path):
    a = synthetic_arrays(joints, seed=joints)
    path = write_chumpy_pickle(a, tmp_path / "m.pkl")
    ref = dense_arrays(a, betas=10)
    for dtype, tol in ((torch.float64, 1e-10), (torch.float32, 1e-5)):
        body = SmplBody(path, face_vertex_ids=FACE_IDS, dtype=dtype)
        shape, pose, translation = _inputs(body, T=2, seed=1)
        verts, posed_joints = reference_smpl(ref, shape.numpy(), pose.numpy(), translation.numpy())
        for keypoint_set in ("coco17", "std17"):
            out = body.forward(shape, pose, translation, keypoint_set=keypoint_set)
            np.testing.assert_allclose(out.vertices.double().numpy(), verts, rtol=0, atol=tol)
            expected = reference_keypoints(verts, posed_joints, FACE_IDS, keypoint_set)
            np.testing.assert_allclose(out.keypoints.double().numpy(), expected, rtol=0, atol=tol)


def test_forward_gradients(files):
    body = SmplBody(files["npz"], face_vertex_ids=FACE_IDS, dtype=torch.float64, num_betas=3)
    shape, pose, translation = _inputs(body, T=1, seed=2)
    inputs = tuple(x.clone().requires_grad_(True) for x in (shape, pose, translation))
    assert torch.autograd.gradcheck(lambda s, p, t: body.forward(s, p, t).keypoints, inputs)


# ------------------------------------------------------------------ fast path


@pytest.mark.parametrize("joints", [24, 52, 55])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fast_path_equals_forward_without_correctives(joints, dtype):
    a = dense_arrays(synthetic_arrays(joints, seed=joints, pose_correctives=False))
    body = SmplBody.from_arrays(a, face_vertex_ids=FACE_IDS, dtype=dtype)
    shape, pose, translation = _inputs(body, T=4, seed=3, dtype=dtype)
    for keypoint_set in ("coco17", "std17"):
        rig = body.keypoint_rig(shape, keypoint_set, shape_derivatives=False)
        assert rig.bone_count == len(body.optimised_bones) and rig.names == body.keypoint_sets[keypoint_set]
        fast = rig_keypoints(rig, pose, translation)
        full = body.forward(shape, pose, translation, keypoint_set).keypoints
        torch.testing.assert_close(fast, full, rtol=0, atol=1e-5)


def test_fast_path_differs_from_forward_by_the_pose_corrective_only(arrays):
    a = dense_arrays(arrays)
    body = SmplBody.from_arrays(a, face_vertex_ids=FACE_IDS, dtype=torch.float64)
    shape, pose, translation = _inputs(body, T=3, seed=4)
    rig = body.keypoint_rig(shape, "coco17", shape_derivatives=False)
    fast = rig_keypoints(rig, pose, translation)
    full = body.forward(shape, pose, translation).keypoints
    face = list(FACE_IDS.values())  # keypoints 0..4 are these vertices, the rest are joints
    torch.testing.assert_close(fast[:, 5:], full[:, 5:], rtol=0, atol=1e-10)
    # the corrective of each face vertex, skinned with the bones' posed orientations
    R = torch.tensor(Rotation.from_rotvec(pose.reshape(-1, 3).numpy()).as_matrix()).reshape(3, 24, 9)
    features = (R[:, 1:] - torch.eye(3).reshape(9)).reshape(3, -1)
    corrective = torch.einsum("vxp,tp->tvx", torch.tensor(a["posedirs"][face]), features)  # (T, 5, 3)
    M = pose_rig(rig, pose, translation).orientations  # (T, 24, 3, 3), all bones optimised for SMPL
    skinned = torch.einsum("vb,tbxy,tvy->tvx", torch.tensor(a["weights"][face]), M, corrective)
    assert skinned.abs().max() > 1e-3  # the synthetic correctives are not negligible
    torch.testing.assert_close(full[:, :5] - fast[:, :5], skinned, rtol=0, atol=1e-10)


@pytest.mark.parametrize("joints", [24, 52])
def test_rig_jacobians_match_autograd(joints):
    a = dense_arrays(synthetic_arrays(joints, seed=5, pose_correctives=False))
    body = SmplBody.from_arrays(a, face_vertex_ids=FACE_IDS, dtype=torch.float64, num_betas=6)
    shape, pose, translation = _inputs(body, T=2, seed=6)
    T = pose.shape[0]
    frames = torch.arange(T)
    for keypoint_set in ("coco17", "std17"):
        rig = body.keypoint_rig(shape, keypoint_set)
        jac = rig_jacobians(rig, pose, translation)
        torch.testing.assert_close(jac.keypoints, rig_keypoints(rig, pose, translation), rtol=0, atol=1e-12)
        d_pose = torch.autograd.functional.jacobian(lambda p: rig_keypoints(rig, p, translation), pose)
        torch.testing.assert_close(jac.d_pose, d_pose[frames, :, :, frames], rtol=0, atol=1e-10)
        d_trans = torch.autograd.functional.jacobian(lambda t: rig_keypoints(rig, pose, t), translation)
        for t in range(T):
            torch.testing.assert_close(jac.d_translation, d_trans[t, :, :, t], rtol=0, atol=1e-12)
        # shape: against autograd of the full model (equal to the fast path without correctives)
        d_shape = torch.autograd.functional.jacobian(
            lambda s: body.forward(s, pose, translation, keypoint_set).keypoints, shape
        )
        torch.testing.assert_close(jac.d_shape, d_shape, rtol=0, atol=1e-10)
        # and against autograd through the rig itself
        d_shape_rig = torch.autograd.functional.jacobian(
            lambda s: rig_keypoints(body.keypoint_rig(s, keypoint_set, differentiable=True), pose, translation), shape
        )
        torch.testing.assert_close(jac.d_shape, d_shape_rig, rtol=0, atol=1e-10)


# ------------------------------------------------------------------ errors


def test_missing_file(tmp_path):
    with pytest.raises(BundleBodyError, match=r"nope\.pkl.*not found"):
        SmplBody(tmp_path / "nope.pkl")
    with pytest.raises(BundleBodyError, match="not a file"):
        SmplBody(tmp_path)


def test_corrupt_files(tmp_path, files):
    garbage = tmp_path / "garbage.pkl"
    garbage.write_bytes(os.urandom(2000))
    truncated = tmp_path / "truncated.pkl"
    truncated.write_bytes(Path(files["pkl"]).read_bytes()[:5000])
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    not_npz = tmp_path / "notes.npz"
    with zipfile.ZipFile(not_npz, "w") as zf:
        zf.writestr("readme.txt", "hello")
    for path in (garbage, truncated, empty, not_npz):
        with pytest.raises(BundleBodyError, match="not a readable SMPL model file") as info:
            SmplBody(path)
        assert path.name in str(info.value)
    a_list = tmp_path / "list.pkl"
    a_list.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(BundleBodyError, match=r"list\.pkl.*not an SMPL model file"):
        SmplBody(a_list)


@pytest.mark.parametrize("kind", ["pkl", "npz"])
@pytest.mark.parametrize("key", ["weights", "posedirs", "kintree_table"])
def test_missing_key_names_file_and_key(arrays, tmp_path, kind, key):
    path = tmp_path / f"no_{key}.{kind}"
    (write_chumpy_pickle if kind == "pkl" else write_npz)(arrays, path, drop=(key,))
    with pytest.raises(BundleBodyError, match=rf"no_{key}\.{kind}.*missing key '{key}'"):
        SmplBody(path)


def test_wrong_shapes_are_named(arrays, tmp_path):
    cases = {
        "posedirs": lambda a: a.update(posedirs=a["posedirs"][:, :, :100]),
        "weights": lambda a: a.update(weights=a["weights"][:, :20]),
        "v_template": lambda a: a.update(v_template=a["v_template"][:, :2]),
        "J_regressor": lambda a: a.update(J_regressor=a["J_regressor"][:23]),
    }
    for key, damage in cases.items():
        a = dense_arrays(arrays)
        damage(a)
        path = tmp_path / f"bad_{key}.npz"
        np.savez(path, **{k: np.asarray(v) for k, v in a.items()})
        with pytest.raises(BundleBodyError, match=rf"bad_{key}\.npz.*key '{key}'"):
            SmplBody(path)
    a = dense_arrays(arrays)
    a["kintree_table"] = a["kintree_table"].copy()
    a["kintree_table"][0, 3] = 7  # a parent after its child
    with pytest.raises(BundleBodyError, match="kintree_table"):
        SmplBody.from_arrays(a, source="reordered.npz")


def test_bad_face_vertices_and_keypoint_set(arrays, files):
    with pytest.raises(BundleBodyError, match=r"SYNTH_SMPL\.pkl.*face_vertex_ids"):
        SmplBody(files["pkl"])  # 500 vertices: the usual SMPL face vertex ids do not exist
    body = SmplBody(files["pkl"], face_vertex_ids=FACE_IDS)
    with pytest.raises(BundleBodyError, match="h36m"):
        body.forward(torch.zeros(10), torch.zeros(1, 24, 3), keypoint_set="h36m")


class _Dangerous:
    def __init__(self, target: Path) -> None:
        self.target = target

    def __reduce__(self):
        return (os.remove, (str(self.target),))


def test_pickle_globals_outside_the_model_layout_never_run(arrays, tmp_path):
    """A pickle that would call os.remove loads inertly; the key holding it is dropped or reported."""
    marker = tmp_path / "marker"
    marker.write_text("still here")
    base = dense_arrays(arrays)
    extra = tmp_path / "extra.pkl"
    extra.write_bytes(pickle.dumps({**base, "evil": _Dangerous(marker)}, protocol=2))
    loaded = load_smpl_arrays(extra)
    assert marker.exists() and "evil" not in loaded and "weights" in loaded
    required = tmp_path / "required.pkl"
    required.write_bytes(pickle.dumps({**base, "weights": _Dangerous(marker)}, protocol=2))
    with pytest.raises(BundleBodyError, match=r"required\.pkl.*'weights' cannot be read.*(posix|os)\.remove"):
        load_smpl_arrays(required)
    assert marker.exists()


def test_cleaned_pickle_and_npz_with_pickled_objects(arrays, tmp_path):
    """A chumpy-free py3 pickle (sparse J_regressor kept) and an npz holding a sparse object array load too."""
    expected = dense_arrays(arrays)
    plain = {k: v for k, v in dense_arrays(arrays).items()}
    plain["J_regressor"] = arrays["J_regressor"]  # a real scipy csc matrix
    cleaned = tmp_path / "cleaned.pkl"
    cleaned.write_bytes(pickle.dumps(plain, protocol=4))
    objects = tmp_path / "objects.npz"
    np.savez(objects, **{**plain, "joint2num": np.array({"pelvis": 0}, dtype=object)})
    for path in (cleaned, objects):
        got = load_smpl_arrays(path)
        for key in OFFICIAL_KEYS:
            np.testing.assert_array_equal(got[key], expected[key], err_msg=f"{path.name} {key}")
