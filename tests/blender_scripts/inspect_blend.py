"""Open a batch's scene.blend and check it against the sketch document the batch wrote beside it.

Run as ``python inspect_blend.py SCENE.blend SKETCH.json TYPES FRAME_STEP`` with a Python that has
``bpy``; TYPES is the comma-separated object types the scene must hold (e.g. ``CURVE,GREASEPENCIL``).
The scene holds one Curve object, the document stored on it, which opens on frame 1 showing the
static sketch or the animation's first frame; an animated one is baked as a rig (the object's 9
transform channels and the points' deformation) keyed from 1 every step, and shows (world space, as
Blender evaluates it) the document's frames at 1, 1 + step, ... within the bake's key tolerance.
Each check asserts with a message; the script prints ``OK`` once all have passed.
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


def shown_at(number: int) -> np.ndarray:
    """(N, 4, 3): the curve's control points in world space at a scene frame."""
    bpy.context.scene.frame_set(number)
    matrix = np.array(curve.matrix_world)
    local = np.array(
        [
            [list(a.co), list(a.handle_right), list(b.handle_left), list(b.co)]
            for a, b in (spline.bezier_points for spline in curve.data.splines)
        ]
    )
    return local @ matrix[:3, :3].T + matrix[:3, 3]


# Within the bake's tolerance of the document (√3 × it: per channel, in three axes); 0 unbaked.
bound = 3**0.5 * curve.get("doodle4d_key_tolerance", 0.0) * 1.0001 + 1e-5
shown = shown_at(1)
expected = control_points if frames is None else frames[0]
assert shown.shape == expected.shape, f"the curve shows strokes of shape {shown.shape}, not {expected.shape}"
error = np.linalg.norm(shown - expected, axis=-1).max()
assert error < bound, f"the curve on frame 1 is {error} off the document"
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


def fcurves(owner) -> dict:
    anim = owner.animation_data
    if anim is None or anim.action is None:
        return {}
    channelbag = anim_utils.action_get_channelbag_for_slot(anim.action, anim.action_slot)
    return {(f.data_path, f.array_index): f for f in channelbag.fcurves}


if frames is None:
    keyed = {**fcurves(curve), **fcurves(curve.data)}
    assert keyed == {}, f"a static sketch with {len(keyed)} F-curves"
else:
    count = len(frames)
    scene = bpy.context.scene
    span = [scene.frame_start, scene.frame_end]
    assert span == [1, 1 + (count - 1) * step], f"frame range {span} for {count} frames every {step}"
    baked = [curve.get(f"doodle4d_{name}") for name in ("bake_mode", "start_frame", "frame_step")]
    assert baked == ["RIG", 1, step], f"the bake recorded {baked}, not a rig from 1 every {step}"
    rigged = set(fcurves(curve))
    transforms = {(path, axis) for path in ("location", "rotation_euler", "scale") for axis in range(3)}
    assert rigged == transforms, f"the object's F-curves {sorted(rigged)}"
    for channel, fcurve in fcurves(curve.data).items():
        times = [k.co[0] for k in fcurve.keyframe_points]
        assert set(times) <= {1 + k * step for k in range(count + 1)}, f"{channel} keyed at {times}"
    for k in range(count):
        error = np.linalg.norm(shown_at(1 + k * step) - frames[k], axis=-1).max()
        assert error < bound, (
            f"frame {1 + k * step} shows the document's frame {k} {error} off (bound {bound})"
        )
print("OK")
