"""Blender as a client of skelgs' exports (run by the test suite when blender exists).

blender -b --python-exit-code 1 -P tools/blender_roundtrip.py -- \
    IN.glb IN.bvh OUT.glb REPORT.json FPS BONE FRAME ANGLE_DEG

Imports the GLB (armature, skinned mesh, animation) and the BVH, reports what arrived,
rotates BONE by ANGLE_DEG about its local X at FRAME (0-based clip frame), re-exports
the GLB, and writes REPORT.json.
"""

import builtins
import json
import math
import sys

import numpy

# Blender 3.4's glTF importer uses numpy.bool, which newer numpy removed.
if not hasattr(numpy, "bool"):
    numpy.bool = bool

# Blender 3.4's BVH importer opens files with mode "rU", which Python 3.11 refuses.
_open = builtins.open


def _open_without_u(file, mode="r", *args, **kwargs):
    return _open(file, mode.replace("U", ""), *args, **kwargs)


builtins.open = _open_without_u

import bpy  # noqa: E402
import mathutils  # noqa: E402

argv = sys.argv[sys.argv.index("--") + 1:]
glb_in, bvh_in, glb_out, report_path = argv[:4]
fps, bone_name, frame, angle = int(argv[4]), argv[5], int(argv[6]), float(argv[7])

bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.fps = fps
bpy.ops.import_scene.gltf(filepath=glb_in)

armatures = [o for o in scene.objects if o.type == "ARMATURE"]
meshes = [o for o in scene.objects if o.type == "MESH"]
arm = armatures[0]
action = arm.animation_data.action
start, end = action.frame_range
skinned = [
    m.name
    for m in meshes
    if any(mod.type == "ARMATURE" and mod.object == arm for mod in m.modifiers)
]
report = {
    "armatures": len(armatures),
    "bones": len(arm.data.bones),
    "frame_start": start,
    "frame_end": end,
    "frames": int(round(end - start)) + 1,
    "skinned_meshes": skinned,
    "vertex_groups": {m.name: len(m.vertex_groups) for m in meshes},
}

# Rotate one bone at one frame and key it.
scene.frame_set(int(round(start)) + frame)
pb = arm.pose.bones[bone_name]
pb.rotation_mode = "QUATERNION"
turn = mathutils.Quaternion((1.0, 0.0, 0.0), math.radians(angle))
pb.rotation_quaternion = pb.rotation_quaternion @ turn
pb.keyframe_insert("rotation_quaternion", frame=int(round(start)) + frame)

bpy.ops.object.select_all(action="DESELECT")
bpy.ops.export_scene.gltf(
    filepath=glb_out,
    export_format="GLB",
    export_animations=True,
    export_force_sampling=True,
    export_frame_range=False,
    export_current_frame=False,
)

# The BVH imports as an armature of the same joints over the same frames.
before = set(o.name for o in scene.objects)
bpy.ops.import_anim.bvh(filepath=bvh_in, update_scene_fps=False, update_scene_duration=False)
new = [o for o in scene.objects if o.name not in before and o.type == "ARMATURE"]
bvh_arm = new[0]
b_start, b_end = bvh_arm.animation_data.action.frame_range
report["bvh_bones"] = len(bvh_arm.data.bones)
report["bvh_frames"] = int(round(b_end - b_start)) + 1

with _open(report_path, "w") as f:
    json.dump(report, f, indent=1)
print("skelgs-blender-report", json.dumps(report))
