"""Sketch documents → Blender objects. bpy only, plain data in: no torch, no numpy, no ``core``
import, so this module works inside a stock Blender and from the headless batch entry alike.

Two kinds of object hold a sketch:

* a Curve object (one two-point Bézier spline per stroke), animated by keyframing its spline points
  through the curve data's slotted action (Blender 4.4+);
* a Grease Pencil v3 object (one layer, strokes sampled from the Béziers), animated as one drawing per
  frame, the way a 2D animator's pencil test works.

Both run on Blender 4.5 LTS and 5.0; where the two differ, the helpers below say so.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import bpy

DOCUMENT_PROPERTY = "doodle4d_sketch"
SKETCH_TYPES = ("CURVE", "GREASEPENCIL")  # the object types a sketch can be read from
GP_RADIUS_PROPERTY = "doodle4d_gp_radius"
GP_COLOURS_PROPERTY = "doodle4d_gp_colours"
GP_LAYER_NAME = "Strokes"

Vector3 = Sequence[float]
Stroke = Sequence[Vector3]  # (4, 3): P0, P1, P2, P3
Strokes = Sequence[Stroke]  # (N, 4, 3)
Colours = Sequence[Sequence[float]]  # (N, 3) or (N, 4)

DEPTH_NEAR = (0.05, 0.1, 0.45)
DEPTH_FAR = (0.95, 0.55, 0.2)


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
        _set_surface_colour(material, _rgba(colour))
    return material


def _colour_material(colour: Sequence[float]) -> bpy.types.Material:
    """A Curve-stroke material of one colour, named by its hex code so equal colours share it."""
    r, g, b, _ = _rgba(colour)
    code = "".join(f"{round(max(0.0, min(1.0, c)) * 255):02x}" for c in (r, g, b))
    return ink_material(f"4-Doodle Ink #{code}", (r, g, b))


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


def _rgba(colour: Sequence[float]) -> tuple[float, float, float, float]:
    """An (r, g, b) or (r, g, b, a) colour as four floats, alpha 1 when not given."""
    values = [float(c) for c in colour]
    if len(values) == 3:
        values.append(1.0)
    if len(values) != 4:
        raise ValueError(f"a colour has 3 or 4 components, not {len(values)}")
    return values[0], values[1], values[2], values[3]


# --- depth cue ------------------------------------------------------------------------------------


def depth_cue_colours(
    control_points: Strokes,
    view_direction: Vector3 = (0.0, 1.0, 0.0),
    near: Sequence[float] = DEPTH_NEAR,
    far: Sequence[float] = DEPTH_FAR,
) -> list[tuple[float, float, float]]:
    """One (r, g, b) per stroke, ramping linearly from ``near`` to ``far`` with the stroke's depth.

    A 3D sketch seen from the front is flat: colouring each stroke by how far it lies along the view
    direction (the mean of its four control points; the front view looks along +Y) shows its depth.
    The ramp spans this sketch's own depth range, so the nearest stroke gets ``near`` and the farthest
    ``far``; a sketch with no depth extent is all ``near``.
    """
    length = sum(c * c for c in view_direction) ** 0.5
    if length == 0:
        raise ValueError("the view direction must not be zero")
    axis = [c / length for c in view_direction]
    depths = []
    for stroke in control_points:
        mean = [sum(float(p[a]) for p in stroke) / len(stroke) for a in range(3)]
        depths.append(sum(m * d for m, d in zip(mean, axis, strict=True)))
    if not depths:
        return []
    low, high = min(depths), max(depths)
    span = high - low
    colours = []
    for depth in depths:
        t = (depth - low) / span if span > 1e-12 else 0.0
        r, g, b = (float(n) + t * (float(f) - float(n)) for n, f in zip(near[:3], far[:3], strict=True))
        colours.append((r, g, b))
    return colours


def _resolve_colours(colours: Colours | str | None, control_points: Strokes) -> list[tuple] | None:
    """``None``, explicit per-stroke colours, or ``"depth"`` → per-stroke RGBA (or None)."""
    if colours is None:
        return None
    if isinstance(colours, str):
        if colours != "depth":
            raise ValueError(f'colours must be None, "depth" or one colour per stroke, not {colours!r}')
        colours = depth_cue_colours(control_points)
    if len(colours) != len(control_points):
        raise ValueError(f"{len(colours)} colours for {len(control_points)} strokes")
    return [_rgba(c) for c in colours]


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

    A cubic stroke (P0, P1, P2, P3) is a two-point Bézier spline: P0 and P3 are the points'
    ``co``, P1 is the first point's right handle and P2 the second's left handle, all FREE; the
    outer handles mirror the inner ones. The bevel makes the lines render; the document JSON is
    stored on the object so the sketch survives save and reload.

    ``colours`` (one (r, g, b[, a]) per stroke, or ``"depth"`` for :func:`depth_cue_colours`) gives
    each spline a material of its colour; materials are shared by colour, so re-building a sketch adds
    none. By default every stroke uses the one black ink.
    """
    per_stroke = _resolve_colours(colours, control_points)
    curve = bpy.data.curves.new(name, type="CURVE")
    curve.dimensions = "3D"
    curve.bevel_depth = bevel_depth
    curve.bevel_resolution = 2
    slots: dict[str, int] = {}
    if per_stroke is None:
        curve.materials.append(ink_material())
    for i, (p0, p1, p2, p3) in enumerate(control_points):
        spline = curve.splines.new("BEZIER")
        if per_stroke is not None:
            material = _colour_material(per_stroke[i])
            if material.name not in slots:
                slots[material.name] = len(curve.materials)
                curve.materials.append(material)
            spline.material_index = slots[material.name]
        spline.bezier_points.add(1)
        first, last = spline.bezier_points
        for point in (first, last):
            point.handle_left_type = "FREE"
            point.handle_right_type = "FREE"
        values = _point_values((p0, p1, p2, p3))
        for point, value in zip((first, last), values, strict=True):
            point.co = value["co"]
            point.handle_left, point.handle_right = value["handle_left"], value["handle_right"]
    obj = bpy.data.objects.new(name, curve)
    obj[DOCUMENT_PROPERTY] = document_json
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


def set_curve_points(obj: bpy.types.Object, control_points: Strokes) -> None:
    """Move a sketch Curve's spline points to new (N, 4, 3) control points (the live preview)."""
    for spline, stroke in zip(obj.data.splines, control_points, strict=True):
        for point, value in zip(spline.bezier_points, _point_values(stroke), strict=True):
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


def stored_document(obj: bpy.types.Object) -> dict | None:
    """The sketch document stored on an object, parsed, or None."""
    text = obj.get(DOCUMENT_PROPERTY)
    return json.loads(text) if text else None


def _point_values(stroke: Stroke) -> list[dict[str, list[float]]]:
    """co and handles of a stroke's two spline points: the one mapping both building and baking use."""
    p0, p1, p2, p3 = ([float(c) for c in p] for p in stroke)
    return [
        {"co": p0, "handle_left": [2 * a - b for a, b in zip(p0, p1, strict=True)], "handle_right": p1},
        {"co": p3, "handle_left": p2, "handle_right": [2 * a - b for a, b in zip(p3, p2, strict=True)]},
    ]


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
    if len(frames) == 0 or len(frames[0]) != len(curve.splines):
        raise ValueError("the frames must hold one stroke per spline of the curve")
    anim = curve.animation_data or curve.animation_data_create()
    if anim.action is None:
        anim.action = bpy.data.actions.new(f"{obj.name} Motion")
    action = anim.action
    if anim.action_slot is None:
        anim.action_slot = action.slots.new(id_type="CURVE", name=curve.name)
    channelbag = _ensure_channelbag(action, anim.action_slot)
    times = [float(start_frame + k * frame_step) for k in range(len(frames))]
    values = [[_point_values(stroke) for stroke in frame] for frame in frames]  # [K][N][2]{prop}
    for i in range(len(curve.splines)):
        for b in range(2):
            for prop in ("co", "handle_left", "handle_right"):
                path = f"splines[{i}].bezier_points[{b}].{prop}"
                for axis in range(3):
                    old = channelbag.fcurves.find(path, index=axis)
                    if old is not None:
                        channelbag.fcurves.remove(old)
                    fcurve = channelbag.fcurves.new(path, index=axis)
                    fcurve.keyframe_points.add(len(times))
                    co = []
                    for k, time in enumerate(times):
                        co += [time, values[k][i][b][prop][axis]]
                    fcurve.keyframe_points.foreach_set("co", co)
                    for key in fcurve.keyframe_points:
                        key.interpolation = interpolation
                    fcurve.update()
    scene = bpy.context.scene
    scene.frame_start = start_frame
    scene.frame_end = int(times[-1])
    return action


# --- Grease Pencil v3 objects ---------------------------------------------------------------------


def sample_bezier(stroke: Stroke, samples: int) -> list[tuple[float, float, float]]:
    """``samples`` points of the cubic Bézier (P0, P1, P2, P3) at uniform t in [0, 1].

    Grease Pencil strokes are polylines, so each Bézier stroke is flattened; uniform t keeps the ends
    exactly at P0 and P3, which is what matters for a line drawing (arc-length spacing would not change
    the look at the densities used).
    """
    if samples < 2:
        raise ValueError("a stroke needs at least 2 samples")
    p0, p1, p2, p3 = ([float(c) for c in p] for p in stroke)
    points = []
    for j in range(samples):
        t = j / (samples - 1)
        s = 1.0 - t
        w0, w1, w2, w3 = s * s * s, 3 * s * s * t, 3 * s * t * t, t * t * t
        coords = zip(p0, p1, p2, p3, strict=True)
        points.append(tuple(w0 * a + w1 * b + w2 * c + w3 * d for a, b, c, d in coords))
    return points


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
    colours: list[tuple] | None,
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
    positions = [c for stroke in control_points for point in sample_bezier(stroke, samples) for c in point]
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
    :func:`depth_cue_colours`) become the points' vertex colours over the black GP ink. The radius and
    the colours are stored on the object, so :func:`bake_grease_pencil_frames` draws every frame alike;
    the document JSON is stored as on the Curve object.
    """
    per_stroke = _resolve_colours(colours, control_points)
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


def _stored_gp_colours(obj: bpy.types.Object, strokes: int) -> list[tuple] | None:
    """The per-stroke RGBA colours :func:`build_grease_pencil_object` stored, when they fit ``strokes``."""
    flat = obj.get(GP_COLOURS_PROPERTY)
    if flat is None or len(flat) != 4 * strokes:
        return None
    flat = [float(c) for c in flat]
    return [tuple(flat[4 * i : 4 * i + 4]) for i in range(strokes)]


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
    numbers = [start_frame + k * frame_step for k in range(len(frames))]
    for number, strokes in zip(numbers, frames, strict=True):
        if colours is None:
            per_stroke = _stored_gp_colours(obj, len(strokes))
        else:
            per_stroke = _resolve_colours(colours, strokes)
        _fill_drawing(_replace_frame(layer, number).drawing, strokes, samples_per_stroke, radius, per_stroke)
    scene = bpy.context.scene
    scene.frame_start = start_frame
    scene.frame_end = numbers[-1]
    return numbers
