"""In a fresh Blender (BLENDER_USER_RESOURCES empty): install the extension zip, point it at a
backend Python, and animate a mesh of the artist's own offline: Sketch Selected Mesh on a chair
made here from cubes (a shape the toy priors never saw), then Animate on the toy video prior with
each motion prompt given, both through the panel's operators and the real worker. Each step is
checked here, with a message:

* the Mesh panel draws the motion prompt, the video model and the Animate button under Sketch
  Selected Mesh;
* the sketch is active after Sketch Selected Mesh, and Animate needs nothing else: no prompt, no
  download (the toy video prior ships with the extension);
* each motion's frames (the document the sketch holds): the toy prior's eight frames, finite, the
  sketch moved (by more than 5 % of its radius somewhere) and never more than two radii from
  where it stood, the motion search's choice recorded; read by ``bench/motion_fit.py`` (turn,
  sway, lift, scale, whether the prompted kind reaches its goal) and printed as
  ``MOTION <prompt> <json>`` for docs/models.md, not asserted: how far a mesh the priors never saw
  moves is the benchmark's to report (``bench/prompt_following.py``, the chair and the mug).

argv: zip, backend python, work folder, motion prompts (comma-separated)
"""

import importlib
import json
import sys
from pathlib import Path

import bpy
import numpy as np
from panel_recorder import draw_recorded

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
from bench.motion_fit import fit_motion, motion_goals, motion_ok  # noqa: E402  (NumPy only)

zip_path, python, work, motions = sys.argv[1], sys.argv[2], Path(sys.argv[3]), sys.argv[4].split(",")
MODULE = "bl_ext.user_default.doodle4d"

bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
assert MODULE in bpy.context.preferences.addons, f"{MODULE} not enabled after install"
bpy.context.preferences.addons[MODULE].preferences.backend_python = python
panel = importlib.import_module(MODULE + ".ui.panel")
bpy.ops.wm.read_homefile(use_empty=True)
s = bpy.context.scene.doodle4d


log = {"props": [], "operators": []}
cls = panel.VIEW3D_PT_doodle4d_mesh
draw_recorded(cls, bpy.context, log)
after = log["operators"].index("doodle4d.sketch_mesh")
assert "doodle4d.animate" in log["operators"][after:], f"no Animate under Sketch Selected Mesh: {log}"
assert {"motion_prompt", "video_model"} <= set(log["props"]), f"the Mesh panel's rows: {log['props']}"

# A chair: a seat, a back and four legs, joined into one mesh object.
parts = [((0, 0, 0.5), (0.5, 0.5, 0.06)), ((0, 0.44, 1.0), (0.5, 0.06, 0.45))]
parts += [((x, y, 0.22), (0.05, 0.05, 0.25)) for x in (-0.42, 0.42) for y in (-0.42, 0.42)]
for location, scale in parts:
    bpy.ops.mesh.primitive_cube_add(size=2.0, location=location, scale=scale)
for obj in bpy.data.objects:
    obj.select_set(True)
bpy.ops.object.join()
chair = bpy.context.active_object
chair.name = "Chair"

s.prompt, s.video_model, s.mesh_strokes = "", "toy", 16
result = bpy.ops.doodle4d.sketch_mesh(device="cpu")
run = bpy.context.window_manager.doodle4d_run
assert result == {"FINISHED"}, f"Sketch Selected Mesh gave {result}: {run.message}"
sketch = bpy.context.view_layer.objects.active
assert sketch is not None and sketch.name == "Chair Sketch", f"active after sketching: {sketch}"

for motion in motions:
    bpy.context.view_layer.objects.active = sketch
    sketch.select_set(True)
    s.motion_prompt = motion
    result = bpy.ops.doodle4d.animate(device="cpu", bake=False)
    assert result == {"FINISHED"}, f"Animate '{motion}' gave {result}: {run.message}"
    document = json.loads(sketch["doodle4d_sketch"])
    frames = np.asarray(document["frames"], dtype=np.float64)
    assert frames.shape[0] == 8 and np.isfinite(frames).all(), f"{motion}: frames {frames.shape}"
    rest = frames[0].reshape(-1, 3)
    radius = float(np.linalg.norm(rest - rest.mean(0), axis=1).max())
    moved = float(np.linalg.norm(frames.reshape(8, -1, 3) - rest, axis=-1).max()) / radius
    assert 0.05 < moved < 2.0, f"{motion}: the sketch moved {moved:.3f} radii at most"
    search = document["settings"]["motion"].get("motion_search_result")
    assert search is not None and search["chosen"], f"{motion}: no motion search recorded"
    fit = fit_motion(frames)
    shown = {k: fit[k] for k in ("turn_deg", "sway_max_deg", "lift_range", "scale_min", "scale_max")}
    goals = {"kind": motion_ok(motion, fit), **motion_goals(motion, fit), "search": search["chosen"]}
    print(f"MOTION {motion} {json.dumps({**shown, **goals})}", flush=True)
print("OK")
