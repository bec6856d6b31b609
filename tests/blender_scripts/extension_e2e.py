"""In a fresh Blender (BLENDER_USER_RESOURCES empty): install the extension zip, point it at a
backend Python, and drive Generate, Animate, Bake, export/import and save/reload through
``bpy.ops`` exactly as a script or the panel would. Prints one RESULT JSON line.

argv: zip, backend python, tiny SD folder, tiny text-to-video folder, work folder
"""

import json
import sys
from pathlib import Path

import bpy

zip_path, python, sd_model, video_model, work = sys.argv[1:6]
work = Path(work)
MODULE = "bl_ext.user_default.doodle4d"
seen: dict = {"version": bpy.app.version_string}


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
seen["enabled"] = MODULE in bpy.context.preferences.addons
prefs = bpy.context.preferences.addons[MODULE].preferences

bpy.ops.wm.read_homefile(use_empty=True)
prefs.backend_python = str(work / "no-such-python")
seen["missing_backend"] = attempt(
    lambda: bpy.ops.doodle4d.generate(prompt="a horse", image_model=sd_model, iterations=2)
)
prefs.backend_python = python
seen["empty_prompt"] = attempt(lambda: bpy.ops.doodle4d.generate(prompt="  "))
seen["bad_model"] = attempt(
    lambda: bpy.ops.doodle4d.generate(prompt="a horse", image_model=str(work / "nowhere"), iterations=2)
)
seen["objects_after_errors"] = sorted(o.name for o in bpy.data.objects)

bpy.ops.doodle4d.generate(
    prompt="a horse", strokes=5, iterations=3, seed=1, image_model=sd_model, device="cpu",
    size=64, sds_resolution=64, output="BOTH",
)  # fmt: skip
curve = next(o for o in bpy.data.objects if o.type == "CURVE")
document = json.loads(curve["doodle4d_sketch"])
seen["generate"] = {
    "types": sorted(o.type for o in bpy.data.objects),
    "points": spline_points(curve),
    "document_points": document["control_points"],
    "active": bpy.context.view_layer.objects.active.name,
}
bpy.context.view_layer.objects.active = curve
bpy.context.scene.doodle4d.start_frame = 10
bpy.context.scene.doodle4d.frame_step = 2
bpy.ops.doodle4d.animate(
    motion_prompt="a horse galloping", iterations=2, frames=4, video_model=video_model, device="cpu", size=64
)
animated = json.loads(curve["doodle4d_sketch"])
first_keys = keys_of(curve)
bpy.ops.doodle4d.bake()
seen["animate"] = {
    "frames": animated["frames"],
    "keys": keys_of(curve),
    "keys_before_rebake": first_keys,
    "motion_prompt": animated["motion_prompt"],
}
bpy.ops.doodle4d.export_sketch(filepath=str(work / "exported.json"))
blend = work / "scene.blend"
bpy.ops.wm.save_as_mainfile(filepath=str(blend))
bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.wm.open_mainfile(filepath=str(blend))
curve = next(o for o in bpy.data.objects if o.type == "CURVE")
seen["reloaded"] = {"document": json.loads(curve["doodle4d_sketch"]), "keys": keys_of(curve)}
bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.doodle4d.import_sketch(filepath=str(work / "exported.json"))
imported = bpy.context.view_layer.objects.active
seen["imported"] = {"points": spline_points(imported), "keys": len(keys_of(imported))}
print("RESULT " + json.dumps(seen))
