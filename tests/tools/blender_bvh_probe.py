"""Run by Blender, not pytest: ``blender -b --factory-startup --python blender_bvh_probe.py -- FILE.bvh OUT.json BONE...``.

Imports FILE.bvh with Blender's stock importer (its default axis conversion: BVH Y up -> Blender Z up)
and writes OUT.json: the armature's bone names, the action's frame range, and the world head position
of each named BONE at five frames spread over the range.
"""

import builtins
import json
import sys

import bpy

# Debian's Blender 3.4 opens the file with mode "rU", which Python 3.11 refuses.
_open = builtins.open


def _open_without_u(file, mode="r", *args, **kwargs):
    return _open(file, mode.replace("U", "") if isinstance(mode, str) else mode, *args, **kwargs)


builtins.open = _open_without_u

args = sys.argv[sys.argv.index("--") + 1:]
path, out, bones = args[0], args[1], args[2:]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_anim.bvh(filepath=path, update_scene_fps=True, update_scene_duration=True)
arm = next(o for o in bpy.context.scene.objects if o.type == "ARMATURE")
action = arm.animation_data.action
# The scene's range only grows on import: the action's own range is the file's.
first, last = (int(round(f)) for f in action.frame_range)
frames = sorted({first + round(k * (last - first) / 4) for k in range(5)})
positions = {}
for f in frames:
    bpy.context.scene.frame_set(f)
    positions[str(f)] = {b: list(arm.matrix_world @ arm.pose.bones[b].head) for b in bones}
with open(out, "w") as fh:
    json.dump({"bones": [b.name for b in arm.data.bones], "frame_range": [first, last], "positions": positions,
               "fps": bpy.context.scene.render.fps / bpy.context.scene.render.fps_base}, fh)
