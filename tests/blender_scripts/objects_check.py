"""Build, bake, save and reopen sketch objects with operators.objects; print what the .blend holds.

Run as ``python objects_check.py INPUT.json OUT_DIR`` with a Python that has ``bpy`` (any Blender
version under test). INPUT holds ``control_points`` (N, 4, 3), ``frames`` (K, N, 4, 3), ``start``,
``step``, ``samples``, ``gp_build_frame`` and ``document``. The script prints one ``RESULT {json}``
line with what it read back *after* reopening the saved file, so the test asserts on saved data, not
on the session that wrote it. It does no checking itself: the assertions live in tests/test_objects.py.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import bpy
from bpy_extras import anim_utils

ROOT = Path(__file__).resolve().parents[2]


def load_objects_module():
    """operators/objects.py by its path, on its own: it needs only bpy, and importing the ``operators``
    package would pull in the add-on's other modules (relative imports into ``core``, UI classes)."""
    spec = importlib.util.spec_from_file_location("doodle4d_objects", ROOT / "operators" / "objects.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


objects = load_objects_module()


def curve_channel_counts(obj: bpy.types.Object) -> tuple[int, int]:
    """(F-curves, keyframes) in the curve data's channelbag: what a re-bake must not grow."""
    anim = obj.data.animation_data
    channelbag = anim_utils.action_get_channelbag_for_slot(anim.action, anim.action_slot)
    return len(channelbag.fcurves), sum(len(f.keyframe_points) for f in channelbag.fcurves)


def spline_strokes(obj: bpy.types.Object) -> list[dict[str, list[list[float]]]]:
    """Each spline's two points as co / handle_left / handle_right, as the scene shows them now."""
    return [
        {
            "co": [list(p.co) for p in spline.bezier_points],
            "handle_left": [list(p.handle_left) for p in spline.bezier_points],
            "handle_right": [list(p.handle_right) for p in spline.bezier_points],
        }
        for spline in obj.data.splines
    ]


def read_curve(obj: bpy.types.Object, frames: list[int]) -> dict:
    """Spline points at each baked frame (through frame_set), the keyframes and the materials."""
    scene = bpy.context.scene
    at_frames = {}
    for number in frames:
        scene.frame_set(number)
        at_frames[str(number)] = spline_strokes(obj)
    keys, counts = {}, None
    anim = obj.data.animation_data
    if anim is not None and anim.action is not None:
        channelbag = anim_utils.action_get_channelbag_for_slot(anim.action, anim.action_slot)
        keys = {
            f"{fcurve.data_path}[{fcurve.array_index}]": [list(k.co) for k in fcurve.keyframe_points]
            for fcurve in channelbag.fcurves
        }
        counts = list(curve_channel_counts(obj))
    materials = [list(m.diffuse_color) for m in obj.data.materials]
    return {
        "type": obj.type,
        "at_frames": at_frames,
        "keys": keys,
        "counts": counts,
        "handle_types": sorted(
            {p.handle_left_type for s in obj.data.splines for p in s.bezier_points}
            | {p.handle_right_type for s in obj.data.splines for p in s.bezier_points}
        ),
        "stroke_colours": [materials[s.material_index][:3] for s in obj.data.splines],
        "document": obj.get(objects.DOCUMENT_PROPERTY),
    }


def read_grease_pencil(obj: bpy.types.Object) -> dict:
    """Layers, frame numbers, and each drawing's strokes (all point positions, radii, colours)."""
    layers = []
    for layer in obj.data.layers:
        frames = []
        for frame in sorted(layer.frames, key=lambda f: f.frame_number):
            drawing = frame.drawing
            attributes = drawing.attributes
            count = len(attributes["position"].data)
            flat = [0.0] * (3 * count)
            attributes["position"].data.foreach_get("vector", flat)
            positions = [flat[3 * i : 3 * i + 3] for i in range(count)]
            colours = None
            if attributes.get("vertex_color") is not None:
                flat = [0.0] * (4 * count)
                attributes["vertex_color"].data.foreach_get("color", flat)
                colours = [flat[4 * i : 4 * i + 4] for i in range(count)]
            strokes, start = [], 0
            for stroke in drawing.strokes:
                size = len(stroke.points)
                strokes.append(
                    {
                        "positions": positions[start : start + size],
                        "radius": [p.radius for p in stroke.points],
                        "colours": None if colours is None else colours[start : start + size],
                    }
                )
                start += size
            frames.append({"number": frame.frame_number, "strokes": strokes})
        layers.append({"name": layer.name, "frames": frames})
    materials = [m.grease_pencil is not None and list(m.grease_pencil.color) for m in obj.data.materials]
    return {
        "type": obj.type,
        "layers": layers,
        "materials": materials,
        "document": obj.get(objects.DOCUMENT_PROPERTY),
    }


def main() -> None:
    spec = json.loads(Path(sys.argv[1]).read_text())
    out = Path(sys.argv[2])
    bpy.ops.wm.read_factory_settings(use_empty=True)
    control_points, frames = spec["control_points"], spec["frames"]
    start, step, samples = spec["start"], spec["step"], spec["samples"]
    baked = [start + k * step for k in range(len(frames))]
    document = json.dumps(spec["document"])
    result: dict = {"version": bpy.app.version_string, "baked": baked}

    # Never baked: the plain builds, black ink, the GP frame on frame 1 of the fresh scene.
    objects.build_curve_object("Static Curve", control_points, document)
    objects.build_grease_pencil_object("Static Pencil", control_points, document, samples_per_stroke=samples)

    curve = objects.build_curve_object("Sketch Curve", control_points, document, colours="depth")
    objects.bake_curve_frames(curve, frames, start_frame=start, frame_step=step)
    first = curve_channel_counts(curve)
    objects.bake_curve_frames(curve, frames, start_frame=start, frame_step=step)
    result["curve_counts_first_bake"] = list(first)

    scene = bpy.context.scene
    scene.frame_set(spec["gp_build_frame"])
    pencil = objects.build_grease_pencil_object(
        "Sketch Pencil", control_points, document, samples_per_stroke=samples, colours="depth"
    )
    timing = {"start_frame": start, "frame_step": step, "samples_per_stroke": samples}
    objects.bake_grease_pencil_frames(pencil, frames, **timing)
    result["gp_frames_first_bake"] = sorted(f.frame_number for f in pencil.data.layers[0].frames)
    objects.bake_grease_pencil_frames(pencil, frames, **timing)
    result["depth_colours"] = objects.depth_cue_colours(control_points)
    result["samples"] = [list(p) for p in objects.sample_bezier(control_points[0], samples)]

    path = out / "objects.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_factory_settings(use_empty=True)  # nothing of the writing session survives
    bpy.ops.wm.open_mainfile(filepath=str(path))
    scene = bpy.context.scene
    result["frame_range"] = [scene.frame_start, scene.frame_end]
    result["curve"] = read_curve(bpy.data.objects["Sketch Curve"], baked)
    result["static_curve"] = read_curve(bpy.data.objects["Static Curve"], [baked[0]])
    result["grease_pencil"] = read_grease_pencil(bpy.data.objects["Sketch Pencil"])
    result["static_grease_pencil"] = read_grease_pencil(bpy.data.objects["Static Pencil"])
    print("RESULT " + json.dumps(result))


if __name__ == "__main__":
    main()
