"""`bundlebody export`: root motion, BVH, glTF/GLB, CSV, npz (project copy and SMPL-style), bad inputs.

The fits files come from the real pipeline (synthetic clip -> ``fit_keypoints(solver="none")`` ->
``write_fit``). Every check reads the exported file back with an independent reader: the project's BVH
reader (``bundlebody.motion.bvh``), a minimal GLB/glTF reader written here, ``csv`` and ``np.load``;
positions are compared with the body models' own full forward passes, not with the exporter's kinematics.
"""

from __future__ import annotations

import csv
import json
import struct
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from npz_files import rewrite_npz  # noqa: E402

from smpl_synthetic import synthetic_smpl_body  # noqa: E402

from bundlebody.body.anny import ANNY_STD17_BONES  # noqa: E402
from bundlebody.body.model import COCO17_NAMES  # noqa: E402
from bundlebody.body.rotations import quat_xyzw_to_rotmat, rotvec_to_rotmat  # noqa: E402
from bundlebody.config import PRESETS  # noqa: E402
from bundlebody.errors import BundleBodyError  # noqa: E402
from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence  # noqa: E402
from bundlebody.export.api import export_fits, load_clip  # noqa: E402
from bundlebody.export.root_motion import camera_to_world, default_focal, root_translation  # noqa: E402
from bundlebody.fitting import fit_keypoints  # noqa: E402
from bundlebody.io.fits import read_fits, write_fit  # noqa: E402
from bundlebody.motion.bvh import read_bvh  # noqa: E402
from bundlebody.motion.types import Y_UP_TO_Z_UP  # noqa: E402

T_FRAMES = 8
FPS = 25.0


def _fit_file(body, directory: Path, frames: int, seed: int, fps: float | None = FPS) -> Path:
    g = torch.Generator().manual_seed(seed)
    poses = smooth_pose_sequence(frames, len(body.optimised_bones), g)
    clip = make_clip(body, poses, seed=seed)
    keypoints = torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1)
    fit = fit_keypoints(body, keypoints, clip.image_size, PRESETS["h36m"], "none", init=clip.init)
    npz, _ = write_fit(directory, fit, body, fps=fps)
    return npz


@pytest.fixture(scope="session")
def anny_fits(tmp_path_factory, anny32) -> Path:
    return _fit_file(anny32, tmp_path_factory.mktemp("anny_fit"), T_FRAMES, seed=3)


@pytest.fixture(scope="session")
def smpl_body(tmp_path_factory):
    return synthetic_smpl_body(tmp_path_factory.mktemp("smpl_model"), 24)


@pytest.fixture(scope="session")
def smpl_fits(tmp_path_factory, smpl_body) -> Path:
    return _fit_file(smpl_body, tmp_path_factory.mktemp("smpl_fit"), 6, seed=5)


def _export(fits: Path, fmt: str, out: Path, body, **kw):
    return export_fits(fits, fmt, out, body_for=lambda clip: body, **kw)


def _truth_world(body, clip, up: str, keypoint_set: str = "std17") -> np.ndarray:
    """The body model's own full forward (with the exported root translation), in the ``up`` world."""
    with torch.no_grad():
        out = body.forward(
            torch.as_tensor(clip.shape, dtype=body.dtype),
            torch.as_tensor(clip.pose, dtype=body.dtype),
            torch.as_tensor(clip.root_translation, dtype=body.dtype),
            keypoint_set,
        )
    return out, camera_to_world(up)


# ------------------------------------------------------------------------------------------- root motion


def test_root_motion_reprojects_the_root_and_scales_with_focal():
    camera = np.array([[200.0, 225.0, 225.0], [100.0, 300.0, 150.0], [400.0, 0.0, 450.0]])
    size = (450.0, 300.0)
    assert default_focal(size) == 450.0
    t = root_translation(camera, size)
    np.testing.assert_allclose(t[:, 2], 450.0 / camera[:, 0])
    # A pinhole camera (f, image centre) projects the root exactly where the weak-perspective camera put it.
    f, c = 450.0, np.array([225.0, 150.0])
    np.testing.assert_allclose(f * t[:, :2] / t[:, 2:] + c, camera[:, 1:], atol=1e-9)
    # The focal length only sets the depth: x = (tx - cx) / s and y = (ty - cy) / s do not depend on it.
    np.testing.assert_allclose(root_translation(camera, size, focal=900.0), t * [1.0, 1.0, 2.0])
    with pytest.raises(BundleBodyError, match="frame 1"):
        root_translation(np.array([[200.0, 1.0, 1.0], [0.0, 1.0, 1.0]]), size)
    with pytest.raises(BundleBodyError, match="--focal"):
        root_translation(camera, size, focal=-1.0)


# ---------------------------------------------------------------------------------------------------- BVH


@pytest.mark.parametrize("up", ["y", "z"])
def test_bvh_round_trip_reproduces_joint_positions(anny_fits, anny32, tmp_path, up):
    out = tmp_path / f"clip_{up}.bvh"
    result = _export(anny_fits, "bvh", out, anny32, up=up)
    assert result.paths == [out]
    motion = read_bvh(out, unit="cm")  # the project's reader: Y-up file axes -> its Z-up world
    clip = load_clip(anny_fits)
    assert motion.num_frames == T_FRAMES and motion.fps == FPS
    assert set(anny32.optimised_bones) <= set(motion.joint_names)
    forward, A = _truth_world(anny32, clip, up)
    to_reader = Y_UP_TO_Z_UP @ A  # camera frame -> the reader's axes
    truth = forward.keypoints.double().numpy() @ to_reader.T  # Anny's own std17 bone heads
    checked = 0
    for k, bone in enumerate(ANNY_STD17_BONES):
        joint = bone if bone in motion.joint_names else None
        if bone in ("foot.L", "foot.R"):
            joint = f"lowerleg01.{bone[-1]}_end"  # the shank's end site is the ankle
        if bone in ("wrist.L", "wrist.R"):
            joint = f"lowerarm01.{bone[-1]}_end"
        if joint is None:
            continue
        err = np.abs(motion.joints[:, motion.joint_index(joint)] - truth[:, k]).max()
        assert err < 1e-3, (joint, err)
        checked += 1
    assert checked >= 13
    # Every joint also matches the fit's own kinematics (rig FK + root translation).
    from bundlebody.export.skeleton import skeleton_motion

    skel = skeleton_motion(clip, anny32, up)
    for b, name in enumerate(skel.names):
        np.testing.assert_allclose(motion.joints[:, motion.joint_index(name)], skel.heads[:, b] @ Y_UP_TO_Z_UP.T, atol=1e-3)


def test_bvh_decimate_and_unknown_fps(anny32, tmp_path):
    fits = _fit_file(anny32, tmp_path / "nofps", 5, seed=1, fps=None)
    out = tmp_path / "d.bvh"
    result = _export(fits, "bvh", out, anny32, decimate=2)
    motion = read_bvh(out, unit="cm")
    assert motion.num_frames == 3  # frames 0, 2, 4
    assert motion.fps == 15.0  # 30 fps assumed, halved
    assert any("assumed 30 fps" in note for note in result.notes)
    full = read_bvh(_export(fits, "bvh", tmp_path / "f.bvh", anny32).paths[0], unit="cm")
    np.testing.assert_allclose(motion.joints, full.joints[::2], atol=1e-6)


# ---------------------------------------------------------------------------------------------- glTF / GLB

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def read_glb(path: Path) -> tuple[dict, bytes]:
    data = path.read_bytes()
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and version == 2 and length == len(data)
    json_len, json_type = struct.unpack_from("<II", data, 12)
    assert json_type == 0x4E4F534A and json_len % 4 == 0
    doc = json.loads(data[20 : 20 + json_len].decode("utf-8"))
    offset = 20 + json_len
    bin_len, bin_type = struct.unpack_from("<II", data, offset)
    assert bin_type == 0x004E4942 and bin_len % 4 == 0 and offset + 8 + bin_len == len(data)
    blob = data[offset + 8 : offset + 8 + bin_len]
    assert doc["buffers"][0]["byteLength"] <= bin_len and "uri" not in doc["buffers"][0]
    return doc, blob


def accessor(doc: dict, blob: bytes, index: int) -> np.ndarray:
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = np.dtype(_COMPONENT[acc["componentType"]])
    width = _WIDTH[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    assert start % 4 == 0 and "byteStride" not in view
    assert view["byteLength"] == acc["count"] * width * dtype.itemsize
    assert start + view["byteLength"] <= doc["buffers"][0]["byteLength"]
    values = np.frombuffer(blob, dtype=dtype, count=acc["count"] * width, offset=start).reshape(acc["count"], width)
    if "min" in acc:
        np.testing.assert_array_equal(np.array(acc["min"], dtype=dtype), values.min(0))
        np.testing.assert_array_equal(np.array(acc["max"], dtype=dtype), values.max(0))
    return values


def _check_document(doc: dict, blob: bytes, frames: int, bones: int) -> dict:
    assert doc["asset"]["version"] == "2.0"
    for i in range(len(doc["accessors"])):
        accessor(doc, blob, i)  # every accessor consistent with its view and its min/max
    nodes = doc["nodes"]
    parent = {}
    for i, node in enumerate(nodes):
        for c in node.get("children", []):
            assert c not in parent, "a node with two parents"
            parent[c] = i
    skin = doc["skins"][0]
    assert len(skin["joints"]) == bones
    for j in skin["joints"]:  # every joint hangs (acyclically) under the skin's skeleton root
        seen, n = set(), j
        while n != skin["skeleton"]:
            assert n not in seen and n in parent
            seen.add(n)
            n = parent[n]
    assert all(n not in parent for n in doc["scenes"][0]["nodes"])
    prim = doc["meshes"][0]["primitives"][0]
    positions = accessor(doc, blob, prim["attributes"]["POSITION"])
    V = positions.shape[0]
    for key in ("NORMAL", "JOINTS_0", "WEIGHTS_0"):
        assert doc["accessors"][prim["attributes"][key]]["count"] == V
    normals = accessor(doc, blob, prim["attributes"]["NORMAL"])
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    joints = accessor(doc, blob, prim["attributes"]["JOINTS_0"]).astype(np.int64)
    weights = accessor(doc, blob, prim["attributes"]["WEIGHTS_0"])
    assert weights.dtype == np.float32 and (weights >= 0).all()
    np.testing.assert_allclose(weights.sum(1, dtype=np.float32), 1.0, atol=2e-7)
    assert joints.max() < bones
    live = np.where(weights > 0, joints, -1 - np.arange(4))  # non-zero influences name distinct joints
    assert (np.sort(live, 1)[:, 1:] != np.sort(live, 1)[:, :-1]).all()
    assert (joints[weights == 0] == 0).all()  # unused slots name joint 0 (validator practice)
    indices = accessor(doc, blob, prim["indices"])
    assert doc["accessors"][prim["indices"]]["componentType"] == 5125 and indices.max() < V
    assert doc["accessors"][prim["indices"]]["count"] % 3 == 0
    ibm = accessor(doc, blob, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    assert ibm.shape[0] == bones
    anim = doc["animations"][0]
    paths = {(ch["target"]["node"], ch["target"]["path"]) for ch in anim["channels"]}
    assert {(j, "rotation") for j in skin["joints"]} <= paths and (skin["skeleton"], "translation") in paths
    for sampler in anim["samplers"]:
        assert doc["accessors"][sampler["input"]]["count"] == frames
        assert doc["accessors"][sampler["output"]]["count"] == frames
    times = accessor(doc, blob, anim["samplers"][0]["input"])[:, 0]
    assert (np.diff(times) > 0).all()
    return {"positions": positions, "joints": joints, "weights": weights, "ibm": ibm, "parent": parent, "times": times}


def _skin_frame(doc: dict, blob: bytes, parts: dict, frame: int) -> np.ndarray:
    """Posed vertices of ``frame`` from the file alone: animated TRS -> joint matrices -> linear blend skinning."""
    nodes = doc["nodes"]
    anim = doc["animations"][0]
    trs = {i: (np.array(n.get("translation", [0, 0, 0]), float), np.array(n.get("rotation", [0, 0, 0, 1]), float))
           for i, n in enumerate(nodes)}  # fmt: skip
    for ch in anim["channels"]:
        value = accessor(doc, blob, anim["samplers"][ch["sampler"]]["output"])[frame].astype(np.float64)
        t, r = trs[ch["target"]["node"]]
        trs[ch["target"]["node"]] = (value, r) if ch["target"]["path"] == "translation" else (t, value)
    world: dict[int, np.ndarray] = {}

    def matrix(i: int) -> np.ndarray:
        if i not in world:
            t, q = trs[i]
            local = np.eye(4)
            local[:3, :3] = quat_xyzw_to_rotmat(torch.as_tensor(q)).numpy()
            local[:3, 3] = t
            world[i] = (matrix(parts["parent"][i]) if i in parts["parent"] else np.eye(4)) @ local
        return world[i]

    skin = doc["skins"][0]
    joint_mats = np.stack([matrix(j) @ parts["ibm"][k] for k, j in enumerate(skin["joints"])])  # (B, 4, 4)
    v = np.concatenate([parts["positions"].astype(np.float64), np.ones((len(parts["positions"]), 1))], 1)
    blended = np.einsum("vk,vkij->vij", parts["weights"].astype(np.float64), joint_mats[parts["joints"]])
    return np.einsum("vij,vj->vi", blended, v)[:, :3]


def test_glb_parses_and_skins_like_the_body_model(anny_fits, anny32, tmp_path):
    out = tmp_path / "clip.glb"
    _export(anny_fits, "glb", out, anny32)
    doc, blob = read_glb(out)
    B = len(anny32.optimised_bones)
    parts = _check_document(doc, blob, T_FRAMES, B)
    assert [doc["nodes"][j]["name"] for j in doc["skins"][0]["joints"]] == list(anny32.optimised_bones)
    clip = load_clip(anny_fits)
    np.testing.assert_allclose(parts["times"], np.arange(T_FRAMES) / FPS, atol=1e-6)
    assert doc["cameras"][0]["perspective"]["aspectRatio"] == pytest.approx(clip.image_size[0] / clip.image_size[1])
    forward, A = _truth_world(anny32, clip, "y")
    truth = forward.vertices.double().numpy() @ A.T
    for frame in (0, T_FRAMES - 1):
        err = np.linalg.norm(_skin_frame(doc, blob, parts, frame) - truth[frame], axis=1)
        # 4 influences and skinning from the reference pose: sub-millimetre on average, centimetres at worst.
        assert err.mean() < 1e-3 and err.max() < 0.03, (err.mean(), err.max())


def test_gltf_text_and_bin(anny_fits, anny32, tmp_path):
    out = tmp_path / "clip.gltf"
    result = _export(anny_fits, "gltf", out, anny32, decimate=3)
    assert result.paths == [out, tmp_path / "clip.bin"]
    doc = json.loads(out.read_text())
    blob = (tmp_path / doc["buffers"][0]["uri"]).read_bytes()
    assert doc["buffers"][0]["byteLength"] == len(blob) and len(blob) % 4 == 0
    _check_document(doc, blob, len(range(0, T_FRAMES, 3)), len(anny32.optimised_bones))


# ------------------------------------------------------------------------------------------- CSV and npz


def test_csv_has_one_row_per_frame(anny_fits, tmp_path):
    out = tmp_path / "k.csv"
    export_fits(anny_fits, "csv", out)  # no body model needed
    with out.open(newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    assert len(body) == T_FRAMES and all(len(r) == 1 + 1 + 51 for r in rows)
    assert header[:5] == ["frame", "time_s", "nose_x", "nose_y", "nose_z"]
    assert header[-1] == f"{COCO17_NAMES[-1]}_z"
    values = np.array(body, dtype=np.float64)
    np.testing.assert_array_equal(values[:, 0], np.arange(T_FRAMES))
    np.testing.assert_allclose(values[:, 1], np.arange(T_FRAMES) / FPS, atol=1e-6)
    data = read_fits(anny_fits)
    t = root_translation(data["camera"], data["image_size"])
    np.testing.assert_allclose(values[:, 2:].reshape(T_FRAMES, 17, 3), data["keypoints3d"] + t[:, None], atol=2e-6)
    export_fits(anny_fits, "csv", tmp_path / "z.csv", up="z")
    z = np.loadtxt(tmp_path / "z.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(z[:, 2:].reshape(T_FRAMES, 17, 3), values[:, 2:].reshape(T_FRAMES, 17, 3) @ camera_to_world("z").T, atol=3e-6)


def test_npz_copy_and_smpl_refusal_for_anny(anny_fits, tmp_path):
    out = tmp_path / "copy.npz"
    result = export_fits(anny_fits, "npz", out, decimate=2)
    assert result.paths == [out]
    assert any("not available" in n and "'anny'" in n for n in result.notes)
    original, copy = read_fits(anny_fits), read_fits(out)
    assert set(original) <= set(copy)
    np.testing.assert_array_equal(copy["pose"], original["pose"][::2])
    np.testing.assert_array_equal(copy["export_frame_index"], np.arange(0, T_FRAMES, 2))
    assert float(copy["fps"]) == FPS / 2 and copy["export_root_translation"].shape == (T_FRAMES // 2, 3)
    np.testing.assert_array_equal(copy["shape"], original["shape"])
    with pytest.raises(BundleBodyError, match="not available.*'anny'"):
        export_fits(anny_fits, "smpl", tmp_path / "s.npz")
    assert not (tmp_path / "s.npz").exists()


def _smpl_fk(poses: np.ndarray, trans: np.ndarray, rest: np.ndarray, parents) -> np.ndarray:
    """Textbook SMPL joint kinematics: world rotation G_c = G_p R_c, J_c = J_p + G_p (rest_c - rest_p), root + trans."""
    R = rotvec_to_rotmat(torch.as_tensor(poses.reshape(poses.shape[0], -1, 3))).numpy()
    T, J = R.shape[:2]
    G, P = np.empty((T, J, 3, 3)), np.empty((T, J, 3))
    for c, p in enumerate(parents):
        if p < 0:
            G[:, c], P[:, c] = R[:, c], rest[c] + trans
        else:
            G[:, c] = G[:, p] @ R[:, c]
            P[:, c] = P[:, p] + G[:, p] @ (rest[c] - rest[p])
    return P


@pytest.mark.parametrize("up", ["y", "z"])
def test_smpl_style_npz_reproduces_the_model(smpl_fits, smpl_body, tmp_path, up):
    result = _export(smpl_fits, "npz", tmp_path / "copy.npz", smpl_body, up=up)
    assert result.paths == [tmp_path / "copy.npz", tmp_path / "copy.smpl.npz"]
    with np.load(result.paths[1], allow_pickle=False) as z:
        smpl = {k: z[k] for k in z.files}
    clip = load_clip(smpl_fits)
    assert smpl["poses"].shape == (clip.frames, 72) and smpl["trans"].shape == (clip.frames, 3)
    assert float(smpl["mocap_framerate"]) == FPS and str(smpl["up_axis"]) == up
    np.testing.assert_allclose(smpl["betas"], clip.shape)
    rest = smpl_body.rest_joints(torch.as_tensor(smpl["betas"])).numpy()
    joints = _smpl_fk(smpl["poses"], smpl["trans"], rest, smpl_body.bone_parents)
    D = rotvec_to_rotmat(torch.as_tensor(clip.pose))
    _, H = smpl_body._kinematics(D, torch.as_tensor(rest), torch.as_tensor(clip.root_translation))
    np.testing.assert_allclose(joints, H.numpy() @ camera_to_world(up).T, atol=1e-6)


def test_smpl_fit_without_its_model_file(smpl_fits, tmp_path):
    from typer.testing import CliRunner

    from bundlebody.cli import app

    runner = CliRunner()
    bad = runner.invoke(app, ["export", str(smpl_fits), "--format", "bvh", "--out", str(tmp_path / "s.bvh")])
    assert bad.exit_code == 2 and "--model" in bad.output and not (tmp_path / "s.bvh").exists()
    ok = runner.invoke(app, ["export", str(smpl_fits), "--format", "npz", "--out", str(tmp_path / "c.npz")])
    assert ok.exit_code == 0 and "SMPL-style npz not written" in ok.output and "--model" in ok.output
    assert (tmp_path / "c.npz").exists() and not (tmp_path / "c.smpl.npz").exists()


def test_smpl_fit_exports_bvh_and_glb(smpl_fits, smpl_body, tmp_path):
    motion = read_bvh(_export(smpl_fits, "bvh", tmp_path / "s.bvh", smpl_body).paths[0], unit="cm")
    clip = load_clip(smpl_fits)
    forward, A = _truth_world(smpl_body, clip, "y")
    truth = forward.keypoints.numpy() @ (Y_UP_TO_Z_UP @ A).T  # std17 of SMPL = joints
    np.testing.assert_allclose(motion.joints[:, motion.joint_index("pelvis")], truth[:, 0], atol=1e-3)
    np.testing.assert_allclose(motion.joints[:, motion.joint_index("left_knee")], truth[:, 2], atol=1e-3)
    doc, blob = read_glb(_export(smpl_fits, "glb", tmp_path / "s.glb", smpl_body).paths[0])
    _check_document(doc, blob, clip.frames, 24)


# ------------------------------------------------------------------------------------------- bad inputs


def test_bad_inputs_name_the_file_and_key(anny_fits, tmp_path):
    other = rewrite_npz(anny_fits, tmp_path / "v3.npz", format_version=np.array(3))  # a version from the future
    with pytest.raises(BundleBodyError, match=r"v3\.npz.*version 3"):
        export_fits(other, "csv", tmp_path / "o.csv")
    for key in ("camera", "image_size", "body_model"):
        missing = rewrite_npz(anny_fits, tmp_path / f"no_{key}.npz", **{key: None})
        with pytest.raises(BundleBodyError, match=rf"no_{key}\.npz.*missing key '{key}'"):
            export_fits(missing, "csv", tmp_path / "o.csv")
    data = read_fits(anny_fits)
    empty = rewrite_npz(
        anny_fits, tmp_path / "empty.npz",
        pose=data["pose"][:0], camera=data["camera"][:0], keypoints3d=data["keypoints3d"][:0],
    )  # fmt: skip
    with pytest.raises(BundleBodyError, match=r"empty\.npz.*'pose' has 0 frames"):
        export_fits(empty, "bvh", tmp_path / "o.bvh", body_for=lambda clip: pytest.fail("no body for an empty track"))
    with pytest.raises(BundleBodyError, match="not found"):
        export_fits(tmp_path / "nothing.npz", "csv")
    with pytest.raises(BundleBodyError, match="--format"):
        export_fits(anny_fits, "fbx")
    with pytest.raises(BundleBodyError, match="--decimate"):
        export_fits(anny_fits, "csv", tmp_path / "o.csv", decimate=0)
    with pytest.raises(BundleBodyError, match="--up"):
        export_fits(anny_fits, "glb", tmp_path / "o.glb", up="z")
    nan = data["camera"].copy()
    nan[3, 0] = np.nan
    with pytest.raises(BundleBodyError, match=r"'camera'.*index 3"):
        export_fits(rewrite_npz(anny_fits, tmp_path / "nan.npz", camera=nan), "csv", tmp_path / "o.csv")
    assert not list(tmp_path.glob("o.*")) and not list(tmp_path.glob(".*.tmp"))


def test_cli_export(anny_fits, tmp_path):
    from typer.testing import CliRunner

    from bundlebody.cli import app

    runner = CliRunner()
    out = tmp_path / "cli.bvh"
    ok = runner.invoke(app, ["export", str(anny_fits), "--format", "bvh", "--out", str(out), "--focal", "900", "--up", "z"])
    assert ok.exit_code == 0, ok.output
    assert f"wrote {out}" in ok.output and read_bvh(out, unit="cm").num_frames == T_FRAMES
    bad = runner.invoke(app, ["export", str(anny_fits), "--format", "smpl", "--out", str(tmp_path / "s.npz")])
    assert bad.exit_code == 2 and "'anny'" in bad.output
    v2 = rewrite_npz(anny_fits, tmp_path / "v2.npz", format_version=np.array(7))
    bad = runner.invoke(app, ["export", str(v2), "--format", "csv"])
    assert bad.exit_code == 2 and "version 7" in bad.output


def test_a_perspective_fit_exports_with_its_own_focal_and_reprojects_exactly(anny32, tmp_path):
    """A fit made with a perspective camera stores focal_px; the exported root translation is that camera's
    root, so the camera-frame keypoints (root-relative + translation) project through a plain pinhole of
    that focal onto the fit's own 2D keypoints. An explicit --focal still wins."""
    from bundlebody.camera import perspective_project

    g = torch.Generator().manual_seed(11)
    clip = make_clip(anny32, smooth_pose_sequence(6, len(anny32.optimised_bones), g), seed=11, focal_px=500.0)
    keypoints = torch.cat([clip.keypoints_2d, clip.confidences[..., None]], -1)
    fit = fit_keypoints(anny32, keypoints, clip.image_size, PRESETS["h36m"], "none", init=clip.init, focal_px=500.0)
    npz, summary = write_fit(tmp_path / "persp", fit, anny32, fps=FPS)
    data = read_fits(npz)
    assert float(data["focal_px"]) == pytest.approx(500.0)
    assert json.loads(summary.read_text())["focal_px"] == pytest.approx(500.0)
    exported = load_clip(npz)
    assert exported.focal == pytest.approx(500.0) and any("fit's own focal" in n for n in exported.notes)
    X = torch.as_tensor(data["keypoints3d"], dtype=torch.float64) + torch.as_tensor(exported.root_translation)[:, None]
    centre = torch.tensor(clip.image_size, dtype=torch.float64) / 2
    uv = perspective_project(X, 500.0, centre).numpy()
    np.testing.assert_allclose(uv, data["keypoints2d"], atol=1e-2)  # float32 storage
    assert load_clip(npz, focal=900.0).focal == 900.0
    # a weak-perspective fit stores NaN and keeps the assumed default
    assert np.isnan(read_fits(_fit_file(anny32, tmp_path / "weak", 4, seed=2))["focal_px"])
