"""Build, bake, save and reopen sketch objects with blender_data.objects, and check what the .blend holds.

Run as ``python objects_check.py OUT_DIR [VERSION_PREFIX]`` with a Python that has ``bpy`` (any
Blender version under test). The checks run *after* the saved file is reopened, so they are on saved
data, not on the session that wrote it; each asserts with a message, and the script ends by printing
``OK``. VERSION_PREFIX (e.g. ``4.5``), when given, must start ``bpy.app.version_string``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import bpy
import numpy as np
from bpy_extras import anim_utils

from doodle4d.bake import strokes  # the installed project (both venvs)
from doodle4d.blender_data import objects

N, K, START, STEP, SAMPLES = 5, 6, 1, 3, 16
GP_BUILD_FRAME = 50  # the animated Grease Pencil object is built here, outside the baked span
NEAR, FAR = np.array(strokes.DEPTH_NEAR), np.array(strokes.DEPTH_FAR)
BAKED = [START + k * STEP for k in range(K)]
DOCUMENT = {"prompt": "a cat", "strokes": N, "note": "üñíçødé survives"}
KEYED_CHANNELS = N * 2 * 3 * 3  # splines × 2 points × (co, 2 handles) × xyz


def make_sketch() -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 3) strokes at distinct depths (y) and K frames: the sketch turning about Z and rising."""
    rng = np.random.default_rng(7)
    control = rng.uniform(-0.3, 0.3, size=(N, 4, 3))
    control[:, :, 1] += np.array([0.4, -0.2, 0.8, 0.0, 0.2])[:, None]  # stroke depths, not sorted
    frames = []
    for k in range(K):
        angle = 0.15 * (k + 1)
        c, s = np.cos(angle), np.sin(angle)
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        frames.append(control @ rotation.T + np.array([0.0, 0.0, 0.02 * (k + 1)]))
    return control, np.stack(frames)


def depth_colours(control: np.ndarray) -> np.ndarray:
    """(N, 3): near → far by each stroke's mean depth (y: the front view looks along +Y)."""
    depth = control[:, :, 1].mean(axis=1)
    return NEAR + ((depth - depth.min()) / (depth.max() - depth.min()))[:, None] * (FAR - NEAR)


CONTROL, FRAMES = make_sketch()
DEPTH_COLOURS = depth_colours(CONTROL)
# A sketch of many strokes, built in bulk: a per-point RNA write would make this O(N²) (every point
# write walks the splines before it), so the bulk writes must hold the same data at this size too.
MANY = 3000
MANY_CONTROL = np.random.default_rng(11).uniform(-1.0, 1.0, size=(MANY, 4, 3))


def bezier(stroke: np.ndarray, samples: int) -> np.ndarray:
    """The cubic Bézier at uniform t, (samples, 3): what a sampled Grease Pencil stroke must hold."""
    t = np.linspace(0.0, 1.0, samples)[:, None]
    p0, p1, p2, p3 = stroke
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def point_values(stroke: np.ndarray) -> dict[str, np.ndarray]:
    """co / handle_left / handle_right of a stroke's two spline points, shape (2, 3) each."""
    p0, p1, p2, p3 = stroke
    return {
        "co": np.stack([p0, p3]),
        "handle_left": np.stack([2 * p0 - p1, p2]),
        "handle_right": np.stack([p1, 2 * p3 - p2]),
    }


def close(actual, expected, atol: float = 1e-5) -> bool:
    return np.allclose(np.asarray(actual, dtype=np.float64), expected, atol=atol, rtol=0.0)


# --- reading the saved objects --------------------------------------------------------------------


def channelbag(obj: bpy.types.Object):
    anim = obj.data.animation_data
    if anim is None or anim.action is None:
        return None
    return anim_utils.action_get_channelbag_for_slot(anim.action, anim.action_slot)


def channel_counts(obj: bpy.types.Object) -> tuple[int, int]:
    """(F-curves, keyframes) in the curve data's channelbag: what a re-bake must not grow."""
    bag = channelbag(obj)
    return len(bag.fcurves), sum(len(f.keyframe_points) for f in bag.fcurves)


def keys_of(obj: bpy.types.Object) -> dict[str, np.ndarray]:
    bag = channelbag(obj)
    if bag is None:
        return {}
    return {
        f"{f.data_path}[{f.array_index}]": np.array([list(k.co) for k in f.keyframe_points])
        for f in bag.fcurves
    }


def check_splines_show(obj: bpy.types.Object, control: np.ndarray, when: str) -> None:
    """Each spline's two points hold the stroke's co / handles (as the scene shows them now)."""
    assert len(obj.data.splines) == len(control), f"{obj.name}: {len(obj.data.splines)} splines {when}"
    for i, spline in enumerate(obj.data.splines):
        for prop, expected in point_values(control[i]).items():
            shown = [list(getattr(p, prop)) for p in spline.bezier_points]
            assert close(shown, expected), (
                f"{obj.name} spline {i} {prop} {when}: {shown} != {expected.tolist()}"
            )


def stroke_colours(obj: bpy.types.Object) -> np.ndarray:
    """Each spline's material colour, (N, 3)."""
    materials = [list(m.diffuse_color)[:3] for m in obj.data.materials]
    return np.array([materials[s.material_index] for s in obj.data.splines])


def drawings(obj: bpy.types.Object) -> dict[int, list[dict[str, np.ndarray | None]]]:
    """The "Strokes" layer (the only one) as {frame number: strokes}; each stroke's positions,
    radii and vertex colours (None when the drawing has none)."""
    layers = list(obj.data.layers)
    assert [layer.name for layer in layers] == ["Strokes"], f"{obj.name} layers: {[x.name for x in layers]}"
    out = {}
    for frame in layers[0].frames:
        attributes = frame.drawing.attributes
        count = len(attributes["position"].data)
        flat = [0.0] * (3 * count)
        attributes["position"].data.foreach_get("vector", flat)
        positions = np.array(flat).reshape(count, 3)
        colours = None
        if attributes.get("vertex_color") is not None:
            flat = [0.0] * (4 * count)
            attributes["vertex_color"].data.foreach_get("color", flat)
            colours = np.array(flat).reshape(count, 4)
        found, start = [], 0
        for stroke in frame.drawing.strokes:
            size = len(stroke.points)
            found.append(
                {
                    "positions": positions[start : start + size],
                    "radius": np.array([p.radius for p in stroke.points]),
                    "colours": None if colours is None else colours[start : start + size],
                }
            )
            start += size
        out[frame.frame_number] = found
    return out


def check_drawing(name: str, number: int, drawn: list, control: np.ndarray) -> None:
    """A drawing holds one SAMPLES-point stroke per Bézier, on the curve, ends at P0 and P3."""
    assert len(drawn) == len(control), f"{name} frame {number}: {len(drawn)} strokes, not {len(control)}"
    for i, (stroke, cubic) in enumerate(zip(drawn, control, strict=True)):
        where = f"{name} frame {number} stroke {i}"
        positions = stroke["positions"]
        assert positions.shape == (SAMPLES, 3), f"{where}: positions of shape {positions.shape}"
        assert close(positions[0], cubic[0]) and close(positions[-1], cubic[3]), f"{where}: ends off P0/P3"
        error = np.abs(positions - bezier(cubic, SAMPLES)).max()
        assert error < 1e-5, f"{where}: {error} off the Bézier"
        assert close(stroke["radius"], 0.005, atol=1e-7), f"{where}: radii {stroke['radius']}"


def check_depth_colours(name: str, drawn: list, colours: np.ndarray = DEPTH_COLOURS) -> None:
    for i, stroke in enumerate(drawn):
        expected = [[*colours[i], 1.0]] * SAMPLES
        assert stroke["colours"] is not None, f"{name} stroke {i} has no vertex colours"
        assert close(stroke["colours"], expected, atol=1e-6), f"{name} stroke {i}: {stroke['colours'][0]}"


def check_stored_document(obj: bpy.types.Object) -> None:
    stored = obj.get(objects.DOCUMENT_PROPERTY)
    assert stored is not None and json.loads(stored) == DOCUMENT, f"{obj.name} holds {stored!r}"


# --- the checks, on the reopened file -------------------------------------------------------------


def check_static_curve_holds_the_control_points(obj: bpy.types.Object) -> None:
    assert obj.type == "CURVE", f"Static Curve is a {obj.type}"
    handle_types = {p.handle_left_type for s in obj.data.splines for p in s.bezier_points}
    handle_types |= {p.handle_right_type for s in obj.data.splines for p in s.bezier_points}
    assert handle_types == {"FREE"}, f"handle types {handle_types}"
    assert channelbag(obj) is None, "a curve that was never baked has an action"
    bpy.context.scene.frame_set(BAKED[0])
    check_splines_show(obj, CONTROL, "unbaked")
    assert close(stroke_colours(obj), 0.0, atol=0.0), f"not black ink: {stroke_colours(obj).tolist()}"
    check_stored_document(obj)


def check_curve_keyframes_hold_the_frames(obj: bpy.types.Object) -> None:
    scene = bpy.context.scene
    assert [scene.frame_start, scene.frame_end] == [START, BAKED[-1]], (
        f"frame range {[scene.frame_start, scene.frame_end]}, not {[START, BAKED[-1]]}"
    )
    keys = keys_of(obj)
    assert len(keys) == KEYED_CHANNELS, f"{len(keys)} F-curves, not {KEYED_CHANNELS}"
    for i in range(N):
        expected = [point_values(FRAMES[k, i]) for k in range(K)]
        for b in range(2):
            for prop in ("co", "handle_left", "handle_right"):
                for axis in range(3):
                    path = f"splines[{i}].bezier_points[{b}].{prop}[{axis}]"
                    assert close(keys[path][:, 0], BAKED, atol=0.0), f"{path} keyed at {keys[path][:, 0]}"
                    values = [e[prop][b, axis] for e in expected]
                    assert close(keys[path][:, 1], values), f"{path}: {keys[path][:, 1]} != {values}"
    # Evaluated: at each keyed frame the scene shows that frame (frame 1 is the first frame).
    for k, number in enumerate(BAKED):
        scene.frame_set(number)
        check_splines_show(obj, FRAMES[k], f"at frame {number}")
    assert close(stroke_colours(obj), DEPTH_COLOURS, atol=1e-6), f"curve colours {stroke_colours(obj)}"
    check_stored_document(obj)


def check_curve_rebake_does_not_duplicate_keys(obj: bpy.types.Object, first_bake: tuple[int, int]) -> None:
    expected = (KEYED_CHANNELS, KEYED_CHANNELS * K)
    assert first_bake == expected, f"first bake made {first_bake} (F-curves, keys), not {expected}"
    assert channel_counts(obj) == expected, f"baked twice, saved, reopened: {channel_counts(obj)}"


def check_static_grease_pencil(obj: bpy.types.Object) -> None:
    assert obj.type == "GREASEPENCIL", f"Static Pencil is a {obj.type}"
    drawn = drawings(obj)
    assert list(drawn) == [1], f"frames {list(drawn)}, not [1]"
    check_drawing(obj.name, 1, drawn[1], CONTROL)
    assert all(s["colours"] is None for s in drawn[1]), "vertex colours on a plain build"
    materials = [m.grease_pencil is not None and list(m.grease_pencil.color) for m in obj.data.materials]
    assert materials == [[0.0, 0.0, 0.0, 1.0]], f"materials {materials}, not one black GP material"
    check_stored_document(obj)


def check_grease_pencil_frames(obj: bpy.types.Object, first_bake: list[int]) -> None:
    drawn = drawings(obj)
    # One drawing per baked frame; the build's own frame, outside the baked span, is kept.
    expected = sorted([*BAKED, GP_BUILD_FRAME])
    assert first_bake == expected, f"first bake left frames {first_bake}, not {expected}"
    assert sorted(drawn) == expected, f"re-baked, saved, reopened: frames {sorted(drawn)}"
    for k, number in enumerate(BAKED):
        check_drawing(obj.name, number, drawn[number], FRAMES[k])
    check_drawing(obj.name, GP_BUILD_FRAME, drawn[GP_BUILD_FRAME], CONTROL)
    # Vertex colours, alpha 1 = fully over the ink, on every frame (stored at build time).
    for number in expected:
        check_depth_colours(f"{obj.name} frame {number}", drawn[number])
    check_stored_document(obj)


def object_fcurves(obj: bpy.types.Object) -> set[tuple[str, int]]:
    anim = obj.animation_data
    if anim is None or anim.action is None:
        return set()
    bag = anim_utils.action_get_channelbag_for_slot(anim.action, anim.action_slot)
    return {(f.data_path, f.array_index) for f in bag.fcurves}


def check_sketch_objects(made: dict[str, bpy.types.Object]) -> None:
    """What build_sketch_objects made, reopened: a Curve and a Grease Pencil with the frames baked,
    the Curve's as a rig (its default): this motion turns and rises without changing shape, so the
    object's 9 transform channels carry it and its points need no keys; what the scene shows at
    every keyed frame (world space) is the frame, within the bake's tolerance."""
    curve, pencil = made["Both Sketch"], made["Both Sketch (pencil)"]
    assert (curve.type, pencil.type) == ("CURVE", "GREASEPENCIL"), f"{curve.type}, {pencil.type}"
    transforms = {(path, axis) for path in ("location", "rotation_euler", "scale") for axis in range(3)}
    assert object_fcurves(curve) == transforms, f"the rig's F-curves: {sorted(object_fcurves(curve))}"
    assert channel_counts(curve) == (0, 0), f"a rigid motion keyed the points: {channel_counts(curve)}"
    bound = 3**0.5 * curve["doodle4d_key_tolerance"] * 1.0001
    for k, number in enumerate(BAKED):
        bpy.context.scene.frame_set(number)
        error = np.linalg.norm(np.array(objects.curve_control_points(curve)) - FRAMES[k], axis=-1).max()
        assert error <= bound, f"{curve.name} at frame {number} is {error} off (bound {bound})"
    assert close(stroke_colours(curve), 0.0, atol=0.0), "depth colours are for the Grease Pencil only"
    drawn = drawings(pencil)
    assert sorted(drawn) == sorted([*BAKED, GP_BUILD_FRAME]), f"pencil frames {sorted(drawn)}"
    for k, number in enumerate(BAKED):
        check_drawing(pencil.name, number, drawn[number], FRAMES[k])
        check_depth_colours(f"{pencil.name} frame {number}", drawn[number])
    for obj in (curve, pencil):
        check_stored_document(obj)


def check_many_strokes(curve: bpy.types.Object, pencil: bpy.types.Object) -> None:
    """The bulk build of MANY strokes: one two-point FREE spline per stroke holding its control
    points, every one of them, in black ink; one sampled, depth-coloured pencil stroke per stroke."""
    splines = curve.data.splines
    assert len(splines) == MANY, f"{curve.name}: {len(splines)} splines, not {MANY}"
    shown = {prop: [] for prop in ("co", "handle_left", "handle_right")}
    types = set()
    for spline in splines:  # iterated, not indexed: indexing a spline list walks it
        points = spline.bezier_points
        assert len(points) == 2, f"{curve.name}: a spline of {len(points)} points"
        for prop, values in shown.items():
            flat = [0.0] * 6
            points.foreach_get(prop, flat)
            values.append(flat)
        types |= {p.handle_left_type for p in points} | {p.handle_right_type for p in points}
    assert types == {"FREE"}, f"{curve.name}: handle types {types}"
    for prop, values in shown.items():
        expected = np.stack([point_values(stroke)[prop] for stroke in MANY_CONTROL]).reshape(MANY, 6)
        error = np.abs(np.array(values) - expected).max()
        assert error < 1e-5, f"{curve.name} {prop}: {error} off the control points"
    last = splines[MANY - 1].bezier_points[1]  # one point read the plain way, by index
    assert close(list(last.co), MANY_CONTROL[-1, 3]), f"last point {list(last.co)}"
    assert close(list(last.handle_left), MANY_CONTROL[-1, 2]), f"last left handle {list(last.handle_left)}"
    assert close(stroke_colours(curve), 0.0, atol=0.0), "the Curve of a bulk build is not in black ink"
    drawn = drawings(pencil)
    assert list(drawn) == [1], f"{pencil.name} frames {list(drawn)}"
    check_drawing(pencil.name, 1, drawn[1], MANY_CONTROL)
    check_depth_colours(pencil.name, drawn[1], depth_colours(MANY_CONTROL))
    for obj in (curve, pencil):
        check_stored_document(obj)


# --- building ---------------------------------------------------------------------------------------


def selected() -> list[str]:
    return sorted(o.name for o in bpy.context.view_layer.objects if o.select_get())


def build_with_build_sketch_objects(document: str) -> None:
    """The one function Generate, Import and the batch make a sketch's objects with."""
    view_layer = bpy.context.view_layer
    made = objects.build_sketch_objects(
        "Both Sketch", CONTROL, document, output="both", frames=FRAMES, start_frame=START,
        frame_step=STEP, depth_colours=True, pencil_name="Both Sketch (pencil)",
    )  # fmt: skip
    names = [o.name for o in made]
    assert names == ["Both Sketch", "Both Sketch (pencil)"], f"made {names}"
    assert selected() == sorted(names), f"selected after building: {selected()}"
    assert view_layer.objects.active == made[0], f"active: {view_layer.objects.active}"

    # The live preview becomes the sketch's Curve: moved, renamed, holding the document.
    preview = objects.build_curve_object("4-Doodle Sketch", (CONTROL * 0.5).tolist(), "")
    (reused,) = objects.build_sketch_objects("Reused Sketch", CONTROL, document, preview=preview)
    assert reused == preview and reused.name == "Reused Sketch", f"reused {reused.name}"
    check_splines_show(reused, CONTROL, "after reusing the preview")
    check_stored_document(reused)
    assert selected() == ["Reused Sketch"] and view_layer.objects.active == reused, f"selected {selected()}"

    # No Curve asked for: the preview is removed; without ``select`` the selection stays.
    preview = objects.build_curve_object("4-Doodle Sketch", CONTROL, "")
    (pencil,) = objects.build_sketch_objects(
        "Pencil Only", CONTROL, document, output="GPENCIL", preview=preview, select=False
    )
    assert pencil.type == "GREASEPENCIL" and pencil.name == "Pencil Only", f"{pencil.type} {pencil.name}"
    assert "4-Doodle Sketch" not in bpy.data.objects, "the unused preview curve was kept"
    assert selected() == ["Reused Sketch"], f"select=False changed the selection: {selected()}"
    try:
        objects.build_sketch_objects("Nothing", CONTROL, document, output="mesh")
    except ValueError as exc:
        assert "CURVE, GPENCIL, BOTH" in str(exc), str(exc)
    else:
        raise AssertionError("output='mesh' was accepted")
    for name in ("Reused Sketch", "Pencil Only"):
        bpy.data.objects.remove(bpy.data.objects[name])


def main() -> None:
    out = Path(sys.argv[1])
    version = sys.argv[2] if len(sys.argv) > 2 else ""
    assert bpy.app.version_string.startswith(version), f"Blender {bpy.app.version_string}, not {version}"
    bpy.ops.wm.read_factory_settings(use_empty=True)
    control, frames = CONTROL.tolist(), FRAMES.tolist()
    document = json.dumps(DOCUMENT)

    # Never baked: the plain builds, black ink, the GP frame on frame 1 of the fresh scene.
    objects.build_curve_object("Static Curve", control, document)
    objects.build_grease_pencil_object("Static Pencil", control, document, samples_per_stroke=SAMPLES)

    # The per-point bake with a key on every frame (tolerance 0): every channel keyed at every frame.
    curve = objects.build_curve_object("Sketch Curve", control, document, colours="depth")
    exact = {"start_frame": START, "frame_step": STEP, "mode": "POINTS", "key_tolerance": 0.0}
    objects.bake_curve_frames(curve, frames, **exact)
    curve_first_bake = channel_counts(curve)
    objects.bake_curve_frames(curve, frames, **exact)

    bpy.context.scene.frame_set(GP_BUILD_FRAME)
    pencil = objects.build_grease_pencil_object(
        "Sketch Pencil", control, document, samples_per_stroke=SAMPLES, colours="depth"
    )
    timing = {"start_frame": START, "frame_step": STEP, "samples_per_stroke": SAMPLES}
    objects.bake_grease_pencil_frames(pencil, frames, **timing)
    pencil_first_bake = sorted(f.frame_number for f in pencil.data.layers[0].frames)
    objects.bake_grease_pencil_frames(pencil, frames, **timing)
    build_with_build_sketch_objects(document)
    bpy.context.scene.frame_set(1)
    objects.build_sketch_objects(  # numpy control points, as Import and the batch pass them
        "Many", MANY_CONTROL, document, output="both", depth_colours=True,
        pencil_name="Many (pencil)", select=False,
    )  # fmt: skip

    path = out / "objects.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_factory_settings(use_empty=True)  # nothing of the writing session survives
    bpy.ops.wm.open_mainfile(filepath=str(path))
    found = bpy.data.objects
    check_static_curve_holds_the_control_points(found["Static Curve"])
    check_curve_keyframes_hold_the_frames(found["Sketch Curve"])
    check_curve_rebake_does_not_duplicate_keys(found["Sketch Curve"], curve_first_bake)
    check_static_grease_pencil(found["Static Pencil"])
    check_grease_pencil_frames(found["Sketch Pencil"], pencil_first_bake)
    check_sketch_objects(found)
    check_many_strokes(found["Many"], found["Many (pencil)"])
    print("OK")


if __name__ == "__main__":
    main()
