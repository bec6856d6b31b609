"""In a fresh Blender (BLENDER_USER_RESOURCES empty): install the extension zip, point it at a
backend Python, and drive Generate, Animate, Bake, export/import and save/reload through
``bpy.ops`` exactly as a script or the panel would. Each step is checked here, with a message;
the script prints ``OK`` once all have passed.

argv: zip, backend python, tiny SD folder, tiny text-to-video folder, work folder
"""

import json
import sys
from pathlib import Path

import bpy
import numpy as np

zip_path, python, sd_model, video_model, work = sys.argv[1:6]
work = Path(work)
MODULE = "bl_ext.user_default.doodle4d"


def attempt(fn) -> str:
    try:
        fn()
    except RuntimeError as exc:  # how bpy.ops surfaces an operator's ERROR report
        return str(exc)
    return ""


def keys_of(obj) -> dict:
    from bpy_extras import anim_utils

    anim = obj.data.animation_data
    if anim is None or anim.action is None:
        return {}
    bag = anim_utils.action_get_channelbag_for_slot(anim.action, anim.action_slot)
    return {f"{f.data_path}[{f.array_index}]": [list(k.co) for k in f.keyframe_points] for f in bag.fcurves}


def spline_points(obj) -> list:
    out = []
    for spline in obj.data.splines:
        a, b = spline.bezier_points
        out.append([list(a.co), list(a.handle_right), list(b.handle_left), list(b.co)])
    return out


bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
assert MODULE in bpy.context.preferences.addons, f"{MODULE} not enabled after install"
prefs = bpy.context.preferences.addons[MODULE].preferences

# Errors are one sentence each, and leave no object behind.
bpy.ops.wm.read_homefile(use_empty=True)
prefs.backend_python = str(work / "no-such-python")
error = attempt(lambda: bpy.ops.doodle4d.generate(prompt="a horse", image_model=sd_model, iterations=2))
assert "cannot be started" in error, f"missing backend: {error!r}"
prefs.backend_python = python
error = attempt(lambda: bpy.ops.doodle4d.generate(prompt="  "))
assert "prompt is empty" in error, f"empty prompt: {error!r}"
error = attempt(
    lambda: bpy.ops.doodle4d.generate(prompt="a horse", image_model=str(work / "nowhere"), iterations=2)
)
assert "does not exist" in error, f"bad model: {error!r}"
left = sorted(o.name for o in bpy.data.objects)
assert left == [], f"objects left after the errors: {left}"

bpy.ops.doodle4d.generate(
    prompt="a horse", strokes=5, iterations=3, seed=1, image_model=sd_model, device="cpu",
    size=64, sds_resolution=64, output="BOTH",
)  # fmt: skip
# Generate: a Curve and a Grease Pencil object, both selected, the Curve active; the curve's points
# are the document's.
types = sorted(o.type for o in bpy.data.objects)
assert types == ["CURVE", "GREASEPENCIL"], f"Generate made {types}"
curve = next(o for o in bpy.data.objects if o.type == "CURVE")
document = json.loads(curve["doodle4d_sketch"])
assert np.allclose(spline_points(curve), document["control_points"], atol=1e-5), "curve != document"
assert bpy.context.view_layer.objects.active == curve, f"active: {bpy.context.view_layer.objects.active}"
assert all(o.select_get() for o in bpy.data.objects), "Generate left its objects unselected"
bpy.context.scene.doodle4d.start_frame = 10
bpy.context.scene.doodle4d.frame_step = 2
bpy.ops.doodle4d.animate(
    motion_prompt="a horse galloping", iterations=2, frames=4, video_model=video_model, device="cpu", size=64
)
animated = json.loads(curve["doodle4d_sketch"])
first_keys = keys_of(curve)
bpy.ops.doodle4d.bake()
# Animate + Bake: keys at 10, 12, 14, 16 whose values are the document's frames.
frames = np.asarray(animated["frames"])  # (K, N, 4, 3)
keys = keys_of(curve)
assert frames.shape == (4, 5, 4, 3), f"frames of shape {frames.shape}"
assert animated["motion_prompt"] == "a horse galloping", animated["motion_prompt"]
co = keys["splines[2].bezier_points[1].co[1]"]
assert [t for t, _ in co] == [10, 12, 14, 16], f"keyed at {[t for t, _ in co]}"
assert np.allclose([v for _, v in co], frames[:, 2, 3, 1], atol=1e-5), f"co keys {co}"
handle = [v for _, v in keys["splines[0].bezier_points[1].handle_left[0]"]]
assert np.allclose(handle, frames[:, 0, 2, 0]), f"handle keys {handle}"
# Re-baking replaced the keys: same F-curves, same number of keys.
assert keys.keys() == first_keys.keys(), "re-baking changed the F-curves"
counts = sorted({len(v) for v in keys.values()})
assert counts == [4] and len(keys) == 5 * 2 * 3 * 3, f"{len(keys)} F-curves with {counts} keys"
bpy.ops.doodle4d.export_sketch(filepath=str(work / "exported.json"))
blend = work / "scene.blend"
bpy.ops.wm.save_as_mainfile(filepath=str(blend))
bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.wm.open_mainfile(filepath=str(blend))
# Save and reload: the document and the keyframes are intact.
curve = next(o for o in bpy.data.objects if o.type == "CURVE")
assert np.allclose(json.loads(curve["doodle4d_sketch"])["frames"], frames), "reloaded frames differ"
assert keys_of(curve) == keys, "reloaded keyframes differ"
# Export then import gives the same strokes back, with the motion baked, selected and active.
bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.doodle4d.import_sketch(filepath=str(work / "exported.json"))
imported = bpy.context.view_layer.objects.active
assert imported is not None and imported.select_get(), "the imported sketch is not active and selected"
assert len(keys_of(imported)) == len(keys), f"imported with {len(keys_of(imported))} F-curves"
assert len(spline_points(imported)) == 5, f"imported {len(spline_points(imported))} strokes"
print("OK")
