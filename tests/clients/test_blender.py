"""Blender (headless) imports our BVH and GLB, and its joint positions are ours.

Blender's importers are independent readers of both files: its BVH importer (``global_scale=0.01``: our
BVH is in centimetres) and its glTF importer build an armature and an action, Blender evaluates them at
a frame (its own animation system and, for the GLB, its own armature deformation of the mesh), and
``blender_report.py`` writes every bone head (and every skinned vertex) in Blender's world. Blender is Z
up: both importers map the files' Y-up axes with (x, y, z) -> (x, -z, y), which is exactly our
``--up z`` world (``root_motion.CAMERA_TO_WORLD["z"]``), so the expected values are:

* joints: the export's own kinematics (``skeleton_motion(clip, body, "z").heads``), and, independently,
  the body model's own forward pass (std17 points that are bone heads), both within 1 cm;
* GLB vertices: the body model's full forward pass, within the 4-influence skinning tolerance the export
  documents (mean < 1 mm, worst < 3 cm).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from _clients import HERE, run

pytestmark = pytest.mark.clients

TOLERANCE_M = 0.01


def _frames(T: int) -> list[int]:
    return sorted({0, T // 2, T - 1})


def _blender_report(blender: str, kind: str, path: Path, out: Path, fps: float, frames: list[int]) -> dict:
    script = HERE / "blender_report.py"
    cmd = [blender, "--background", "--factory-startup", "--python-exit-code", "1", "--python", str(script),
           "--", kind, str(path), str(out), repr(float(fps)), ",".join(str(f) for f in frames)]  # fmt: skip
    run(cmd, timeout=300)
    return json.loads(out.read_text())


def _expected(pose2sim_fit, body):
    from bundlebody.export.api import load_clip
    from bundlebody.export.root_motion import camera_to_world
    from bundlebody.export.skeleton import skeleton_motion

    clip = load_clip(pose2sim_fit)
    skel = skeleton_motion(clip, body, "z")
    with torch.no_grad():
        forward = body.forward(
            torch.as_tensor(clip.shape, dtype=body.dtype), torch.as_tensor(clip.pose, dtype=body.dtype),
            torch.as_tensor(clip.root_translation, dtype=body.dtype), "std17",
        )  # fmt: skip
    A = camera_to_world("z")
    return clip, skel, forward.keypoints.double().numpy() @ A.T, forward.vertices.double().numpy() @ A.T


def _check_joints(report: dict, clip, skel, std17: np.ndarray, frames: list[int], kind: str) -> None:
    from bundlebody.body.anny import ANNY_STD17_BONES

    assert set(skel.names) <= set(report["bones"]), (kind, report["bones"])
    assert len(report["keyframes"]) == clip.frames, (kind, len(report["keyframes"]))
    worst_fk, worst_model = 0.0, 0.0
    for f in frames:
        heads = report["frames"][str(f)]["heads"]
        got = np.array([heads[name] for name in skel.names])
        err = np.linalg.norm(got - skel.heads[f], axis=1)
        assert err.max() < TOLERANCE_M, (kind, f, dict(zip(skel.names, err.round(4))))
        worst_fk = max(worst_fk, float(err.max()))
        checked = 0
        for k, bone in enumerate(ANNY_STD17_BONES):  # the model's own forward pass: std17 points at bone heads
            if bone in heads:
                d = float(np.linalg.norm(np.array(heads[bone]) - std17[f, k]))
                assert d < TOLERANCE_M, (kind, f, bone, d)
                worst_model = max(worst_model, d)
                checked += 1
        assert checked >= 10, (kind, checked)
    print(f"{kind}: Blender {report['blender']}, frames {frames}: joints vs our FK max {1000 * worst_fk:.3f} mm, "
          f"vs the body model's forward max {1000 * worst_model:.3f} mm")  # fmt: skip


def test_blender_imports_the_bvh(blender, pose2sim_fit, demo_exports, anny32, tmp_path):
    clip, skel, std17, _ = _expected(pose2sim_fit, anny32)
    frames = _frames(clip.frames)
    report = _blender_report(blender, "bvh", demo_exports["bvh"], tmp_path / "bvh.json", clip.fps, frames)
    assert report["scene_fps"] == pytest.approx(clip.fps)
    assert report["keyframes"][0] == 1.0  # BVH frame 0 at Blender frame 1 (frame_start=1)
    _check_joints(report, clip, skel, std17, frames, "bvh")


def test_blender_imports_the_glb(blender, blender_has_numpy, pose2sim_fit, demo_exports, anny32, tmp_path):
    clip, skel, std17, vertices = _expected(pose2sim_fit, anny32)
    frames = _frames(clip.frames)
    report = _blender_report(blender, "gltf", demo_exports["glb"], tmp_path / "glb.json", clip.fps, frames)
    assert report["keyframes"] == pytest.approx(np.arange(clip.frames, dtype=float))  # time * fps
    _check_joints(report, clip, skel, std17, frames, "glb")
    assert report["mesh_vertex_count"] == [vertices.shape[1]]
    for f in frames:
        got = np.array(report["frames"][str(f)]["vertices"])
        err = np.linalg.norm(got - vertices[f], axis=1)
        assert err.mean() < 1e-3 and err.max() < 0.03, (f, err.mean(), err.max())
        print(f"glb frame {f}: Blender-skinned vertices vs the body model: mean {1000 * err.mean():.3f} mm, max {1000 * err.max():.2f} mm")
