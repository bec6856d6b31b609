"""Sketch documents → Blender objects. bpy only, plain data in: no torch, no ``core`` import, so
this module works inside a stock Blender and from the headless batch entry alike."""

from __future__ import annotations

import json
from collections.abc import Sequence

import bpy

DOCUMENT_PROPERTY = "doodle4d_sketch"


def ink_material(name: str = "4-Doodle Ink") -> bpy.types.Material:
    """A black, unlit-looking material for strokes (shared by all sketches)."""
    material = bpy.data.materials.get(name)
    if material is None:
        material = bpy.data.materials.new(name)
        material.diffuse_color = (0.0, 0.0, 0.0, 1.0)
    return material


def build_curve_object(
    name: str,
    control_points: Sequence[Sequence[Sequence[float]]],
    document_json: str,
    collection: bpy.types.Collection | None = None,
    bevel_depth: float = 0.003,
) -> bpy.types.Object:
    """A Curve object with one Bézier spline per stroke.

    A cubic stroke (P0, P1, P2, P3) is a two-point Bézier spline: P0 and P3 are the points'
    ``co``, P1 is the first point's right handle and P2 the second's left handle, all FREE; the
    outer handles mirror the inner ones. The bevel makes the lines render; the document JSON is
    stored on the object so the sketch survives save and reload.
    """
    curve = bpy.data.curves.new(name, type="CURVE")
    curve.dimensions = "3D"
    curve.bevel_depth = bevel_depth
    curve.bevel_resolution = 2
    curve.materials.append(ink_material())
    for p0, p1, p2, p3 in control_points:
        spline = curve.splines.new("BEZIER")
        spline.bezier_points.add(1)
        first, last = spline.bezier_points
        for point in (first, last):
            point.handle_left_type = "FREE"
            point.handle_right_type = "FREE"
        first.co, first.handle_right = p0, p1
        first.handle_left = [2 * a - b for a, b in zip(p0, p1, strict=True)]
        last.co, last.handle_left = p3, p2
        last.handle_right = [2 * a - b for a, b in zip(p3, p2, strict=True)]
    obj = bpy.data.objects.new(name, curve)
    obj[DOCUMENT_PROPERTY] = document_json
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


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


def _point_values(stroke: Sequence[Sequence[float]]) -> list[dict[str, list[float]]]:
    """co and handles of a stroke's two spline points, as :func:`build_curve_object` sets them."""
    p0, p1, p2, p3 = ([float(c) for c in p] for p in stroke)
    return [
        {"co": p0, "handle_left": [2 * a - b for a, b in zip(p0, p1, strict=True)], "handle_right": p1},
        {"co": p3, "handle_left": p2, "handle_right": [2 * a - b for a, b in zip(p3, p2, strict=True)]},
    ]


def bake_curve_frames(
    obj: bpy.types.Object,
    frames: Sequence[Sequence[Sequence[Sequence[float]]]],
    start_frame: int = 1,
    frame_step: int = 1,
    interpolation: str = "BEZIER",
) -> bpy.types.Action:
    """Keyframe every spline point's co, handle_left and handle_right for each of the K frames
    (K, N, 4, 3), at ``start_frame + k * frame_step``.

    The F-curves live in the curve data's action, in the channelbag of its slot (Blender 4.4+
    slotted actions; ``action.fcurves`` is gone in 5.0). Re-baking replaces the F-curves it writes
    (never duplicates keys) and leaves any other F-curve of that action alone.
    """
    from bpy_extras import anim_utils

    curve = obj.data
    if len(frames) == 0 or len(frames[0]) != len(curve.splines):
        raise ValueError("the frames must hold one stroke per spline of the curve")
    anim = curve.animation_data or curve.animation_data_create()
    if anim.action is None:
        anim.action = bpy.data.actions.new(f"{obj.name} Motion")
    action = anim.action
    if anim.action_slot is None:
        anim.action_slot = action.slots.new(id_type="CURVE", name=curve.name)
    channelbag = anim_utils.action_ensure_channelbag_for_slot(action, anim.action_slot)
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
