"""What the Curve and the Grease Pencil builders share: the property that holds a sketch's document on
its object, the ink materials, and the point arrays written with ``foreach_set``."""

from __future__ import annotations

from collections.abc import Sequence

import bpy

from ..bake.strokes import colour_hex, rgba, spline_point_values

DOCUMENT_PROPERTY = "doodle4d_sketch"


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


def colour_material(colour: Sequence[float]) -> bpy.types.Material:
    """A Curve-stroke material of one colour, named by its hex code so equal colours share it."""
    return ink_material(f"4-Doodle Ink #{colour_hex(colour)}", rgba(colour)[:3])


def enum_value(struct: type[bpy.types.bpy_struct], prop: str, identifier: str) -> int:
    """The integer behind an enum item: what ``foreach_set`` writes for an enum property (as
    ``bpy_extras.anim_utils`` does for keyframe interpolation, on 4.5 and 5.0 alike)."""
    items = struct.bl_rna.properties[prop].enum_items
    if identifier not in items:
        raise ValueError(f"{prop} must be one of {', '.join(items.keys())}, not {identifier!r}")
    return items[identifier].value


def plain(values):
    """Nested lists from an array (a numpy array's ``tolist``, far faster than reading it element by
    element), anything else as it is; no numpy import, so this works in a stock Blender."""
    tolist = getattr(values, "tolist", None)
    return tolist() if callable(tolist) else values


def point_arrays(stroke: Sequence[Sequence[float]]) -> tuple[list[float], list[float], list[float]]:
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
