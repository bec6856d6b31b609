"""A sketch as a Grease Pencil (v3) object: its drawing per frame, built and baked (``frames.new(n)
.drawing.add_strokes``); the Curve object is ``objects``."""

from __future__ import annotations

from collections.abc import Sequence

import bpy

from ..bake.strokes import (
    RGBA,
    Colours,
    Strokes,
    as_strokes,
    colours_from_flat,
    frame_numbers,
    sampled_positions,
    stroke_colours,
)
from .object_data import DOCUMENT_PROPERTY, gp_ink_material, plain

GP_RADIUS_PROPERTY = "doodle4d_gp_radius"
GP_COLOURS_PROPERTY = "doodle4d_gp_colours"
GP_LAYER_NAME = "Strokes"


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
    control_points = as_strokes(plain(control_points))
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
    frames = [as_strokes(plain(frame)) for frame in plain(frames)]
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
