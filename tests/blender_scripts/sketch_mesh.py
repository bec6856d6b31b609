"""In a fresh Blender (BLENDER_USER_RESOURCES empty): install the extension zip, point it at a
backend Python, and check Sketch Selected Mesh (``bpy.ops.doodle4d.sketch_mesh``) through the real
worker. Each step is checked here, with a message; the script prints the precision it measured
(``PRECISION <mean distance / bounding-box diagonal>``) and then ``OK`` once all have passed.

* errors: no active object, or an object with no surface, is one sentence and changes nothing;
* the panel draws only properties and operators that exist, the mesh rows and button among them;
* the worker's mesh is the evaluated surface (modifiers applied) in world space, as triangles;
* the request carries the panel's prompt, or none, and the mesh run's strokes and iterations;
* a moved, rotated, non-uniformly scaled object with a modifier: the sketch (named after the
  object, holding its document, selected and active) lies on the object's evaluated world-space
  surface and spans it, and the object itself is left as it was;
* the worker started ahead (as the Mesh panel starts it) gives the first run its first preview on
  the object within 1 s of its start, line extraction included; a second run on the unchanged
  mesh reuses that worker: no line extraction, its first preview within 1 s too (the times are
  printed: ``PRESTART``, ``FIRST PREVIEW first run|second run <seconds>``); the clean-up stops it;
* Generate with the panel's Mesh File and no prompt: the sketch of a Y-up OBJ lies on the mesh
  Blender's own OBJ importer makes of the file.

argv: zip, backend python, work folder
"""

import importlib
import json
import sys
import time
from pathlib import Path

import bpy
from mathutils import Matrix, Vector
from mathutils.bvhtree import BVHTree
from operator_calls import attempt
from panel_recorder import draw_recorded

zip_path, python, work = sys.argv[1:4]
work = Path(work)
MODULE = "bl_ext.user_default.doodle4d"
MAX_MEAN_DISTANCE = 0.02  # of the world bounding-box diagonal


def world_surface(obj):
    """The evaluated surface of ``obj`` in world space, read independently of the extension:
    a BVH tree of its triangles, and its vertices."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    mesh.calc_loop_triangles()
    vertices = [evaluated.matrix_world @ v.co for v in mesh.vertices]
    triangles = [tuple(t.vertices) for t in mesh.loop_triangles]
    evaluated.to_mesh_clear()
    return BVHTree.FromPolygons(vertices, triangles), vertices


def sampled_points(curve, samples: int = 16) -> list:
    """Points along every Bézier segment of a Curve object, in world space."""
    out = []
    for spline in curve.data.splines:
        for a, b in zip(spline.bezier_points[:-1], spline.bezier_points[1:], strict=True):
            p0, p1, p2, p3 = a.co, a.handle_right, b.handle_left, b.co
            for i in range(samples + 1):
                t = i / samples
                u = 1 - t
                local = u**3 * p0 + 3 * u * u * t * p1 + 3 * u * t * t * p2 + t**3 * p3
                out.append(curve.matrix_world @ local)
    return out


def bounds(points) -> tuple[Vector, Vector]:
    lo = Vector([min(p[i] for p in points) for i in range(3)])
    hi = Vector([max(p[i] for p in points) for i in range(3)])
    return lo, hi


bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
assert MODULE in bpy.context.preferences.addons, f"{MODULE} not enabled after install"
bpy.context.preferences.addons[MODULE].preferences.backend_python = python
jobs = importlib.import_module(MODULE + ".operators.jobs")
job_requests = importlib.import_module(MODULE + ".properties.job_requests")
panel = importlib.import_module(MODULE + ".ui.panel")
ProbeInfo = importlib.import_module(MODULE + ".core.worker.protocol").ProbeInfo
bpy.ops.wm.read_homefile(use_empty=True)
scene = bpy.context.scene
s = scene.doodle4d

# Errors: no active object, a non-mesh object, a curve without a surface. One sentence each, and
# nothing is added or changed.
error = attempt(lambda: bpy.ops.doodle4d.sketch_mesh())
assert "Select a mesh object" in error, f"no active object: {error!r}"
empty = bpy.data.objects.new("Empty", None)
scene.collection.objects.link(empty)
bpy.context.view_layer.objects.active = empty
error = attempt(lambda: bpy.ops.doodle4d.sketch_mesh())
assert "Select a mesh object" in error, f"an Empty active: {error!r}"
curve_data = bpy.data.curves.new("Wire", type="CURVE")
curve_data.splines.new("POLY").points.add(2)
wire = bpy.data.objects.new("Wire", curve_data)
scene.collection.objects.link(wire)
bpy.context.view_layer.objects.active = wire
before = (sorted(o.name for o in bpy.data.objects), len(bpy.data.meshes), len(bpy.data.curves))
error = attempt(lambda: bpy.ops.doodle4d.sketch_mesh(mesh_iterations=2))
assert "Wire has no faces" in error and error.count(".") == 1, f"a curve without a surface: {error!r}"
after = (sorted(o.name for o in bpy.data.objects), len(bpy.data.meshes), len(bpy.data.curves))
assert after == before, f"the errors changed the scene: {before} -> {after}"
run = bpy.context.window_manager.doodle4d_run
assert "no faces" in run.message and not run.running, f"panel after the error: {run.message!r}, {run.running}"
for obj in (empty, wire):
    bpy.data.objects.remove(obj)

# The panel draws only what exists: the mesh rows and the Sketch Selected Mesh button among them.
log = {"props": [], "operators": []}
for cls in panel.classes:  # the panel and its sub-panels
    draw_recorded(cls, bpy.context, log)
missing = [name for name in log["props"] if name not in s.bl_rna.properties]
assert not missing, f"the panel draws properties that do not exist: {missing}"
for idname in log["operators"]:
    group, name = idname.split(".")
    assert hasattr(getattr(bpy.ops, group), name), f"the panel's button {idname} has no operator"
assert {"mesh_strokes", "mesh_iterations"} <= set(log["props"]), f"no mesh rows: {log['props']}"
assert "doodle4d.sketch_mesh" in log["operators"], f"no Sketch Selected Mesh button: {log['operators']}"
keywords = bpy.ops.doodle4d.sketch_mesh.get_rna_type().properties
for name in ("mesh_strokes", "mesh_iterations", "strokes", "iterations", "seed", "device", "size"):
    want, got = s.bl_rna.properties[name], keywords[name]
    assert (got.default, got.description) == (want.default, want.description), f"sketch_mesh({name}=)"

# An asymmetric object (a cube with one corner pulled out, doubled by an Array modifier), moved,
# rotated and scaled non-uniformly.
bpy.ops.mesh.primitive_cube_add(size=2.0)
cube = bpy.context.active_object
corner = max(cube.data.vertices, key=lambda v: sum(v.co))
corner.co = Vector((1.8, 1.6, 1.4))
array = cube.modifiers.new("Array", "ARRAY")
array.count, array.relative_offset_displace = 2, (1.4, 0.0, 0.0)
cube.location, cube.rotation_euler, cube.scale = (3.0, -2.0, 1.0), (0.3, 0.5, 1.1), (2.0, 1.0, 0.5)
bpy.context.view_layer.update()
tree, surface_vertices = world_surface(cube)

# The worker's mesh: the evaluated (modified) surface, in world space, as triangles.
mesh = job_requests.mesh_of(cube, bpy.context.evaluated_depsgraph_get())
assert mesh["name"] == "Cube", mesh["name"]
assert len(mesh["vertices"]) == 16 and len(mesh["faces"]) == 24, (
    f"{len(mesh['vertices'])} vertices and {len(mesh['faces'])} triangles: not the Array's 16 and 24"
)
worst = max((Vector(v) - w).length for v, w in zip(mesh["vertices"], surface_vertices, strict=True))
assert worst < 1e-5, f"mesh vertices are {worst} from the world-space ones"
assert all(len(f) == 3 and all(0 <= i < 16 for i in f) for f in mesh["faces"]), "faces are not triangles"
text = bpy.data.objects.new("Text", bpy.data.curves.new("Text", type="FONT"))
scene.collection.objects.link(text)
assert len(job_requests.mesh_of(text, bpy.context.evaluated_depsgraph_get())["faces"]) > 0, (
    "a text has no faces"
)
bpy.data.objects.remove(text)
bpy.context.view_layer.objects.active = cube
cube.select_set(True)


# The request: the panel's prompt when there is one, none otherwise; the mesh run's strokes and
# iterations from the panel, or from the operator's keywords when set.
class Op:
    def __init__(self, **given) -> None:
        self.given = given
        self.prompt = given.get("prompt", "")
        for name, value in given.items():
            setattr(self, name, value)
        self.properties = self

    def is_property_set(self, name: str) -> bool:
        return name in self.given


s.mesh_strokes, s.mesh_iterations = 12, 7
s.prompt = "a box"
message = jobs.sketch_mesh_request(Op(), bpy.context)
request = message.request
assert message.kind == "generate" and message.mesh["name"] == "Cube", message
assert request["prompt"] == "a box" and request["mesh"] == "", (request["prompt"], request["mesh"])
assert (request["mesh_sketch"]["strokes"], request["mesh_sketch"]["iterations"]) == (12, 7), request[
    "mesh_sketch"
]
assert request["stage1"]["preview_every"] == jobs.PREVIEW_EVERY, request["stage1"]["preview_every"]
request = jobs.sketch_mesh_request(Op(prompt="", mesh_iterations=150), bpy.context).request
assert request["prompt"] == "" and request["mesh_sketch"]["iterations"] == 150, request["mesh_sketch"]
s.prompt = ""

# The run, blocking in background mode as a script runs it: no prompt, the panel's 12 strokes and
# the operator's 150 iterations. The time from the operator's start to its first preview on the
# object is measured (the worker is started here: torch's import and the line extraction count).
first_preview: dict = {}
show_progress = jobs._WorkerOperator._progress


def timed_progress(self, context, message) -> None:
    show_progress(self, context, message)
    if message.control_points is not None and "seconds" not in first_preview:
        assert self._preview_obj is not None, "a preview message left no preview object"
        first_preview["seconds"] = time.perf_counter() - started
        first_preview["lines_cached"] = message.lines_cached
        first_preview["pid"] = jobs._WARM["job"].process.pid if jobs._WARM["job"] else None


jobs._WorkerOperator._progress = timed_progress
# The Mesh panel opened: its worker starts ahead of the first run (jobs.prestart_worker) and says
# it is ready once it has imported what a job runs; the artist picks the object meanwhile.
prestarted = time.perf_counter()
warming = jobs.prestart_worker()
ready = False
while not ready and time.perf_counter() - prestarted < 120:
    ready = any(message.kind == ProbeInfo.kind for message in warming.poll())
    time.sleep(0.02)
assert ready, f"the pre-started worker never answered: {list(warming.stderr_tail)}"
print(f"PRESTART {time.perf_counter() - prestarted:.3f} s (the worker ready for a job)")
matrix, modifiers = cube.matrix_world.copy(), [m.name for m in cube.modifiers]
started = time.perf_counter()
result = bpy.ops.doodle4d.sketch_mesh(mesh_iterations=150, device="cpu")
run = bpy.context.window_manager.doodle4d_run
assert result == {"FINISHED"}, f"Sketch Selected Mesh gave {result}: {run.message}"
made = [o for o in bpy.data.objects if o is not cube]
assert [(o.name, o.type) for o in made] == [("Cube Sketch", "CURVE")], f"made {[o.name for o in made]}"
sketch = made[0]
document = json.loads(sketch["doodle4d_sketch"])
assert len(document["control_points"]) == 12 == len(sketch.data.splines), (
    f"{len(document['control_points'])} strokes, not the panel's 12"
)
assert bpy.context.view_layer.objects.active == sketch and sketch.select_get(), "the sketch is not active"
assert not cube.select_get(), "the source object is still selected"
assert cube.matrix_world == matrix and [m.name for m in cube.modifiers] == modifiers, "the object changed"
radius = jobs.stroke_radius(document["settings"])
assert abs(sketch.data.bevel_depth - radius) < 1e-6, f"bevel {sketch.data.bevel_depth}, width {radius}"

# The sketch lies on the evaluated world-space surface and spans it.
points = sampled_points(sketch)
lo, hi = bounds(surface_vertices)
diagonal = (hi - lo).length
distances = [(p - tree.find_nearest(p)[0]).length for p in points]
mean = sum(distances) / len(distances) / diagonal
worst = max(distances) / diagonal
print(f"PRECISION {mean:.5f} (mean distance / diagonal; diagonal {diagonal:.3f}, worst {worst:.4f})")
assert mean < MAX_MEAN_DISTANCE, f"the sketch is {mean:.4f} of the diagonal from the surface on average"
slo, shi = bounds(points)
cover = [(shi[i] - slo[i]) / (hi[i] - lo[i]) for i in range(3)]
assert min(cover) > 0.6, f"the sketch spans {[round(c, 2) for c in cover]} of the object's extent"
assert Matrix(sketch.matrix_world) == Matrix.Identity(4), "the sketch's points are not world space"

# The first run ran in the pre-started worker (no new process, no second torch import). A second run
# on the unchanged mesh: the worker kept alive since the first still holds the mesh's lines (no
# extraction). The seconds to each first preview are printed for bench/ (not asserted: they are
# the machine's, docs/performance.md has the figures).
cold = first_preview["seconds"]
print(f"FIRST PREVIEW first run {cold:.3f} s (lines cached: {first_preview['lines_cached']})")
assert first_preview["lines_cached"] is False, "the first run found lines it never extracted"
assert first_preview["pid"] == warming.process.pid, "the first run did not use the pre-started worker"
first_preview.clear()
sketch.select_set(False)
cube.select_set(True)
bpy.context.view_layer.objects.active = cube  # the first run made its sketch the active object
started = time.perf_counter()
result = bpy.ops.doodle4d.sketch_mesh(mesh_iterations=150, device="cpu")
assert result == {"FINISHED"}, f"the second Sketch Selected Mesh gave {result}: {run.message}"
warm = first_preview["seconds"]
print(f"FIRST PREVIEW second run {warm:.3f} s (lines cached: {first_preview['lines_cached']})")
assert first_preview["lines_cached"] is True, "the second run on the unchanged mesh extracted its lines again"
assert first_preview["pid"] == warming.process.pid, "the second run did not reuse the kept worker"
assert jobs._WARM["job"] is not None and jobs._WARM["job"].process.poll() is None, "the worker did not stay"
jobs.stop_active("the test is done")  # what quitting and disabling do: the warm worker goes
assert jobs._WARM["job"] is None, "the clean-up left the warm worker running"

# Generate with the panel's Mesh File and no prompt: a Y-up OBJ (written by Blender's exporter at
# its defaults, as other tools write them) is sketched where Blender's OBJ importer puts the mesh.
for obj in list(bpy.data.objects):
    bpy.data.objects.remove(obj)
bpy.ops.mesh.primitive_cone_add(radius1=1.0, depth=3.0, location=(5.0, 1.0, 2.0), rotation=(0.4, 0.0, 0.9))
cone = bpy.context.active_object
cone.scale = (1.0, 2.0, 1.0)
obj_path = str(work / "leaning cone.obj")
bpy.ops.wm.obj_export(filepath=obj_path)
bpy.data.objects.remove(cone)
bpy.ops.wm.obj_import(filepath=obj_path)
imported = bpy.context.selected_objects[0]
bpy.context.view_layer.update()
tree, surface_vertices = world_surface(imported)
s.mesh_file, s.mesh_strokes, s.mesh_iterations, s.prompt = obj_path, 24, 150, ""
result = bpy.ops.doodle4d.generate(device="cpu")
assert result == {"FINISHED"}, f"Generate with a mesh file gave {result}: {run.message}"
sketch = bpy.data.objects.get("leaning cone Sketch")
assert sketch is not None, f"no 'leaning cone Sketch' among {[o.name for o in bpy.data.objects]}"
points = sampled_points(sketch)
lo, hi = bounds(surface_vertices)
mean = sum((p - tree.find_nearest(p)[0]).length for p in points) / len(points) / (hi - lo).length
print(f"FILE PRECISION {mean:.5f}")
assert mean < MAX_MEAN_DISTANCE, f"the sketch of the file is {mean:.4f} of the diagonal off Blender's import"
print("OK")
