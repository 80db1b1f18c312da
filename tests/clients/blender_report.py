"""Run inside Blender: import a BVH or a glTF/GLB file and report what Blender makes of it, as JSON.

    blender --background --factory-startup --python blender_report.py -- KIND FILE OUT.json [FPS]

KIND is ``bvh`` (imported with ``global_scale=0.01``: our BVH is in centimetres) or ``gltf``. For every
clip frame (each distinct keyframe time of the imported action, in order) the report holds the world
position of every armature bone's head, and for glTF also the world positions of every vertex of the
skinned mesh, evaluated by Blender (its own animation and armature deformation). Blender is Z up: both
importers turn the files' Y-up axes into Blender's with (x, y, z) -> (x, -z, y).
"""

import json
import sys

import bpy

argv = sys.argv[sys.argv.index("--") + 1 :]
kind, path, out = argv[0], argv[1], argv[2]
fps = float(argv[3]) if len(argv) > 3 else 30.0
frames_wanted = [int(v) for v in argv[4].split(",")] if len(argv) > 4 else None

bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.fps = max(1, round(fps))
scene.render.fps_base = scene.render.fps / fps

if kind == "bvh":
    # Debian's Blender 3.4.1 runs on the system Python 3.11, where the importer's open(path, "rU") is an
    # error (mode "U" was removed in 3.11; Blender's own builds bundle Python 3.10). Same file, text mode.
    import builtins

    import io_anim_bvh.import_bvh as import_bvh

    import_bvh.open = lambda file, mode="r", *a, **k: builtins.open(file, mode.replace("U", ""), *a, **k)
    bpy.ops.import_anim.bvh(
        filepath=path, global_scale=0.01, frame_start=1, use_fps_scale=False, update_scene_fps=False,
        update_scene_duration=True, rotate_mode="NATIVE", axis_forward="-Z", axis_up="Y",
    )
elif kind == "gltf":
    # Debian's Blender 3.4.1 importer uses numpy aliases (np.bool, ...) that the system numpy (1.24) removed;
    # they were plain aliases of the builtins, so restoring them changes nothing else.
    import numpy

    for alias, builtin in (("bool", bool), ("int", int), ("float", float), ("object", object), ("complex", complex)):
        if alias not in numpy.__dict__:
            setattr(numpy, alias, builtin)
    bpy.ops.import_scene.gltf(filepath=path)
else:
    raise SystemExit(f"unknown kind {kind!r}")

armatures = [o for o in scene.objects if o.type == "ARMATURE"]
if len(armatures) != 1:
    raise SystemExit(f"expected one armature, found {[o.name for o in armatures]}")
arm = armatures[0]
action = arm.animation_data.action if arm.animation_data else None
if action is None:  # the glTF importer may keep the action in the NLA only
    tracks = arm.animation_data.nla_tracks if arm.animation_data else []
    strips = [s for t in tracks for s in t.strips]
    if strips:
        action = strips[0].action
        arm.animation_data.action = action
if action is None:
    raise SystemExit("the armature has no animation")
keys = sorted({round(k.co[0], 4) for fc in action.fcurves for k in fc.keyframe_points})
meshes = [o for o in scene.objects if o.type == "MESH"]
report = {
    "blender": bpy.app.version_string,
    "kind": kind,
    "keyframes": keys,
    "scene_fps": scene.render.fps / scene.render.fps_base,
    "bones": [b.name for b in arm.pose.bones],
    "frames": {},
    "mesh_vertex_count": [len(m.data.vertices) for m in meshes],
}
chosen = range(len(keys)) if frames_wanted is None else frames_wanted
for i in chosen:
    key = keys[i]
    whole = int(key // 1)
    scene.frame_set(whole, subframe=float(key - whole))
    heads = {pb.name: list(arm.matrix_world @ pb.head) for pb in arm.pose.bones}
    entry = {"blender_frame": key, "heads": heads}
    if kind == "gltf" and meshes:
        depsgraph = bpy.context.evaluated_depsgraph_get()
        obj = meshes[0].evaluated_get(depsgraph)
        mesh = obj.to_mesh()
        mw = obj.matrix_world
        entry["vertices"] = [list(mw @ v.co) for v in mesh.vertices]
        obj.to_mesh_clear()
    report["frames"][str(i)] = entry

with open(out, "w") as f:
    json.dump(report, f)
print(f"blender_report: {kind} {path}: {len(keys)} keyframes, {len(arm.pose.bones)} bones -> {out}")
