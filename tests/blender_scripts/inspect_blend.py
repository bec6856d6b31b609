"""Open a batch's scene.blend and check it against the sketch document the batch wrote beside it.

Run as ``python inspect_blend.py SCENE.blend SKETCH.json TYPES FRAME_STEP`` with a Python that has
``bpy``; TYPES is the comma-separated object types the scene must hold (e.g. ``CURVE,GREASEPENCIL``).
The scene holds one Curve object, the document stored on it, which opens on frame 1 showing the
static sketch or the animation's first frame; an animated one is keyed at 1, 1 + step, ... with the
document's frames. Each check asserts with a message; the script prints ``OK`` once all have passed.
"""

import json
import math
import sys
from pathlib import Path

import bpy
import numpy as np
from bpy_extras import anim_utils

blend, sketch, types, step = sys.argv[1], Path(sys.argv[2]), sys.argv[3].split(","), int(sys.argv[4])
document = json.loads(sketch.read_text(encoding="utf-8"))
control_points = np.asarray(document["control_points"])  # (N, 4, 3)
frames = None if document.get("frames") is None else np.asarray(document["frames"])  # (K, N, 4, 3)
strokes = len(control_points)

bpy.ops.wm.open_mainfile(filepath=blend)
found = sorted(o.type for o in bpy.data.objects)
assert found == sorted(types), f"the scene holds {found}, not {sorted(types)}"
curves = [o for o in bpy.data.objects if o.type == "CURVE"]
assert len(curves) == 1, f"{len(curves)} Curve objects"
curve = curves[0]

shown = np.array(
    [
        [list(a.co), list(a.handle_right), list(b.handle_left), list(b.co)]
        for a, b in (spline.bezier_points for spline in curve.data.splines)
    ]
)
expected = control_points if frames is None else frames[0]
assert shown.shape == expected.shape, f"the curve shows strokes of shape {shown.shape}, not {expected.shape}"
error = np.abs(shown - expected).max()
assert error < 1e-5, f"the curve on frame 1 is {error} off the document"
handle_types = {p.handle_left_type for s in curve.data.splines for p in s.bezier_points}
handle_types |= {p.handle_right_type for s in curve.data.splines for p in s.bezier_points}
assert handle_types == {"FREE"}, f"handle types {sorted(handle_types)}"
# As thick as the strokes the guidance saw: half the recorded stroke width at the Stage I camera
# (0.5 × 1.3 % × 1.09 m = 7.1 mm by default), computed here by hand from the document; a sketch
# of a mesh was drawn in the mesh's unit frame, so times that frame's scale (mesh units per unit).
stage1 = document["settings"]["stage1"]
camera = stage1["camera"]
seen = 2 * camera["distance"] * math.tan(math.radians(camera["fov_deg"]) / 2)
scale = document["settings"].get("mesh_frame", {}).get("scale", 1.0)
radius = 0.5 * stage1["raster"]["line_width"] * seen * scale
assert abs(curve.data.bevel_depth - radius) < 1e-6, f"bevel depth {curve.data.bevel_depth}, not {radius}"
stored = json.loads(curve["doodle4d_sketch"])
assert np.array_equal(stored["control_points"], control_points), "the stored document is not sketch.json's"

keys = {}
anim = curve.data.animation_data
if anim is not None and anim.action is not None:
    channelbag = anim_utils.action_get_channelbag_for_slot(anim.action, anim.action_slot)
    for fcurve in channelbag.fcurves:
        keys[f"{fcurve.data_path}[{fcurve.array_index}]"] = np.array(
            [list(k.co) for k in fcurve.keyframe_points]
        )
if frames is None:
    assert keys == {}, f"a static sketch with {len(keys)} F-curves"
else:
    count = len(frames)
    scene = bpy.context.scene
    span = [scene.frame_start, scene.frame_end]
    assert span == [1, 1 + (count - 1) * step], f"frame range {span} for {count} frames every {step}"
    assert len(keys) == strokes * 2 * 3 * 3, f"{len(keys)} F-curves"  # 2 points × (co, 2 handles) × xyz
    co_x = keys["splines[1].bezier_points[1].co[0]"]
    times = [1 + k * step for k in range(count)]
    assert co_x[:, 0].tolist() == times, f"keyed at {co_x[:, 0].tolist()}, not {times}"
    assert np.allclose(co_x[:, 1], frames[:, 1, 3, 0], atol=1e-5), f"co keys {co_x[:, 1]}"
    handle = keys["splines[0].bezier_points[0].handle_right[2]"]
    assert np.allclose(handle[:, 1], frames[:, 0, 1, 2], atol=1e-5), f"handle keys {handle[:, 1]}"
print("OK")
