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
