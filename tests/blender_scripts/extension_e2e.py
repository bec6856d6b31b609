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
from operator_calls import attempt

zip_path, python, sd_model, video_model, work = sys.argv[1:6]
work = Path(work)
MODULE = "bl_ext.user_default.doodle4d"


def keys_of(obj) -> dict:
    """Every key of the object's and its curve's F-curves, by owner and channel."""
    from bpy_extras import anim_utils

    keys = {}
    for owner, prefix in ((obj, "object."), (obj.data, "")):
        anim = owner.animation_data
        if anim is None or anim.action is None:
            continue
        bag = anim_utils.action_get_channelbag_for_slot(anim.action, anim.action_slot)
        for f in bag.fcurves:
            keys[f"{prefix}{f.data_path}[{f.array_index}]"] = [list(k.co) for k in f.keyframe_points]
    return keys


def shown_at(obj, number: int) -> np.ndarray:
    """The curve's control points in world space at a scene frame, as Blender evaluates them."""
    bpy.context.scene.frame_set(number)
    matrix = obj.matrix_world
    return np.array([[list(matrix @ v) for v in stroke] for stroke in local_strokes(obj)])


def spline_points(obj) -> list:
    out = []
    for spline in obj.data.splines:
        a, b = spline.bezier_points
        out.append([list(a.co), list(a.handle_right), list(b.handle_left), list(b.co)])
    return out


def local_strokes(obj) -> list:
    pairs = (spline.bezier_points for spline in obj.data.splines)
    return [[a.co, a.handle_right, b.handle_left, b.co] for a, b in pairs]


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
jobs = sys.modules[MODULE + ".operators.jobs"]
assert jobs._WARM["job"] is None, "a worker that answered an error was kept for the next run"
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
worker = jobs._WARM["job"]  # kept after Generate, and Animate runs in it (no second torch import)
assert worker is not None and worker.process.poll() is None, "Generate did not keep its worker"
bpy.context.scene.doodle4d.start_frame = 10
bpy.context.scene.doodle4d.frame_step = 2
bpy.ops.doodle4d.animate(
    motion_prompt="a horse galloping", iterations=2, frames=4, video_model=video_model, device="cpu", size=64
)
assert jobs._WARM["job"] is worker and worker.process.poll() is None, "Animate did not reuse the worker"
animated = json.loads(curve["doodle4d_sketch"])
first_keys = keys_of(curve)
bpy.ops.doodle4d.bake()
# Animate + Bake (the panel's rig bake): the object's 9 transform channels keyed, every key at 10,
# 12, 14 or 16, and what the scene shows there (world space) the document's frames, within the
# bake's tolerance (√3 × 1e-3 of the sketch's size).
frames = np.asarray(animated["frames"])  # (K, N, 4, 3)
keys = keys_of(curve)
assert frames.shape == (4, 5, 4, 3), f"frames of shape {frames.shape}"
assert animated["motion_prompt"] == "a horse galloping", animated["motion_prompt"]
transforms = {f"object.{p}[{i}]" for p in ("location", "rotation_euler", "scale") for i in range(3)}
assert {k for k in keys if k.startswith("object.")} == transforms, f"the rig's F-curves: {sorted(keys)}"
times = {t for channel in keys.values() for t, _ in channel}
assert times <= {10, 12, 14, 16}, f"keyed at {sorted(times)}"
bound = 3**0.5 * curve["doodle4d_key_tolerance"] * 1.0001 + 1e-6
for k, number in enumerate([10, 12, 14, 16]):
    error = np.linalg.norm(shown_at(curve, number) - frames[k], axis=-1).max()
    assert error <= bound, f"frame {number} shows the document's frame {k} {error} off (bound {bound})"
# Re-baking replaced the keys with the same ones: same F-curves, same keys.
assert keys == first_keys, "re-baking changed the keys"
# Keep My Keys: the animator lifts the sketch at frame 14 (a key on the object's Z location);
# Animate again keeps that frame as set (it is pinned) and optimises the others around it.
bpy.context.scene.frame_set(14)
curve.location[2] += 0.05
curve.keyframe_insert("location", index=2, frame=14)
lifted = shown_at(curve, 14)
bpy.ops.doodle4d.animate(
    motion_prompt="a horse galloping", iterations=2, video_model=video_model, device="cpu", size=64
)
again = json.loads(curve["doodle4d_sketch"])
assert 2 in again["pinned"] and len(again["frames"]) == 4, f"pinned {again['pinned']}"
error = np.linalg.norm(np.asarray(again["frames"][2]) - lifted, axis=-1).max()
assert error <= bound, f"the kept frame moved by {error} (bound {bound})"
free = [k for k in range(4) if k not in again["pinned"]]
assert free and not np.allclose(np.asarray(again["frames"])[free], frames[free], atol=1e-7), (
    "nothing was optimised"
)
bpy.ops.doodle4d.animate(
    motion_prompt="a horse galloping",
    iterations=2,
    video_model=video_model,
    device="cpu",
    size=64,
    keep_keys=False,
)
assert json.loads(curve["doodle4d_sketch"])["pinned"] == [], "Keep My Keys off still pinned frames"
animated = json.loads(curve["doodle4d_sketch"])
frames = np.asarray(animated["frames"])
bpy.ops.doodle4d.bake()
keys = keys_of(curve)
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
assert keys_of(imported).keys() == keys.keys(), f"imported with the F-curves {sorted(keys_of(imported))}"
assert len(spline_points(imported)) == 5, f"imported {len(spline_points(imported))} strokes"
print("OK")
