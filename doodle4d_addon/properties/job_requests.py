"""The worker messages the operators send (Generate, Refine and Complete, Sketch Selected Mesh,
Animate's options): built from the panel's settings and the operator's own keyword arguments, as
the batch builds them from its flags (core.config.requests.build_requests)."""

from __future__ import annotations

import math

import bpy
import numpy as np

from ..blender_data import documents, objects
from ..core.config.fields import to_dict
from ..core.config.limits import check_start
from ..core.config.requests import OPTIONS, build_requests
from ..core.errors import Doodle4DError
from ..core.worker.protocol import Generate

PREVIEW_EVERY = 5


def settings(context):
    return context.scene.doodle4d


def option_values(op, context, keywords: dict[str, str]) -> dict:
    """The panel's values of core.config.requests.OPTIONS, with the operator's keyword arguments (those
    set by the caller, ``is_property_set``) in place of the panel's: ``keywords`` maps the
    operator's property names to option names."""
    s = settings(context)
    values = {option.name: getattr(s, option.name) for option in OPTIONS}
    for prop, name in keywords.items():
        if op.properties.is_property_set(prop):
            values[name] = getattr(op, prop)
    return values


def set_by_user(op, context, keywords: dict[str, str]) -> set[str]:
    """The options the artist chose: those whose panel value is not its default (floats compared
    at Blender's single precision) and the operator's keyword arguments set by the caller. With the
    toy priors the others take the toy defaults, as the batch's flags not given do
    (:func:`core.config.toy_settings.apply_defaults`)."""
    s = settings(context)
    chosen = {option.name for option in OPTIONS if not _same(getattr(s, option.name), option.default)}
    return chosen | {name for prop, name in keywords.items() if op.properties.is_property_set(prop)}


def _same(value, default) -> bool:
    if isinstance(default, float) and isinstance(value, (int, float)):
        return math.isclose(value, default, rel_tol=1e-6, abs_tol=1e-9)
    return value == default


GENERATE_KEYWORDS = {
    name: name
    for name in (
        "strokes",
        "iterations",
        "seed",
        "guidance_scale",
        "image_model",
        "device",
        "size",
        "sds_resolution",
    )
}
ANIMATE_KEYWORDS = {
    "iterations": "motion_iterations",
    "frames": "frames",
    "seed": "seed",
    "video_model": "video_model",
    "device": "device",
    "size": "motion_size",
}


def selected_sketches(context) -> list:
    """The selected Curve and Grease Pencil objects, the active one first: the strokes Refine and
    Complete start from."""
    selected = [o for o in context.selected_objects if o.type in objects.SKETCH_TYPES]
    active = context.active_object
    if active in selected:
        selected.remove(active)
        selected.insert(0, active)
    return selected


def starting_strokes(context, start: str, new_strokes: int) -> tuple[list, dict]:
    """The selected objects and the worker message's ``init_points`` / ``locked`` for Refine (all
    their strokes optimised) and Complete (all kept exactly, ``new_strokes`` added); hand-drawn
    strokes are fitted to cubics as Animate fits them, in world space."""
    sources = selected_sketches(context)
    if not sources:
        verb = "refine" if start == "REFINE" else "complete"
        raise Doodle4DError(f"Select the Curve or Grease Pencil strokes to {verb}.")
    points = np.concatenate([documents.document_of(obj).control_points for obj in sources])
    locked = list(range(len(points))) if start == "COMPLETE" else []
    check_start(len(points), locked, new_strokes)
    return sources, {"init_points": points.tolist(), "locked": locked}


def stage1_request(op, context) -> Generate:
    """Generate's worker message: the prompt (the operator's, else the panel's), the panel's
    mesh file, if one is chosen (then the prompt may be empty), and for Refine and Complete the
    selected strokes."""
    prompt = op.prompt if op.properties.is_property_set("prompt") else settings(context).prompt
    mesh_file = settings(context).mesh_file
    mesh = bpy.path.abspath(mesh_file) if mesh_file else ""
    if not prompt.strip() and not mesh:
        raise Doodle4DError(
            "The prompt is empty: describe what to draw, for example 'a horse', or choose a mesh file."
        )
    keywords = {**GENERATE_KEYWORDS, "new_strokes": "new_strokes"}
    values, given = option_values(op, context, keywords), set_by_user(op, context, keywords)
    generate, _ = build_requests(values, prompt=prompt, mesh=mesh, given=given)
    generate.stage1.preview_every = PREVIEW_EVERY
    if op.start_from == "RANDOM":
        return Generate(request=to_dict(generate))
    op._sources, start = starting_strokes(context, op.start_from, generate.new_strokes)
    return Generate(request=to_dict(generate), **start)


# Object types whose evaluated geometry ``to_mesh()`` turns into a surface (a curve only with a
# bevel or extrusion, a text always).
MESH_TYPES = ("MESH", "CURVE", "SURFACE", "META", "FONT")
SKETCH_MESH_KEYWORDS = {**GENERATE_KEYWORDS, **{name: name for name in ("mesh_strokes", "mesh_iterations")}}


def mesh_of(obj, depsgraph) -> dict:
    """The worker's ``mesh`` of an object: its evaluated surface (modifiers applied) as triangles,
    the vertices in world space (``matrix_world`` applied; Blender's axes, Z up)."""
    if obj is None or obj.type not in MESH_TYPES:
        raise Doodle4DError("Select a mesh object to sketch: the sketch follows the active object's surface.")
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        mesh.calc_loop_triangles()
        count = len(mesh.loop_triangles)
        if count == 0:
            raise Doodle4DError(f"{obj.name} has no faces: a sketch of a mesh needs a surface to follow.")
        co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
        faces = np.empty(count * 3, dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", faces)
    finally:
        evaluated.to_mesh_clear()
    matrix = np.array(evaluated.matrix_world, dtype=np.float64)
    world = co.reshape(-1, 3).astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
    return {"name": obj.name, "vertices": world.tolist(), "faces": faces.reshape(-1, 3).tolist()}


def sketch_mesh_request(op, context) -> Generate:
    """The worker message of Sketch Selected Mesh: the active object's world-space surface, and
    the prompt (the operator's, else the panel's) when there is one; with none, the mesh guides
    alone, with the mesh run's strokes and iterations."""
    prompt = op.prompt if op.properties.is_property_set("prompt") else settings(context).prompt
    mesh = mesh_of(context.active_object, context.evaluated_depsgraph_get())
    values = option_values(op, context, SKETCH_MESH_KEYWORDS)
    given = set_by_user(op, context, SKETCH_MESH_KEYWORDS)
    generate, _ = build_requests(values, prompt=prompt, given=given)
    generate.stage1.preview_every = PREVIEW_EVERY
    return Generate(request=to_dict(generate), mesh=mesh)
