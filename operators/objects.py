"""Sketch documents → Blender objects. bpy only, plain data in: no torch, no numpy, no ``core``
import, so this module works inside a stock Blender and from the headless batch entry alike. The
geometry and colour it writes come from ``strokes`` (no bpy, tested without Blender).

Two kinds of object hold a sketch:

* a Curve object (one two-point Bézier spline per stroke), animated by keyframing its spline points
  through the curve data's slotted action (Blender 4.4+);
* a Grease Pencil v3 object (one layer, strokes sampled from the Béziers), animated as one drawing per
  frame, the way a 2D animator's pencil test works.

Both run on Blender 4.5 LTS and 5.0; where the two differ, the helpers below say so.
"""

from __future__ import annotations

from collections.abc import Sequence

import bpy

from .strokes import (
    RGBA,
    Colours,
    Strokes,
    as_strokes,
    colour_hex,
    colours_from_flat,
    frame_numbers,
    rgba,
    sampled_positions,
    spline_point_values,
    stroke_colours,
)

DOCUMENT_PROPERTY = "doodle4d_sketch"
SKETCH_TYPES = ("CURVE", "GREASEPENCIL")  # the object types a sketch can be read from
OUTPUTS = ("CURVE", "GPENCIL", "BOTH")  # which objects a sketch is made as
GP_RADIUS_PROPERTY = "doodle4d_gp_radius"
GP_COLOURS_PROPERTY = "doodle4d_gp_colours"
GP_LAYER_NAME = "Strokes"

# Speed: a sketch may hold tens of thousands of strokes, so everything below writes Blender data in
# bulk (``foreach_set`` on a spline's points, a drawing's attributes, an F-curve's keys) and never
# through one RNA property per point. Setting ``point.co`` (or a handle, or a handle type) runs the
# curve's update, which looks the point's spline up by walking every spline from the first: one such
# write per point made importing N strokes O(N²) (20k strokes took 20 s, 200k did not finish).
# ``foreach_set`` skips that update; with FREE handles it has nothing to recompute anyway.


# --- materials ------------------------------------------------------------------------------------


def _set_surface_colour(material: bpy.types.Material, rgba: Sequence[float]) -> None:
    """Colour a mesh/curve material in the viewport and in renders.

    ``diffuse_color`` is what Solid view shows and what a node-less material renders (4.5 default);
    a 5.0 material always has a node tree with a Principled BSDF, whose Base Color is what renders, so
    both are set. ``use_nodes`` is left alone: it is deprecated in 5.0.
    """
    material.diffuse_color = tuple(rgba)
    if material.node_tree is not None:
        for node in material.node_tree.nodes:
            if node.type == "BSDF_PRINCIPLED":
                node.inputs["Base Color"].default_value = tuple(rgba)


def ink_material(name: str = "4-Doodle Ink", colour: Sequence[float] = (0.0, 0.0, 0.0)) -> bpy.types.Material:
    """A material for Curve strokes, black unless told (shared by all sketches: looked up by name)."""
    material = bpy.data.materials.get(name)
    if material is None:
        material = bpy.data.materials.new(name)
        _set_surface_colour(material, rgba(colour))
    return material


def _colour_material(colour: Sequence[float]) -> bpy.types.Material:
    """A Curve-stroke material of one colour, named by its hex code so equal colours share it."""
    return ink_material(f"4-Doodle Ink #{colour_hex(colour)}", rgba(colour)[:3])


def _enum_value(struct: type[bpy.types.bpy_struct], prop: str, identifier: str) -> int:
    """The integer behind an enum item: what ``foreach_set`` writes for an enum property (as
    ``bpy_extras.anim_utils`` does for keyframe interpolation, on 4.5 and 5.0 alike)."""
    items = struct.bl_rna.properties[prop].enum_items
    if identifier not in items:
        raise ValueError(f"{prop} must be one of {', '.join(items.keys())}, not {identifier!r}")
    return items[identifier].value


def _plain(values):
    """Nested lists from an array (a numpy array's ``tolist``, far faster than reading it element by
    element), anything else as it is; no numpy import, so this works in a stock Blender."""
    tolist = getattr(values, "tolist", None)
    return tolist() if callable(tolist) else values


def _channel_values(stroke: Sequence[Sequence[float]]) -> list[float]:
    """The 18 values a stroke's keyframes hold at one frame: per spline point (first, last), per
    property (co, handle_left, handle_right), x, y, z."""
    values = []
    for point in spline_point_values(stroke):
        for prop in ("co", "handle_left", "handle_right"):
            values += point[prop]
    return values


def _point_arrays(stroke: Sequence[Sequence[float]]) -> tuple[list[float], list[float], list[float]]:
    """co, handle_left and handle_right of a stroke's two spline points, 6 floats each (both points
    in a row): the layout ``foreach_set`` takes on a two-point spline's ``bezier_points``."""
    first, last = spline_point_values(stroke)
    return (
        [*first["co"], *last["co"]],
        [*first["handle_left"], *last["handle_left"]],
        [*first["handle_right"], *last["handle_right"]],
    )


def gp_ink_material(name: str = "4-Doodle GP Ink") -> bpy.types.Material:
    """A black stroke-only Grease Pencil material (shared by all sketches).

    A Grease Pencil object draws nothing with a plain material: it needs the material's Grease Pencil
    style, which ``materials.create_gpencil_data`` adds (same call on 4.5 and 5.0). Per-stroke colours
    come from the points' vertex colours, whose alpha mixes them over this black.
    """
    material = bpy.data.materials.get(name)
    if material is None or material.grease_pencil is None:
        material = bpy.data.materials.new(name)
        bpy.data.materials.create_gpencil_data(material)
        style = material.grease_pencil
        style.color = (0.0, 0.0, 0.0, 1.0)
        style.show_stroke = True
        style.show_fill = False
    return material


# --- Curve objects --------------------------------------------------------------------------------


def build_curve_object(
    name: str,
    control_points: Strokes,
    document_json: str,
    collection: bpy.types.Collection | None = None,
    bevel_depth: float = 0.003,
    colours: Colours | str | None = None,
) -> bpy.types.Object:
    """A Curve object with one Bézier spline per stroke.

    A cubic stroke (P0, P1, P2, P3) is a two-point Bézier spline, its handles all FREE and placed by
    :func:`strokes.spline_point_values`. The bevel makes the lines render; the document JSON is
    stored on the object so the sketch survives save and reload.

    ``colours`` (one (r, g, b[, a]) per stroke, or ``"depth"`` for :func:`strokes.depth_cue_colours`)
    gives each spline a material of its colour; materials are shared by colour, so re-building a
    sketch adds none. By default every stroke uses the one black ink.
    """
    control_points = as_strokes(_plain(control_points))
    per_stroke = stroke_colours(colours, control_points)
    curve = bpy.data.curves.new(name, type="CURVE")
    curve.dimensions = "3D"
    curve.bevel_depth = bevel_depth
    curve.bevel_resolution = 2
    if per_stroke is None:
        curve.materials.append(ink_material())
    else:  # one slot per material, in order of first use; a colour's material looked up once
        slots: dict[str, int] = {}
        by_hex: dict[str, int] = {}
        indices = []
        for colour in per_stroke:
            key = colour_hex(colour)
            if key not in by_hex:
                material = _colour_material(colour)
                if material.name not in slots:
                    slots[material.name] = len(curve.materials)
                    curve.materials.append(material)
                by_hex[key] = slots[material.name]
            indices.append(by_hex[key])
    free = [_enum_value(bpy.types.BezierSplinePoint, "handle_left_type", "FREE")] * 2
    splines = curve.splines
    for stroke in control_points:  # a handful of bulk writes per stroke, none per point
        points = splines.new("BEZIER").bezier_points
        points.add(1)
        points.foreach_set("handle_left_type", free)
        points.foreach_set("handle_right_type", free)
        co, handle_left, handle_right = _point_arrays(stroke)
        points.foreach_set("co", co)
        points.foreach_set("handle_left", handle_left)
        points.foreach_set("handle_right", handle_right)
    if per_stroke is not None:
        splines.foreach_set("material_index", indices)
    curve.update_tag()
    obj = bpy.data.objects.new(name, curve)
    obj[DOCUMENT_PROPERTY] = document_json
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


def set_curve_points(obj: bpy.types.Object, control_points: Strokes) -> None:
    """Move a sketch Curve's spline points to new (N, 4, 3) control points (the live preview).

    A two-point spline with FREE handles (what :func:`build_curve_object` makes) is written in bulk;
    any other spline point by point, through the RNA update that recomputes its non-free handles.
    """
    free = _enum_value(bpy.types.BezierSplinePoint, "handle_left_type", "FREE")
    for spline, stroke in zip(obj.data.splines, as_strokes(_plain(control_points)), strict=True):
        points = spline.bezier_points
        if len(points) == 2:
            left, right = [-1, -1], [-1, -1]
            points.foreach_get("handle_left_type", left)
            points.foreach_get("handle_right_type", right)
            if left == right == [free] * 2:
                co, handle_left, handle_right = _point_arrays(stroke)
                points.foreach_set("co", co)
                points.foreach_set("handle_left", handle_left)
                points.foreach_set("handle_right", handle_right)
                continue
        for point, value in zip(points, spline_point_values(stroke), strict=True):
            point.co = value["co"]
            point.handle_left, point.handle_right = value["handle_left"], value["handle_right"]
    obj.data.update_tag()


def grease_pencil_polylines(obj: bpy.types.Object) -> list[list[list[float]]]:
    """The points of every stroke in the sketch layer's (else the first layer's) drawing at the
    current frame, in world space: what an artist drew by hand."""
    layers = obj.data.layers
    layer = layers.get(GP_LAYER_NAME) or (layers[0] if len(layers) else None)
    frame = layer.current_frame() if layer is not None else None
    if frame is None:
        return []
    matrix = obj.matrix_world
    return [[list(matrix @ point.position) for point in stroke.points] for stroke in frame.drawing.strokes]


def curve_control_points(obj: bpy.types.Object) -> list[list[list[float]]]:
    """The (N, 4, 3) control points of a Curve object's two-point Bézier splines, world space."""
    matrix = obj.matrix_world
    strokes = []
    for spline in obj.data.splines:
        points = spline.bezier_points
        for first, last in zip(points[:-1], points[1:], strict=True):
            stroke = [first.co, first.handle_right, last.handle_left, last.co]
            strokes.append([list(matrix @ v) for v in stroke])
    return strokes


def _ensure_channelbag(action: bpy.types.Action, slot: bpy.types.ActionSlot) -> bpy.types.ActionChannelbag:
    """The action's channelbag for ``slot``, made (with a layer and a keyframe strip) when missing.

    Blender 5.0 ships this as ``bpy_extras.anim_utils.action_ensure_channelbag_for_slot``; 4.5 has
    only ``action_get_channelbag_for_slot``, so the same steps are done here with the RNA API both
    versions share (``layers.new``, ``strips.new(type='KEYFRAME')``, ``strip.channelbag(ensure=True)``).
    """
    from bpy_extras import anim_utils

    ensure = getattr(anim_utils, "action_ensure_channelbag_for_slot", None)
    if ensure is not None:
        return ensure(action, slot)
    layer = action.layers[0] if len(action.layers) else action.layers.new("Layer")
    strip = layer.strips[0] if len(layer.strips) else layer.strips.new(type="KEYFRAME")
    return strip.channelbag(slot, ensure=True)


def bake_curve_frames(
    obj: bpy.types.Object,
    frames: Sequence[Strokes],
    start_frame: int = 1,
    frame_step: int = 1,
    interpolation: str = "BEZIER",
) -> bpy.types.Action:
    """Keyframe every spline point's co, handle_left and handle_right for each of the K frames
    (K, N, 4, 3), at ``start_frame + k * frame_step``.

    The F-curves live in the curve data's action, in the channelbag of its slot (Blender 4.4+
    slotted actions; ``action.fcurves`` is gone in 5.0). Re-baking replaces the F-curves it writes
    (never duplicates keys) and leaves any other F-curve of that action alone. The scene's frame
    range is set to the baked span.
    """
    curve = obj.data
    frames = [as_strokes(_plain(frame)) for frame in _plain(frames)]
    count = len(curve.splines)
    if len(frames) == 0 or any(len(frame) != count for frame in frames):
        raise ValueError("the frames must hold one stroke per spline of the curve")
    keyed = _enum_value(bpy.types.Keyframe, "interpolation", interpolation)
    anim = curve.animation_data or curve.animation_data_create()
    if anim.action is None:
        anim.action = bpy.data.actions.new(f"{obj.name} Motion")
    action = anim.action
    if anim.action_slot is None:
        anim.action_slot = action.slots.new(id_type="CURVE", name=curve.name)
    channelbag = _ensure_channelbag(action, anim.action_slot)
    times = [float(number) for number in frame_numbers(len(frames), start_frame, frame_step)]
    interpolations = [keyed] * len(times)
    fcurves = channelbag.fcurves
    # One pass over the F-curves already there, instead of ``fcurves.find`` (a scan of them all) per
    # channel. ``fcurves.new`` still scans them (Blender checks that the path is free, and has no
    # bulk "new" in Python), which keeps baking quadratic in N, if about 3× faster than it was;
    # making every F-curve before any key keeps them close in memory, which speeds those scans up.
    existing = {(fcurve.data_path, fcurve.array_index): fcurve for fcurve in fcurves}
    made = []
    for i in range(count):
        for b in range(2):
            for prop in ("co", "handle_left", "handle_right"):
                path = f"splines[{i}].bezier_points[{b}].{prop}"
                for axis in range(3):
                    old = existing.pop((path, axis), None)
                    if old is not None:
                        fcurves.remove(old)
                    made.append(fcurves.new(path, index=axis))
    # Per stroke, its 18 channels' values over the K frames, in the F-curves' (point, prop, axis) order.
    values = [[_channel_values(stroke) for stroke in frame] for frame in frames]  # [K][N][18]
    for i in range(count):
        channels = zip(*(frame[i] for frame in values), strict=True)
        for fcurve, channel in zip(made[18 * i : 18 * i + 18], channels, strict=True):
            keys = fcurve.keyframe_points
            keys.add(len(times))
            keys.foreach_set("co", [c for key in zip(times, channel, strict=True) for c in key])
            keys.foreach_set("interpolation", interpolations)
            fcurve.update()
    scene = bpy.context.scene
    scene.frame_start = start_frame
    scene.frame_end = int(times[-1])
    return action


# --- Grease Pencil v3 objects ---------------------------------------------------------------------


def _grease_pencil_datablocks() -> bpy.types.BlendDataGreasePencils:
    """Where Grease Pencil v3 data lives: ``bpy.data.grease_pencils_v3`` in 4.3–4.5 (where
    ``grease_pencils`` still holds the legacy v2 type, which has no drawings), ``bpy.data.grease_pencils``
    from 5.0 on (v2 gone)."""
    if hasattr(bpy.data, "grease_pencils_v3"):
        return bpy.data.grease_pencils_v3
    return bpy.data.grease_pencils


def _attribute(drawing: bpy.types.GreasePencilDrawing, name: str, data_type: str) -> bpy.types.Attribute:
    """A point attribute of a drawing, added when missing (a fresh drawing holds only ``position``)."""
    attribute = drawing.attributes.get(name)
    if attribute is None:
        attribute = drawing.attributes.new(name, data_type, "POINT")
    return attribute


def _fill_drawing(
    drawing: bpy.types.GreasePencilDrawing,
    control_points: Strokes,
    samples: int,
    radius: float,
    colours: list[RGBA] | None,
) -> None:
    """Replace a drawing's strokes with one ``samples``-point stroke per Bézier stroke.

    Positions, radii and vertex colours are written through the attribute API with ``foreach_set``
    (one call per attribute, not one RNA access per point), which both 4.5 and 5.0 have.
    """
    if len(drawing.strokes):
        drawing.remove_strokes()
    if not control_points:
        return
    drawing.add_strokes([samples] * len(control_points))
    positions = sampled_positions(control_points, samples)
    _attribute(drawing, "position", "FLOAT_VECTOR").data.foreach_set("vector", positions)
    radii = [float(radius)] * (samples * len(control_points))
    _attribute(drawing, "radius", "FLOAT").data.foreach_set("value", radii)
    if colours is not None:
        flat = [c for colour in colours for _ in range(samples) for c in colour]
        _attribute(drawing, "vertex_color", "FLOAT_COLOR").data.foreach_set("color", flat)
    drawing.tag_positions_changed()


def _gp_layer(obj: bpy.types.Object) -> bpy.types.GreasePencilLayer:
    """The sketch's layer of a Grease Pencil object (made when missing)."""
    layers = obj.data.layers
    return layers.get(GP_LAYER_NAME) or layers.new(GP_LAYER_NAME)


def _replace_frame(layer: bpy.types.GreasePencilLayer, frame_number: int) -> bpy.types.GreasePencilFrame:
    """A fresh frame at ``frame_number``; any frame already there is removed first, so re-baking never
    stacks two drawings on one frame number (``frames.new`` refuses an occupied one)."""
    if any(frame.frame_number == frame_number for frame in layer.frames):
        layer.frames.remove(frame_number)
    return layer.frames.new(frame_number)


def build_grease_pencil_object(
    name: str,
    control_points: Strokes,
    document_json: str,
    collection: bpy.types.Collection | None = None,
    samples_per_stroke: int = 16,
    radius: float = 0.005,
    colours: Colours | str | None = None,
) -> bpy.types.Object:
    """A Grease Pencil v3 object drawing the sketch: layer "Strokes", one frame at the scene's current
    frame, one ``samples_per_stroke``-point stroke per Bézier stroke.

    Grease Pencil is how Blender users draw and animate line art, with per-point radius and vertex
    colour; a Curve object is the better source for editing the Béziers. ``radius`` is the stroke
    radius in scene units. ``colours`` (one (r, g, b[, a]) per stroke, or ``"depth"`` for
    :func:`strokes.depth_cue_colours`) become the points' vertex colours over the black GP ink. The
    radius and the colours are stored on the object, so :func:`bake_grease_pencil_frames` draws every
    frame alike; the document JSON is stored as on the Curve object.
    """
    control_points = as_strokes(_plain(control_points))
    per_stroke = stroke_colours(colours, control_points)
    data = _grease_pencil_datablocks().new(name)
    data.materials.append(gp_ink_material())
    obj = bpy.data.objects.new(name, data)
    obj[DOCUMENT_PROPERTY] = document_json
    obj[GP_RADIUS_PROPERTY] = float(radius)
    if per_stroke is not None:
        obj[GP_COLOURS_PROPERTY] = [c for colour in per_stroke for c in colour]
    layer = _gp_layer(obj)
    scene = bpy.context.scene
    frame = layer.frames.new(scene.frame_current if scene is not None else 1)
    _fill_drawing(frame.drawing, control_points, samples_per_stroke, radius, per_stroke)
    (collection or scene.collection).objects.link(obj)
    return obj


def bake_grease_pencil_frames(
    obj: bpy.types.Object,
    frames: Sequence[Strokes],
    start_frame: int = 1,
    frame_step: int = 1,
    samples_per_stroke: int = 16,
    colours: Colours | str | None = None,
) -> list[int]:
    """Draw each of the K frames (K, N, 4, 3) as its own drawing at ``start_frame + k * frame_step``
    on the object's "Strokes" layer; returns those frame numbers.

    A frame already at one of those numbers is replaced (re-baking never duplicates); frames at other
    numbers are kept (a Grease Pencil drawing holds until the next frame, so a kept frame past the
    baked span still shows from there on). Strokes get the radius and colours stored at build time,
    unless ``colours`` is given (``"depth"`` recomputes the depth cue for each frame). The scene's frame
    range is set to the baked span, as :func:`bake_curve_frames` does.
    """
    if len(frames) == 0:
        raise ValueError("no frames to bake")
    layer = _gp_layer(obj)
    radius = float(obj.get(GP_RADIUS_PROPERTY, 0.005))
    frames = [as_strokes(_plain(frame)) for frame in _plain(frames)]
    numbers = frame_numbers(len(frames), start_frame, frame_step)
    for number, strokes in zip(numbers, frames, strict=True):
        if colours is None:
            per_stroke = colours_from_flat(obj.get(GP_COLOURS_PROPERTY), len(strokes))
        else:
            per_stroke = stroke_colours(colours, strokes)
        _fill_drawing(_replace_frame(layer, number).drawing, strokes, samples_per_stroke, radius, per_stroke)
    scene = bpy.context.scene
    scene.frame_start = start_frame
    scene.frame_end = numbers[-1]
    return numbers


# --- one sketch, its objects ----------------------------------------------------------------------


def build_sketch_objects(
    name: str,
    control_points: Strokes,
    document_json: str,
    output: str = "CURVE",
    frames: Sequence[Strokes] | None = None,
    start_frame: int = 1,
    frame_step: int = 1,
    depth_colours: bool = False,
    pencil_name: str | None = None,
    preview: bpy.types.Object | None = None,
    select: bool = True,
    radius: float | None = None,
) -> list[bpy.types.Object]:
    """The objects of one sketch document, as Generate, Import and the batch make them.

    ``output`` (one of :data:`OUTPUTS`, any case) asks for a Curve object named ``name``, a Grease
    Pencil object named ``pencil_name`` (default ``name``), or both; each holds the document JSON.
    ``depth_colours`` colours the Grease Pencil strokes by depth; the Curve keeps the black ink.
    ``frames`` (K, N, 4, 3), when given, are baked onto every object made, at
    ``start_frame + k * frame_step``. ``preview``, the Curve a live preview drew, becomes the sketch's
    Curve (moved to the document's points and renamed) or, when no Curve is asked for, is removed.
    With ``select`` the objects made are the selection and the first is active, as after any "Add".
    ``radius``: half the strokes' width in scene units, the Curve's bevel and the pencil's radius
    (callers pass ``core.config.stroke_radius(document.settings)``, the width the guidance saw);
    None keeps :func:`build_curve_object`'s and :func:`build_grease_pencil_object`'s own defaults.
    Returns the objects made, the Curve first.
    """
    widths = {} if radius is None else {"bevel_depth": radius}
    output = output.upper()
    if output not in OUTPUTS:
        raise ValueError(f"output must be one of {', '.join(OUTPUTS)}, not {output!r}")
    made = []
    if output in ("CURVE", "BOTH"):
        if preview is not None:
            set_curve_points(preview, control_points)
            if radius is not None:
                preview.data.bevel_depth = radius
            preview[DOCUMENT_PROPERTY] = document_json
            preview.name = name
            curve = preview
        else:
            curve = build_curve_object(name, control_points, document_json, **widths)
        if frames is not None:
            bake_curve_frames(curve, frames, start_frame=start_frame, frame_step=frame_step)
        made.append(curve)
    elif preview is not None:
        bpy.data.objects.remove(preview)
    if output in ("GPENCIL", "BOTH"):
        colours = "depth" if depth_colours else None
        pencil = build_grease_pencil_object(
            pencil_name or name,
            control_points,
            document_json,
            colours=colours,
            **({} if radius is None else {"radius": radius}),
        )
        if frames is not None:
            bake_grease_pencil_frames(pencil, frames, start_frame=start_frame, frame_step=frame_step)
        made.append(pencil)
    if select:
        view_layer = bpy.context.view_layer
        for obj in view_layer.objects:
            obj.select_set(False)
        for obj in made:
            obj.select_set(True)
        view_layer.objects.active = made[0]
    return made
