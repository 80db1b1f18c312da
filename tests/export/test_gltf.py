"""``bundlebody.export.gltf``: vertex normals, quaternion sign continuity, the GLB container, and what
``build_gltf`` / ``write_gltf`` put in the buffer.

The helpers are checked against analytic answers (a regular tetrahedron, two triangles of known areas) and
invariants. ``build_gltf`` runs on a real fit of a small synthetic SMPL-format model
(``tests/smpl_synthetic.py``); every accessor is decoded from the binary buffer and compared with the arrays
computed here from the body model and the skeleton motion, min/max included. The GLB chunk layout is
parsed by hand. (Skinning the file back against the body model's own forward pass is in ``test_export.py``.)
"""

from __future__ import annotations

import json
import math
import struct
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from smpl_synthetic import synthetic_smpl_body  # noqa: E402

from bundlebody.body.rotations import quat_xyzw_to_rotmat  # noqa: E402
from bundlebody.config import PRESETS  # noqa: E402
from bundlebody.eval.synthetic import make_clip, smooth_pose_sequence  # noqa: E402
from bundlebody.export.api import load_clip  # noqa: E402
from bundlebody.export.gltf import (  # noqa: E402
    GLB_BIN,
    GLB_JSON,
    GLB_MAGIC,
    build_gltf,
    continuous_quaternions,
    glb_bytes,
    vertex_normals,
    write_gltf,
)
from bundlebody.export.skeleton import folded_vertex_weights, rest_mesh, skeleton_motion, top_influences  # noqa: E402
from bundlebody.fitting import fit_keypoints  # noqa: E402
from bundlebody.io.fits import write_fit  # noqa: E402

T_FRAMES = 5
IMAGE = (640.0, 360.0)
_DTYPE = {5121: np.uint8, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}


@pytest.fixture(scope="module")
def body(tmp_path_factory):
    return synthetic_smpl_body(tmp_path_factory.mktemp("smpl_model"), 24)


@pytest.fixture(scope="module")
def clip(tmp_path_factory, body):
    poses = smooth_pose_sequence(T_FRAMES, len(body.optimised_bones), torch.Generator().manual_seed(2))
    synthetic = make_clip(body, poses, seed=2, image_size=IMAGE)
    keypoints = torch.cat([synthetic.keypoints_2d, synthetic.confidences[..., None]], -1)
    fit = fit_keypoints(body, keypoints, synthetic.image_size, PRESETS["h36m"], "none", init=synthetic.init)
    npz, _ = write_fit(tmp_path_factory.mktemp("fit") / "walk", fit, body, fps=24.0)
    return load_clip(npz, focal=500.0)


def _accessor(doc: dict, blob: bytes, index: int) -> np.ndarray:
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = np.dtype(_DTYPE[acc["componentType"]])
    width = _WIDTH[acc["type"]]
    assert view["byteLength"] == acc["count"] * width * dtype.itemsize
    return np.frombuffer(blob, dtype, acc["count"] * width, view["byteOffset"]).reshape(acc["count"], width)


# ------------------------------------------------------------------------------------------ vertex_normals


def test_vertex_normals_of_a_regular_tetrahedron_point_away_from_its_centre():
    v = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])
    faces = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])  # counter-clockwise seen from outside
    n = vertex_normals(v, faces)
    np.testing.assert_allclose(n, v / np.sqrt(3.0), atol=1e-12)


def test_vertex_normals_are_weighted_by_triangle_area():
    # vertex 0 is shared by a triangle in z = 0 (normal +z, area 2) and one in x = 0 (normal +x, area 0.5)
    v = np.array([[0.0, 0, 0], [2.0, 0, 0], [0.0, 2, 0], [0.0, 1, 0], [0.0, 0, 1]])
    faces = np.array([[0, 1, 2], [0, 3, 4]])
    n = vertex_normals(v, faces)
    np.testing.assert_allclose(n[0], np.array([0.5, 0.0, 2.0]) / np.hypot(0.5, 2.0), atol=1e-12)
    np.testing.assert_allclose(n[1], [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(n[4], [1.0, 0.0, 0.0], atol=1e-12)


def test_vertex_normals_of_an_unused_or_degenerate_vertex_point_up():
    v = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0], [5.0, 5, 5], [2.0, 0, 0], [3.0, 0, 0]])
    faces = np.array([[0, 1, 2], [1, 4, 5]])  # vertex 3 in no face; 4, 5 only in a zero-area triangle
    n = vertex_normals(v, faces)
    for i in (3, 4, 5):
        np.testing.assert_array_equal(n[i], [0.0, 1.0, 0.0])
    np.testing.assert_allclose(n[0], [0.0, 0.0, 1.0], atol=1e-12)
    assert np.isfinite(n).all()


# ------------------------------------------------------------------------------------ continuous_quaternions


def test_continuous_quaternions_flip_signs_only_and_leave_the_input_alone():
    rng = np.random.default_rng(0)
    base = np.cumsum(rng.normal(0.0, 0.2, (30, 3, 4)), axis=0) + np.array([0.0, 0.0, 0.0, 1.0])
    base /= np.linalg.norm(base, axis=-1, keepdims=True)
    signs = rng.choice([-1.0, 1.0], size=(30, 3, 1))
    q = base * signs
    before = q.copy()
    out = continuous_quaternions(q)
    np.testing.assert_array_equal(q, before)  # not modified in place
    np.testing.assert_array_equal(out[0], q[0])  # the first frame is kept
    assert ((out[1:] * out[:-1]).sum(-1) >= 0).all()
    ratio = (out * q).sum(-1)  # each output is +q or -q
    np.testing.assert_allclose(np.abs(ratio), 1.0, atol=1e-12)
    np.testing.assert_allclose(out, q * np.sign(ratio)[..., None], atol=0)


# --------------------------------------------------------------------------------------------- glb_bytes


def test_glb_container_layout_padding_and_lengths():
    doc = {"asset": {"version": "2.0"}, "extras": {"name": "Zoë walks ✓"}}  # multi-byte UTF-8
    blob = bytes(range(1, 6))  # 5 bytes: needs 3 bytes of zero padding
    data = glb_bytes(doc, blob)
    magic, version, total = struct.unpack_from("<III", data, 0)
    assert (magic, version, total) == (GLB_MAGIC, 2, len(data)) and data[:4] == b"glTF"
    json_len, json_type = struct.unpack_from("<II", data, 12)
    assert json_type == GLB_JSON and json_len % 4 == 0
    text = data[20 : 20 + json_len]
    raw = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    assert text[: len(raw)] == raw and set(text[len(raw) :]) <= {0x20} and len(text) - len(raw) < 4
    assert json.loads(text.decode("utf-8")) == doc
    bin_len, bin_type = struct.unpack_from("<II", data, 20 + json_len)
    assert bin_type == GLB_BIN and bin_len == 8
    chunk = data[28 + json_len :]
    assert len(chunk) == bin_len and chunk == blob + b"\0\0\0"
    assert len(data) % 4 == 0


def test_glb_refuses_non_finite_numbers_rather_than_write_invalid_json():
    with pytest.raises(ValueError):
        glb_bytes({"asset": {"version": "2.0"}, "extras": {"bad": float("nan")}}, b"")


# -------------------------------------------------------------------------------------------- build_gltf


def test_buffer_views_are_aligned_inside_the_buffer_and_do_not_overlap(clip, body):
    doc, blob = build_gltf(clip, body)
    assert doc["buffers"] == [{"byteLength": len(blob)}] and len(blob) % 4 == 0
    spans = sorted((v["byteOffset"], v["byteOffset"] + v["byteLength"]) for v in doc["bufferViews"])
    assert all(start % 4 == 0 for start, _ in spans)
    assert all(end <= next_start for (_, end), (next_start, _) in zip(spans, spans[1:]))
    assert spans[-1][1] <= len(blob) and len(blob) - spans[-1][1] < 4


def test_mesh_accessors_hold_the_rest_mesh_normals_and_skin_weights(clip, body):
    doc, blob = build_gltf(clip, body)
    skel = skeleton_motion(clip, body, "y")
    vertices_cam, faces = rest_mesh(body, clip.shape)
    vertices = vertices_cam @ skel.to_world.T
    prim = doc["meshes"][0]["primitives"][0]
    attrs = prim["attributes"]

    positions = _accessor(doc, blob, attrs["POSITION"])
    np.testing.assert_array_equal(positions, vertices.astype(np.float32))
    acc = doc["accessors"][attrs["POSITION"]]
    np.testing.assert_array_equal(np.float32(acc["min"]), vertices.astype(np.float32).min(0))
    np.testing.assert_array_equal(np.float32(acc["max"]), vertices.astype(np.float32).max(0))

    normals = _accessor(doc, blob, attrs["NORMAL"])
    np.testing.assert_array_equal(normals, vertex_normals(vertices, faces).astype(np.float32))

    indices = _accessor(doc, blob, prim["indices"])[:, 0]
    np.testing.assert_array_equal(indices, faces.reshape(-1))
    acc = doc["accessors"][prim["indices"]]
    assert (acc["min"], acc["max"]) == ([int(faces.min())], [int(faces.max())])

    joints = _accessor(doc, blob, attrs["JOINTS_0"])
    weights = _accessor(doc, blob, attrs["WEIGHTS_0"])
    want_joints, want_weights = top_influences(folded_vertex_weights(body), 4)
    assert joints.dtype == np.uint8  # 24 bones fit in a byte
    np.testing.assert_array_equal(joints, want_joints)
    np.testing.assert_array_equal(weights, want_weights)
    np.testing.assert_allclose(weights.sum(1, dtype=np.float64), 1.0, atol=3e-7)


def test_skin_inverse_bind_matrices_and_nodes_are_the_rest_skeleton(clip, body):
    doc, blob = build_gltf(clip, body)
    skel = skeleton_motion(clip, body, "y")
    B = len(skel.names)
    skin = doc["skins"][0]
    assert skin["joints"] == list(range(B)) and skin["skeleton"] == 0
    ibm = _accessor(doc, blob, skin["inverseBindMatrices"]).reshape(B, 4, 4).transpose(0, 2, 1)  # column-major
    want = np.tile(np.eye(4), (B, 1, 1))
    want[:, :3, 3] = -skel.rest_heads
    np.testing.assert_allclose(ibm, want, atol=1e-6)
    for b in range(B):
        node = doc["nodes"][b]
        assert node["name"] == skel.names[b]
        assert node.get("children", []) == [c for c in range(B) if skel.parents[c] == b]
        if b > 0:
            np.testing.assert_allclose(node["translation"], skel.offsets[b], atol=1e-12)
    np.testing.assert_allclose(doc["nodes"][0]["translation"], skel.root_positions[0], atol=1e-12)


def test_animation_holds_the_fits_rotations_root_motion_and_times(clip, body):
    doc, blob = build_gltf(clip, body)
    skel = skeleton_motion(clip, body, "y")
    B = len(skel.names)
    anim = doc["animations"][0]
    times = _accessor(doc, blob, anim["samplers"][0]["input"])[:, 0]
    np.testing.assert_allclose(times, np.arange(T_FRAMES) / 24.0, atol=1e-7)
    assert doc["accessors"][anim["samplers"][0]["input"]]["max"] == [pytest.approx(float(times[-1]))]
    rotations = {}
    for channel in anim["channels"]:
        sampler = anim["samplers"][channel["sampler"]]
        assert sampler["interpolation"] == "LINEAR"
        values = _accessor(doc, blob, sampler["output"]).astype(np.float64)
        node, path = channel["target"]["node"], channel["target"]["path"]
        if path == "translation":
            assert node == 0
            np.testing.assert_allclose(values, skel.root_positions, atol=1e-6)
        else:
            rotations[node] = values
    assert sorted(rotations) == list(range(B))
    for b, q in rotations.items():
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
        assert ((q[1:] * q[:-1]).sum(1) >= 0).all(), skel.names[b]
        R = quat_xyzw_to_rotmat(torch.as_tensor(q)).numpy()
        np.testing.assert_allclose(R, skel.local_rotations[:, b], atol=1e-6, err_msg=skel.names[b])


def test_camera_is_the_pinhole_of_the_clip_and_can_be_left_out(clip, body):
    doc, _ = build_gltf(clip, body)
    W, H = IMAGE
    perspective = doc["cameras"][0]["perspective"]
    assert perspective["yfov"] == pytest.approx(2.0 * math.atan(H / (2.0 * 500.0)))
    assert perspective["aspectRatio"] == pytest.approx(W / H)
    camera_node = next(i for i, n in enumerate(doc["nodes"]) if n.get("camera") == 0)
    assert camera_node in doc["scenes"][0]["nodes"]
    extras = doc["extras"]["bundlebody"]
    assert extras["focal_px"] == 500.0 and extras["fps"] == 24.0 and extras["frames"] == T_FRAMES
    assert extras["source"] == str(clip.path) and extras["body_model"] == "smpl"

    bare, blob = build_gltf(clip, body, with_camera=False)
    assert "cameras" not in bare and not any("camera" in n for n in bare["nodes"])
    mesh_node = next(i for i, n in enumerate(bare["nodes"]) if n.get("mesh") == 0)
    assert bare["scenes"][0]["nodes"] == [0, mesh_node]
    assert blob == build_gltf(clip, body)[1]  # the camera lives in the JSON only


# -------------------------------------------------------------------------------------------- write_gltf


def test_write_glb_is_the_container_of_the_document(clip, body, tmp_path):
    out = tmp_path / "walk.glb"
    out.write_bytes(b"an older export")
    assert write_gltf(out, clip, body) == [out]
    assert out.read_bytes() == glb_bytes(*build_gltf(clip, body))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walk.glb"]  # no temporary file left


def test_write_gltf_text_points_at_its_bin(clip, body, tmp_path):
    out = tmp_path / "walk.gltf"
    assert write_gltf(out, clip, body, binary=False) == [out, tmp_path / "walk.bin"]
    doc = json.loads(out.read_text(encoding="utf-8"))
    want_doc, want_blob = build_gltf(clip, body)
    assert doc["buffers"] == [{"byteLength": len(want_blob), "uri": "walk.bin"}]
    assert (tmp_path / "walk.bin").read_bytes() == want_blob
    doc["buffers"][0].pop("uri")
    assert doc == json.loads(json.dumps(want_doc))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walk.bin", "walk.gltf"]
