"""In a fresh Blender with the extension installed: Refine and Complete from the artist's own
strokes, the run state that belongs to the running Blender (saving and loading during a run), the
presets, the sub-panels, drag and drop, and the time left. Each check asserts with a message; the
script prints ``OK`` once all have passed.

argv: zip, backend python, tiny SD folder, work folder, expected.json (the new strokes' init, as
the core draws it for the 4 strokes written below)
"""

import json
import os
import sys
import time
from pathlib import Path

import bpy

sys.path.insert(0, str(Path(__file__).parent))
from operator_calls import attempt

zip_path, python, sd_model, work, expected_path = sys.argv[1:6]
work = Path(work)
MODULE = "bl_ext.user_default.doodle4d"
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
bpy.context.preferences.addons[MODULE].preferences.backend_python = python
jobs = sys.modules[MODULE + ".operators.jobs"]
objects = sys.modules[MODULE + ".blender_data.objects"]
pencil = sys.modules[MODULE + ".blender_data.pencil"]
documents = sys.modules[MODULE + ".blender_data.documents"]
presets = sys.modules[MODULE + ".operators.presets"]
expected = json.loads(Path(expected_path).read_text())
TINY = dict(iterations=3, image_model=sd_model, device="cpu", size=64, sds_resolution=64, seed=0)


def fresh() -> None:
    bpy.ops.wm.read_homefile(use_empty=True)


def spline_points(obj) -> list:
    """Every spline's (co, handle_right, handle_left, co) exactly as Blender holds them."""
    return [
        [tuple(s.bezier_points[0].co), tuple(s.bezier_points[0].handle_right),
         tuple(s.bezier_points[1].handle_left), tuple(s.bezier_points[1].co)]
        for s in obj.data.splines
    ]  # fmt: skip


def select_only(obj) -> None:
    for other in bpy.context.view_layer.objects:
        other.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj


def artist_curve(name: str, strokes: list):
    """A Curve of two-point Bézier splines with no sketch stored on it: as an artist draws one."""
    obj = objects.build_curve_object(name, strokes, "")
    if objects.DOCUMENT_PROPERTY in obj:
        del obj[objects.DOCUMENT_PROPERTY]
    return obj


def made_by(before: set) -> list:
    return [o for o in bpy.data.objects if o.name not in before]


# --- Complete: 4 strokes of the artist's, locked, and 8 new ones ----------------------------------
fresh()
mine = artist_curve("My Strokes", expected["given"])
select_only(mine)
given = spline_points(mine)
before = {o.name for o in bpy.data.objects}
result = bpy.ops.doodle4d.generate(
    start_from="COMPLETE", new_strokes=8, prompt="a horse", output="CURVE", **TINY
)
assert result == {"FINISHED"}, f"Complete gave {result}: {bpy.context.window_manager.doodle4d_run.message}"
made = made_by(before)
assert [o.type for o in made] == ["CURVE"], f"Complete made {[(o.name, o.type) for o in made]}"
completed = made[0]
assert completed.name.startswith("My Strokes Completed"), completed.name
assert len(completed.data.splines) == 12, f"{len(completed.data.splines)} splines, not 4 + 8"
points = spline_points(completed)
assert points[:4] == given, "the locked strokes are not bit-identical after Complete"
moved = max(
    abs(a - b)
    for stroke, init in zip(points[4:], expected["new_init"], strict=True)
    for p, q in zip(stroke, init, strict=True)
    for a, b in zip(p, q, strict=True)
)
assert moved > 1e-5, f"the new strokes did not move from their init (at most {moved})"
assert spline_points(mine) == given, "Complete changed the artist's own object"
stored = json.loads(completed[objects.DOCUMENT_PROPERTY])
assert stored["settings"]["start"] == {"given": 4, "locked": [0, 1, 2, 3], "added": 8}, stored["settings"]
kept = jobs._WARM["job"]
assert kept is not None and kept.process.poll() is None, "Complete did not keep its worker"

# Nothing selected, or everything locked and nothing added: one sentence, nothing made.
fresh()
error = attempt(lambda: bpy.ops.doodle4d.generate(start_from="REFINE", prompt="a horse", **TINY))
assert "Select the Curve or Grease Pencil strokes to refine" in error, error
mine = artist_curve("Mine", expected["given"])
select_only(mine)
error = attempt(
    lambda: bpy.ops.doodle4d.generate(start_from="COMPLETE", new_strokes=0, prompt="a horse", **TINY)
)
assert "nothing to optimise" in error and len(bpy.data.objects) == 1, (error, list(bpy.data.objects))

# --- Refine a hand-drawn Grease Pencil drawing ------------------------------------------------------
fresh()
data = pencil._grease_pencil_datablocks().new("Drawing")
drawing_obj = bpy.data.objects.new("Drawing", data)
bpy.context.scene.collection.objects.link(drawing_obj)
drawing = data.layers.new("Lines").frames.new(bpy.context.scene.frame_current).drawing
lines = expected["drawn"]
drawing.add_strokes([len(line) for line in lines])
for stroke, line in zip(drawing.strokes, lines, strict=True):
    for point, position in zip(stroke.points, line, strict=True):
        point.position = position
select_only(drawing_obj)
start = documents.document_of(drawing_obj).control_points.tolist()
before = {o.name for o in bpy.data.objects}
result = bpy.ops.doodle4d.generate(start_from="REFINE", prompt="a horse", output="GPENCIL", **TINY)
assert result == {"FINISHED"}, f"Refine gave {result}: {bpy.context.window_manager.doodle4d_run.message}"
made = made_by(before)
assert len(made) == 1 and made[0].type == "GREASEPENCIL", [(o.name, o.type) for o in made]
refined = documents.document_of(made[0]).control_points.tolist()
assert len(refined) == len(lines) == len(start), f"Refine made {len(refined)} strokes of {len(lines)}"
pairs = zip(refined, start, strict=True)
change = max(
    abs(a - b) for s, t in pairs for p, q in zip(s, t, strict=True) for a, b in zip(p, q, strict=True)
)
assert change > 1e-5, f"Refine left the strokes as drawn (at most {change})"
assert len(drawing.strokes) == len(lines), "Refine changed the drawing itself"
# The files loaded since Complete (fresh(): the home file, twice) left the idle worker alone.
assert jobs._WARM["job"] is kept and kept.process.poll() is None, "a file load stopped the idle worker"

# --- one job at a time, and the run state is this Blender's, never the file's ---------------------
seen: dict = {}
seen_left: list = []
original_pump = jobs._WorkerOperator.pump


def pump_then(action):
    def pump(self, context):
        over = original_pump(self, context)
        if not over and self._preview_obj is not None and "done" not in seen:
            seen["done"] = True
            seen["poll while running"] = bpy.ops.doodle4d.generate.poll()
            seen["running"] = bpy.context.window_manager.doodle4d_run.running
            seen["text"] = sys.modules[MODULE + ".ui.panel"].progress_text(
                bpy.context.window_manager.doodle4d_run
            )
            action(self)
        seen_left.append(bpy.context.window_manager.doodle4d_run.seconds_left)
        return over

    return pump


def save_and_cancel(op) -> None:
    bpy.ops.wm.save_as_mainfile(filepath=str(work / "during.blend"), copy=True)
    op.request_cancel()


fresh()
jobs._WorkerOperator.pump = pump_then(save_and_cancel)
bpy.ops.doodle4d.generate(prompt="a horse", **{**TINY, "iterations": 100000})
jobs._WorkerOperator.pump = original_pump
assert seen["poll while running"] is False, "Generate could start a second job"
assert seen["running"] is True, "the run state did not say a job runs"
bpy.ops.wm.open_mainfile(filepath=str(work / "during.blend"))
assert not bpy.context.window_manager.doodle4d_run.running, "a file saved during a run reopens running"
assert "running" not in bpy.context.scene.doodle4d.keys(), "the run state was saved into the file"
assert bpy.ops.doodle4d.generate.poll(), "Generate is disabled in a file saved during a run"

# Load another file during a run: the worker is gone within 2 s, and a new Generate runs.
fresh()
bpy.ops.wm.save_as_mainfile(filepath=str(work / "other.blend"))
stopped: dict = {}


def load_another(op) -> None:
    pid = op._job.process.pid
    loaded = time.monotonic()
    bpy.ops.wm.open_mainfile(filepath=str(work / "other.blend"))
    while time.monotonic() - loaded < 2.0:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            stopped["after"] = time.monotonic() - loaded
            break
        time.sleep(0.02)
    stopped["pid"] = pid


seen.clear()
fresh()
jobs._WorkerOperator.pump = pump_then(load_another)
bpy.ops.doodle4d.generate(prompt="a horse", **{**TINY, "iterations": 100000})
jobs._WorkerOperator.pump = original_pump
assert "after" in stopped, f"the worker (pid {stopped.get('pid')}) still runs 2 s after another file loaded"
state = bpy.context.window_manager.doodle4d_run
assert not jobs.job_running() and not state.running, "the add-on still believes a job runs"
assert "another file was loaded" in state.message, state.message
result = bpy.ops.doodle4d.generate(prompt="a cat", **TINY)
assert result == {"FINISHED"} and any(o.type == "CURVE" for o in bpy.data.objects), result

# --- presets: Draft then Paper set the documented values; a saved one reloads ----------------------
fresh()
s = bpy.context.scene.doodle4d
menu = presets.MENU
models = (s.image_model, s.video_model)
for name, values in (("Draft", presets.DRAFT), ("Paper", presets.PAPER), ("Toy Priors", presets.TOY)):
    bpy.ops.script.execute_preset(filepath=str(presets.builtin_path(name)), menu_idname=menu)
    got = {key: getattr(s, key) for key in values}
    assert all(abs(got[k] - v) < 1e-6 if isinstance(v, float) else got[k] == v for k, v in values.items()), (
        name,
        got,
    )
    assert getattr(bpy.types, menu).bl_label == name, getattr(bpy.types, menu).bl_label
assert (presets.DRAFT["iterations"], presets.PAPER["iterations"], presets.PAPER["frames"]) == (800, 4000, 24)
assert (s.image_model, s.video_model, s.frames) == ("toy", "toy", 8), (s.image_model, s.video_model, s.frames)
s.image_model, s.video_model = models  # the rest of the script runs the tiny models
s.strokes, s.iterations, s.frames, s.prompt = 7, 123, 9, "kept"
assert bpy.ops.doodle4d.preset_add(name="My Look") == {"FINISHED"}
saved = Path(bpy.utils.preset_paths(presets.SUBDIR)[0]) / "My_Look.py"
assert saved.is_file(), f"no preset file at {saved}: {list(saved.parent.iterdir())}"
s.strokes, s.iterations, s.frames, s.prompt = 16, 4000, 24, "other"
bpy.ops.script.execute_preset(filepath=str(saved), menu_idname=menu)
assert (s.strokes, s.iterations, s.frames) == (7, 123, 9), (s.strokes, s.iterations, s.frames)
assert s.prompt == "other", "a preset changed the prompt"

# --- the panel: sub-panels, the rarely used ones closed --------------------------------------------
panels = {
    cls.bl_label: cls
    for cls in (getattr(bpy.types, n) for n in dir(bpy.types) if n.startswith("VIEW3D_PT_doodle4d_"))
}
assert set(panels) == {"Prompt", "Sketch", "Motion", "Mesh", "Models & Performance", "Bake"}, set(panels)
assert all(cls.bl_parent_id == "VIEW3D_PT_doodle4d" for cls in panels.values())
closed = {label for label, cls in panels.items() if "DEFAULT_CLOSED" in getattr(cls, "bl_options", set())}
assert closed == {"Mesh", "Models & Performance", "Bake"}, closed

# --- no sentinels: every keyword argument unset takes the panel's value ---------------------------
for idname in ("generate", "sketch_mesh", "animate"):
    rna = getattr(bpy.ops.doodle4d, idname).get_rna_type()
    for prop in rna.properties:
        if prop.type == "ENUM":
            assert "PANEL" not in [item.identifier for item in prop.enum_items], (idname, prop.identifier)

# --- time left, from the measured rate, and the estimate before a run ------------------------------
lefts = [x for x in seen_left if x >= 0]
assert lefts and min(lefts) > 10, (
    f"no time left from the measured rate during a 100000-iteration run: {seen_left[:20]}"
)
assert " left" in seen["text"] and "Stage I" in seen["text"], seen["text"]
panel = sys.modules[MODULE + ".ui.panel"]
lines = panel.estimate_lines(bpy.context.scene.doodle4d)
assert lines and lines[0][0].startswith("Stage I"), lines

# --- drag and drop: a sketch file dropped on the viewport imports ----------------------------------
fresh()
handler = bpy.types.DOODLE4D_FH_sketch
assert handler.bl_import_operator == "doodle4d.import_sketch" and handler.bl_file_extensions == ".json"
sketch, second = work / "dropped.json", work / "second.json"  # written by the test, as the core does
assert bpy.ops.doodle4d.import_sketch("INVOKE_DEFAULT", filepath=str(sketch)) == {"FINISHED"}
curves = [o for o in bpy.data.objects if o.type == "CURVE"]
assert len(curves) == 1 and curves[0].name == "a dropped horse", [o.name for o in bpy.data.objects]
assert len(curves[0].data.splines) == 4
files = [{"name": sketch.name}, {"name": second.name}]
result = bpy.ops.doodle4d.import_sketch("INVOKE_DEFAULT", directory=str(work), files=files)
assert result == {"FINISHED"} and len([o for o in bpy.data.objects if o.type == "CURVE"]) == 3, result

print("OK")
sys.stdout.flush()
os._exit(0)  # Blender 4.5 as a module can hang in its exit after a file load inside an operator
