"""glTF 2.0 export (``.gltf`` + ``.bin``, or one binary ``.glb``): the fitted body as a skinned, animated mesh.

Contents (Y up, metres, the camera frame rotated by ``root_motion.CAMERA_TO_WORLD["y"]``):

* **Mesh** ``body``: the fitted shape in the reference (zero) pose, root head at the origin: float32
  ``POSITION`` (with min/max), float32 unit ``NORMAL`` (area-weighted), ``uint32`` triangle indices,
  and 4 skinning influences per vertex (``JOINTS_0`` unsigned byte/short, ``WEIGHTS_0`` float32, rows
  summing to 1): the model's own weights folded onto the optimised bones, the largest 4 kept and
  renormalised (``skeleton.top_influences``).
* **Skeleton**: one node per optimised bone (the model's names), rest translation = the bone's rest
  offset, rest rotation identity (every rest frame is world aligned), inverse bind matrices
  ``T(-rest head)``. The skin's ``skeleton`` is the root bone.
* **Animation** ``fit``: for every frame (``--decimate`` thins them) the rotation (unit quaternion
  ``[x, y, z, w]``, sign-continuous) of every bone and the translation of the root (the recovered root
  motion), ``LINEAR`` sampling at times ``frame / fps``.
* **Camera** ``camera``: the fitted (assumed) pinhole camera at the origin, looking down -Z:
  ``yfov = 2 atan(H / 2f)``, ``aspectRatio = W / H``.

Skinning the bind mesh with these joints reproduces the model's own posed mesh up to the 4-influence
truncation and linear blend skinning of an already posed rest (for Anny's zero pose: mean 0.2 mm,
worst vertices about 1.5 cm on the demo fit). The writer is self-contained (``json`` + one binary buffer,
every view 4-byte aligned).
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np

from bundlebody._version import __version__
from bundlebody.errors import BundleBodyError
from bundlebody.export.skeleton import folded_vertex_weights, rest_mesh, skeleton_motion, top_influences
from bundlebody.io.atomic import atomic_write_bytes
from bundlebody.motion.types import rotmat_to_quat

FLOAT, UBYTE, USHORT, UINT = 5126, 5121, 5123, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
GLB_MAGIC, GLB_JSON, GLB_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942
_COMPONENTS = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}


class _Buffer:
    """One binary buffer with its bufferViews and accessors."""

    def __init__(self) -> None:
        self.blob = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, kind: str, component: int, target: int | None = None, minmax: bool = False) -> int:
        data = np.ascontiguousarray(array)
        while len(self.blob) % 4:
            self.blob.append(0)
        view = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": int(data.nbytes)}
        if target is not None:
            view["target"] = target
        self.blob.extend(data.tobytes())
        self.views.append(view)
        count = int(data.shape[0])
        acc = {"bufferView": len(self.views) - 1, "componentType": component, "count": count, "type": kind}
        if minmax:
            flat = data.reshape(count, _COMPONENTS[kind])
            acc["min"] = [_num(v, component) for v in flat.min(0)]
            acc["max"] = [_num(v, component) for v in flat.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def padded(self) -> bytes:
        while len(self.blob) % 4:
            self.blob.append(0)
        return bytes(self.blob)


def _num(v, component: int):
    return int(v) if component != FLOAT else float(v)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(V, 3)`` area-weighted unit vertex normals (``(0, 1, 0)`` for vertices in no face)."""
    v = vertices[faces]  # (F, 3, 3)
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    out = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(out, faces[:, i], n)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    out = np.where(norm > 1e-12, out / np.maximum(norm, 1e-30), np.array([0.0, 1.0, 0.0]))
    return out


def continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """``(T, ..., 4)`` quaternions with signs flipped so consecutive frames have a non-negative dot product."""
    q = q.copy()
    for t in range(1, q.shape[0]):
        flip = (q[t] * q[t - 1]).sum(-1) < 0
        q[t][flip] *= -1.0
    return q


def build_gltf(clip, body, with_camera: bool = True) -> tuple[dict, bytes]:
    """The glTF JSON document and its binary buffer for ``clip`` (an ``api.Clip``) fitted with ``body``."""
    skel = skeleton_motion(clip, body, "y")
    A = skel.to_world
    vertices_cam, faces = rest_mesh(body, clip.shape)
    if faces.size == 0 or faces.min() < 0 or faces.max() >= len(vertices_cam):
        raise BundleBodyError(f"body model {body.name!r} gave invalid faces", where=str(clip.path))
    vertices = vertices_cam @ A.T
    normals = vertex_normals(vertices, faces)
    joints, weights = top_influences(folded_vertex_weights(body), 4)
    B = len(skel.names)
    buf = _Buffer()
    position = buf.add(vertices.astype(np.float32), "VEC3", FLOAT, ARRAY_BUFFER, minmax=True)
    normal = buf.add(normals.astype(np.float32), "VEC3", FLOAT, ARRAY_BUFFER)
    joint_type, joint_dtype = (UBYTE, np.uint8) if B <= 256 else (USHORT, np.uint16)
    joint_acc = buf.add(joints.astype(joint_dtype), "VEC4", joint_type, ARRAY_BUFFER)
    weight_acc = buf.add(weights, "VEC4", FLOAT, ARRAY_BUFFER)
    indices = buf.add(faces.reshape(-1).astype(np.uint32), "SCALAR", UINT, ELEMENT_ARRAY_BUFFER, minmax=True)
    ibm = np.tile(np.eye(4), (B, 1, 1))
    ibm[:, :3, 3] = -skel.rest_heads
    ibm_acc = buf.add(ibm.transpose(0, 2, 1).astype(np.float32).reshape(B, 16), "MAT4", FLOAT)  # column-major

    times = clip.times.astype(np.float32)
    time_acc = buf.add(times, "SCALAR", FLOAT, minmax=True)
    quats = continuous_quaternions(rotmat_to_quat(skel.local_rotations))  # (T, B, 4) xyzw
    samplers, channels = [], []
    for b in range(B):
        out_acc = buf.add(quats[:, b].astype(np.float32), "VEC4", FLOAT)
        samplers.append({"input": time_acc, "output": out_acc, "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": b, "path": "rotation"}})
    root_acc = buf.add(skel.root_positions.astype(np.float32), "VEC3", FLOAT)
    samplers.append({"input": time_acc, "output": root_acc, "interpolation": "LINEAR"})
    channels.append({"sampler": len(samplers) - 1, "target": {"node": 0, "path": "translation"}})

    kids = skel.children
    nodes: list[dict] = []
    for b in range(B):
        node: dict = {"name": skel.names[b], "translation": [float(v) for v in skel.offsets[b]]}
        if b == 0:
            node["translation"] = [float(v) for v in skel.root_positions[0]]
        if kids[b]:
            node["children"] = kids[b]
        nodes.append(node)
    mesh_node = len(nodes)
    nodes.append({"name": "body", "mesh": 0, "skin": 0})
    scene_nodes = [0, mesh_node]
    doc: dict = {
        "asset": {"version": "2.0", "generator": f"bundlebody {__version__}"},
        "scene": 0,
        "scenes": [{"name": clip.path.stem, "nodes": scene_nodes}],
        "nodes": nodes,
        "meshes": [{
            "name": f"{clip.body_model} fitted shape",
            "primitives": [{
                "attributes": {"POSITION": position, "NORMAL": normal, "JOINTS_0": joint_acc, "WEIGHTS_0": weight_acc},
                "indices": indices,
                "mode": 4,
            }],
        }],
        "skins": [{"name": "optimised bones", "joints": list(range(B)), "inverseBindMatrices": ibm_acc, "skeleton": 0}],
        "animations": [{"name": "fit", "samplers": samplers, "channels": channels}],
    }  # fmt: skip
    if with_camera:
        W, H = clip.image_size
        nodes.append({"name": "camera", "camera": 0})
        scene_nodes.append(len(nodes) - 1)
        doc["cameras"] = [{
            "name": f"assumed pinhole f={clip.focal:g}px",
            "type": "perspective",
            "perspective": {"yfov": 2.0 * math.atan(0.5 * H / clip.focal), "aspectRatio": W / H, "znear": 0.01, "zfar": 1000.0},
        }]  # fmt: skip
    doc["extras"] = {
        "bundlebody": {
            "source": str(clip.path),
            "body_model": clip.body_model,
            "fps": clip.fps,
            "fps_assumed": clip.fps_assumed,
            "focal_px": clip.focal,
            "decimate": clip.decimate,
            "frames": clip.frames,
        }
    }
    blob = buf.padded()
    doc["buffers"] = [{"byteLength": len(blob)}]
    doc["bufferViews"] = buf.views
    doc["accessors"] = buf.accessors
    return doc, blob


def glb_bytes(doc: dict, blob: bytes) -> bytes:
    """A GLB container: 12-byte header, the JSON chunk (space padded) and the BIN chunk (zero padded)."""
    text = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    blob = blob + b"\0" * (-len(blob) % 4)
    total = 12 + 8 + len(text) + 8 + len(blob)
    return b"".join([
        struct.pack("<III", GLB_MAGIC, 2, total),
        struct.pack("<II", len(text), GLB_JSON), text,
        struct.pack("<II", len(blob), GLB_BIN), blob,
    ])  # fmt: skip


def write_gltf(path: str | Path, clip, body, binary: bool = True) -> list[Path]:
    """Write ``clip`` as ``.glb`` (``binary``) or ``.gltf`` + ``.bin`` atomically; returns the paths written."""
    path = Path(path)
    doc, blob = build_gltf(clip, body)
    if binary:
        return [atomic_write_bytes(path, glb_bytes(doc, blob))]
    bin_path = path.with_suffix(".bin")
    doc["buffers"][0]["uri"] = bin_path.name
    written = [atomic_write_bytes(bin_path, blob)]
    text = json.dumps(doc, indent=1, allow_nan=False) + "\n"
    written.insert(0, atomic_write_bytes(path, text.encode("utf-8")))
    return written
