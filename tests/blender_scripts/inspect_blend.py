"""Open the .blend given as argv[1] and print, as one JSON line, every Curve object's name, its
Bézier control points as (N, 4, 3), its keyframes per F-curve and the sketch document stored on it."""

import json
import sys

import bpy

bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
found = []
for obj in bpy.data.objects:
    if obj.type != "CURVE":
        continue
    strokes = []
    for spline in obj.data.splines:
        a, b = spline.bezier_points
        strokes.append([list(a.co), list(a.handle_right), list(b.handle_left), list(b.co)])
    handle_types = sorted(
        {p.handle_left_type for s in obj.data.splines for p in s.bezier_points}
        | {p.handle_right_type for s in obj.data.splines for p in s.bezier_points}
    )
    keys = {}
    anim = obj.data.animation_data
    if anim is not None and anim.action is not None:
        from bpy_extras import anim_utils

        channelbag = anim_utils.action_get_channelbag_for_slot(anim.action, anim.action_slot)
        for fcurve in channelbag.fcurves:
            keys[f"{fcurve.data_path}[{fcurve.array_index}]"] = [list(k.co) for k in fcurve.keyframe_points]
    found.append(
        {
            "name": obj.name,
            "keys": keys,
            "frame_range": [bpy.context.scene.frame_start, bpy.context.scene.frame_end],
            "strokes": strokes,
            "handle_types": handle_types,
            "bevel_depth": obj.data.bevel_depth,
            "document": obj.get("doodle4d_sketch"),
        }
    )
print("RESULT " + json.dumps({"curves": found, "types": sorted(o.type for o in bpy.data.objects)}))
