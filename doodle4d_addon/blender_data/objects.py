"""Sketch documents → Blender objects. bpy and numpy (which every Blender ships), plain data in: no
torch and no ``core`` import, so this module works inside a stock Blender and from the headless
batch entry alike. The geometry and colour it writes come from ``strokes`` (no bpy), the numbers of
a bake from ``rig`` (numpy, no bpy): both are tested without Blender.

Two kinds of object hold a sketch:

* a Curve object (one two-point Bézier spline per stroke), animated by keyframes: by default
  (``RIG``) the object's own location, rotation and scale carry the sketch's global motion and its
  spline points the local deformation, each through a slotted action (Blender 4.4+); or (``POINTS``)
  the spline points alone carry the whole motion;
* a Grease Pencil v3 object (one layer, strokes sampled from the Béziers), animated as one drawing per
  frame, the way a 2D animator's pencil test works.

Both run on Blender 4.5 LTS and 5.0; where the two differ, the helpers below say so.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import bpy
import numpy as np

from ..bake import rig
from ..bake.strokes import Colours, Strokes, as_strokes, colour_hex, spline_point_values, stroke_colours
from .object_data import DOCUMENT_PROPERTY, colour_material, enum_value, ink_material, plain, point_arrays
from .pencil import GP_LAYER_NAME, bake_grease_pencil_frames, build_grease_pencil_object

SKETCH_TYPES = ("CURVE", "GREASEPENCIL")  # the object types a sketch can be read from
OUTPUTS = ("CURVE", "GPENCIL", "BOTH")  # which objects a sketch is made as

# Speed: a sketch may hold tens of thousands of strokes, so everything below writes Blender data in
# bulk (``foreach_set`` on a spline's points, a drawing's attributes, an F-curve's keys) and never
# through one RNA property per point. Setting ``point.co`` (or a handle, or a handle type) runs the
# curve's update, which looks the point's spline up by walking every spline from the first: one such
# write per point made importing N strokes O(N²) (20k strokes took 20 s, 200k did not finish).
# ``foreach_set`` skips that update; with FREE handles it has nothing to recompute anyway.


# --- materials ------------------------------------------------------------------------------------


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
    control_points = as_strokes(plain(control_points))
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
                material = colour_material(colour)
                if material.name not in slots:
                    slots[material.name] = len(curve.materials)
                    curve.materials.append(material)
                by_hex[key] = slots[material.name]
            indices.append(by_hex[key])
    free = [enum_value(bpy.types.BezierSplinePoint, "handle_left_type", "FREE")] * 2
    splines = curve.splines
    for stroke in control_points:  # a handful of bulk writes per stroke, none per point
        points = splines.new("BEZIER").bezier_points
        points.add(1)
        points.foreach_set("handle_left_type", free)
        points.foreach_set("handle_right_type", free)
        co, handle_left, handle_right = point_arrays(stroke)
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


def _world_to_local(obj: bpy.types.Object, strokes: list) -> list:
    """World-space strokes in the object's own space (as they are when the object is at the origin,
    unturned and unscaled; a rig-baked sketch's object is not)."""
    matrix = obj.matrix_world
    if matrix == matrix.Identity(4):
        return strokes
    inverse = [list(row) for row in matrix.inverted_safe()]
    return rig.apply_matrix(inverse, strokes).tolist()


def set_curve_points(obj: bpy.types.Object, control_points: Strokes) -> None:
    """Move a sketch Curve's spline points to new (N, 4, 3) world-space control points (the live
    preview), through the object's transform as it is now.

    A two-point spline with FREE handles (what :func:`build_curve_object` makes) is written in bulk;
    any other spline point by point, through the RNA update that recomputes its non-free handles.
    """
    free = enum_value(bpy.types.BezierSplinePoint, "handle_left_type", "FREE")
    strokes = _world_to_local(obj, as_strokes(plain(control_points)))
    for spline, stroke in zip(obj.data.splines, strokes, strict=True):
        points = spline.bezier_points
        if len(points) == 2:
            left, right = [-1, -1], [-1, -1]
            points.foreach_get("handle_left_type", left)
            points.foreach_get("handle_right_type", right)
            if left == right == [free] * 2:
                co, handle_left, handle_right = point_arrays(stroke)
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


# --- baking a Curve's motion ----------------------------------------------------------------------

# What a bake records on the object, so that the motion can be read back at the frames it was
# keyed at (``documents.read_frames``) and a re-bake knows what it wrote.
BAKE_MODE_PROPERTY = "doodle4d_bake_mode"
START_FRAME_PROPERTY = "doodle4d_start_frame"
FRAME_STEP_PROPERTY = "doodle4d_frame_step"
FRAME_COUNT_PROPERTY = "doodle4d_frame_count"
KEY_TOLERANCE_PROPERTY = "doodle4d_key_tolerance"  # scene units: how far a key may stray
BAKE_PROPERTIES = (
    BAKE_MODE_PROPERTY,
    START_FRAME_PROPERTY,
    FRAME_STEP_PROPERTY,
    FRAME_COUNT_PROPERTY,
    KEY_TOLERANCE_PROPERTY,
)
BAKE_MODES = rig.MODES
DEFAULT_KEY_TOLERANCE = rig.DEFAULT_KEY_TOLERANCE
TRANSFORM_CHANNELS = [(path, axis) for path in rig.TRANSFORM_PATHS for axis in range(3)]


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


def _channelbag(owner: bpy.types.ID, id_type: str, action_name: str) -> bpy.types.ActionChannelbag:
    """The channelbag of ``owner``'s action slot, the animation data, action and slot made when
    missing (an action the owner already has is kept: an animator's channels in it stay)."""
    anim = owner.animation_data or owner.animation_data_create()
    if anim.action is None:
        anim.action = bpy.data.actions.new(action_name)
    if anim.action_slot is None:
        anim.action_slot = anim.action.slots.new(id_type=id_type, name=owner.name)
    return _ensure_channelbag(anim.action, anim.action_slot)


def _existing_channelbag(owner: bpy.types.ID) -> bpy.types.ActionChannelbag | None:
    anim = owner.animation_data
    if anim is None or anim.action is None or anim.action_slot is None:
        return None
    from bpy_extras import anim_utils

    return anim_utils.action_get_channelbag_for_slot(anim.action, anim.action_slot)


def _remove_fcurves(channelbag: bpy.types.ActionChannelbag | None, channels) -> None:
    """Remove the F-curves of ``channels`` ((data path, index) pairs) from a channelbag, one pass over
    its F-curves; any other F-curve stays."""
    if channelbag is None:
        return
    wanted = set(channels)
    for fcurve in [f for f in channelbag.fcurves if (f.data_path, f.array_index) in wanted]:
        channelbag.fcurves.remove(fcurve)


def _add_keys(fcurve: bpy.types.FCurve, times, values, cyclic: bool, interpolation: int) -> None:
    """Bézier keys with auto-clamped handles at (times, values), the handles made by Blender with the
    F-curve's auto smoothing None (the rule ``rig`` replicates); a Cycles modifier first when the
    motion loops (so the handles are continuous across the wrap)."""
    count = len(times)
    fcurve.auto_smoothing = "NONE"
    keys = fcurve.keyframe_points
    keys.add(count)
    keys.foreach_set("co", [float(c) for key in zip(times, values, strict=True) for c in key])
    keys.foreach_set("interpolation", [interpolation] * count)
    auto = enum_value(bpy.types.Keyframe, "handle_left_type", "AUTO_CLAMPED")
    keys.foreach_set("handle_left_type", [auto] * count)
    keys.foreach_set("handle_right_type", [auto] * count)
    if cyclic and count > 1 and not len(fcurve.modifiers):
        fcurve.modifiers.new("CYCLES")
    fcurve.update()


def _settle(fcurve: bpy.types.FCurve, times, targets, keyed, tolerance: float) -> int:
    """Check the F-curve as Blender evaluates it at every sample frame between its keys (``keyed``
    marks the samples that are keys) and, where it strays from its target by more than
    ``tolerance``, key the worst sample, until none does (the replica in ``rig`` and Blender agree to
    about 1e-6 of the values, so this seldom adds a key). Returns the keys added."""
    added = 0
    between = [j for j, key in enumerate(keyed) if not key]
    while between:
        errors = [abs(fcurve.evaluate(float(times[j])) - targets[j]) for j in between]
        worst = max(range(len(errors)), key=errors.__getitem__)
        if errors[worst] <= tolerance:
            break
        j = between.pop(worst)
        key = fcurve.keyframe_points.insert(float(times[j]), float(targets[j]), options={"FAST"})
        key.interpolation = "BEZIER"
        key.handle_left_type = key.handle_right_type = "AUTO_CLAMPED"
        fcurve.update()
        added += 1
    return added


def _write_channels(
    channelbag: bpy.types.ActionChannelbag,
    channels,
    plan: rig.KeyPlan,
    tolerances,
    interpolation: int,
    keep_constant: bool = False,
) -> tuple[list[bpy.types.FCurve | None], int]:
    """One F-curve per channel of ``plan`` that has keys (``keep_constant``: a constant channel gets
    one key holding its value instead of none), each settled against Blender's evaluation. Returns
    the F-curves (None for a channel left without) and the keys :func:`_settle` added."""
    fcurves = channelbag.fcurves
    keep = [c for c in range(len(channels)) if keep_constant or not plan.constant[c]]
    # Every F-curve is made before any key: ``fcurves.new`` scans the F-curves already there (Blender
    # checks that the path is free, and has no bulk "new" in Python), and making them together keeps
    # them close in memory, which speeds those scans up.
    made: list[bpy.types.FCurve | None] = [None] * len(channels)
    for c in keep:
        path, axis = channels[c]
        made[c] = fcurves.new(path, index=axis)
    added = 0
    settle = interpolation == enum_value(bpy.types.Keyframe, "interpolation", "BEZIER")
    for c in keep:
        if plan.constant[c]:
            times, values = plan.times[:1], plan.constant_value[c : c + 1]
        else:
            times, values = plan.keys(c)
        _add_keys(made[c], times, values, plan.cyclic and not plan.constant[c], interpolation)
        if settle and not plan.constant[c] and not plan.mask[c].all():
            added += _settle(made[c], plan.times, plan.values[c], plan.mask[c], float(tolerances[c]))
    return made, added


def _write_spline_values(curve: bpy.types.Curve, values) -> None:
    """Every spline point's co and handles from per-stroke channel values (N, 18), handles FREE (so
    what is keyed on them is what shows), in bulk."""
    free = [enum_value(bpy.types.BezierSplinePoint, "handle_left_type", "FREE")] * 2
    for spline, stroke in zip(curve.splines, values, strict=True):
        points = spline.bezier_points
        points.foreach_set("handle_left_type", free)
        points.foreach_set("handle_right_type", free)
        for p, prop in enumerate(rig.SPLINE_PROPS):
            points.foreach_set(
                prop, [float(stroke[b * 9 + p * 3 + axis]) for b in range(2) for axis in range(3)]
            )
    curve.update_tag()


def bake_info(obj: bpy.types.Object) -> dict | None:
    """What the last bake of a Curve recorded on it: mode, start frame, frame step, frame count and
    key tolerance (scene units), or None when it was never baked (or its bake was forgotten)."""
    if any(name not in obj for name in BAKE_PROPERTIES):
        return None
    return {
        "mode": str(obj[BAKE_MODE_PROPERTY]),
        "start_frame": int(obj[START_FRAME_PROPERTY]),
        "frame_step": int(obj[FRAME_STEP_PROPERTY]),
        "frame_count": int(obj[FRAME_COUNT_PROPERTY]),
        "key_tolerance": float(obj[KEY_TOLERANCE_PROPERTY]),
    }


def forget_bake(obj: bpy.types.Object) -> None:
    """Drop what a bake recorded on the object (its keys stay): its document's frames are then the
    motion, not what the keys show."""
    for name in BAKE_PROPERTIES:
        if name in obj:
            del obj[name]


def _object_scale(obj: bpy.types.Object) -> float:
    """The largest scale factor of the object's matrix (how much a local error grows in the world)."""
    return max(max(abs(s) for s in obj.matrix_world.to_scale()), rig.MIN_SCALE)


def bake_curve_frames(
    obj: bpy.types.Object,
    frames: Sequence[Strokes],
    start_frame: int = 1,
    frame_step: int = 1,
    interpolation: str = "BEZIER",
    *,
    mode: str = "RIG",
    rest: Strokes | None = None,
    key_tolerance: float = DEFAULT_KEY_TOLERANCE,
    loop: bool = False,
) -> dict:
    """Key the K frames (K, N, 4, 3) of world-space control points at ``start_frame + k * frame_step``.

    ``mode`` ``"RIG"`` (the default): the object's origin goes to the centre of the static strokes
    ``rest`` (default: the first frame), its location, rotation_euler (XYZ) and scale get keys of
    each frame's least-squares similarity transform from ``rest`` (``rig.fit_rig``), and the spline
    points' co, handle_left and handle_right keys of what is left, relative to the object as its
    keys evaluate: the local deformation. ``"POINTS"``: the spline points alone carry the motion
    (a rig an earlier bake made is removed, the object back at the origin).

    ``key_tolerance`` (× the diagonal of ``rest``'s bounding box; 0: a key on every frame of every
    channel): each F-curve gets only the keys it needs to stay that close to its value at every
    frame (``rig.reduce_keys``, then checked against Blender's own evaluation); a spline point
    channel that stays that close to one value gets no F-curve, the value set on the point. So every
    point shows within √3 × the tolerance of the document's frames at every keyed frame. ``loop``:
    one more key at ``start_frame + K * frame_step`` (the first frame again) and a Cycles modifier on
    every keyed F-curve. ``interpolation`` other than ``"BEZIER"`` keys every frame.

    The F-curves live in slotted actions (the object's, the curve data's; ``action.fcurves`` is gone
    in 5.0). Re-baking replaces the F-curves a bake writes (every spline point channel, and in RIG
    mode the object's 9 transform channels) and leaves any other F-curve alone. The mode, start
    frame, step, frame count and tolerance are stored on the object (:func:`bake_info`). The
    scene's frame range is set to the baked span. Returns counts: ``keys`` and ``fcurves`` (points
    and object), ``object_keys``, ``point_keys``, ``settled`` (keys added by Blender's check).
    """
    mode = mode.upper()
    if mode not in BAKE_MODES:
        raise ValueError(f"mode must be one of {', '.join(BAKE_MODES)}, not {mode!r}")
    curve = obj.data
    frames = np.asarray(plain(frames), dtype=np.float64)
    count = len(curve.splines)
    if frames.ndim != 4 or len(frames) == 0 or frames.shape[1:] != (count, 4, 3):
        raise ValueError("the frames must hold one stroke per spline of the curve")
    rest = frames[0] if rest is None else np.asarray(plain(rest), dtype=np.float64)
    if rest.shape != (count, 4, 3):
        raise ValueError("the rest strokes must hold one stroke per spline of the curve")
    keyed = enum_value(bpy.types.Keyframe, "interpolation", interpolation)
    exact = interpolation != "BEZIER" or key_tolerance <= 0
    tolerance = 0.0 if exact else float(key_tolerance) * rig.sketch_size(rest)
    k = len(frames)
    times = rig.sample_times(k, start_frame, frame_step, loop)
    wrap = (lambda values: np.concatenate([values, values[:, :1]], axis=1)) if loop else (lambda v: v)
    scene = bpy.context.scene
    was_rig = obj.get(BAKE_MODE_PROPERTY) == "RIG"
    object_bag = _existing_channelbag(obj)
    _remove_fcurves(object_bag, TRANSFORM_CHANNELS if mode == "RIG" or was_rig else ())
    counts = {"object_keys": 0, "settled": 0}
    if mode == "RIG":
        fitted = rig.fit_rig(rest, frames)
        tolerances = rig.transform_tolerances(tolerance, rest)
        rest_channels = rig.Rig.rest_channels(fitted.centre)
        plan = rig.reduce_keys(times, wrap(fitted.channels()), tolerances, cyclic=loop, rest=rest_channels)
        obj.rotation_mode = "XYZ"
        obj.location, obj.rotation_euler, obj.scale = fitted.centre.tolist(), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
        object_bag = _channelbag(obj, "OBJECT", f"{obj.name} Rig")
        made, counts["settled"] = _write_channels(
            object_bag, TRANSFORM_CHANNELS, plan, tolerances, keyed, keep_constant=True
        )
        counts["object_keys"] = sum(len(f.keyframe_points) for f in made)
        # The points hold what the object's keys, as Blender evaluates them, leave over: so the
        # object's own tolerance never adds to the points'.
        evaluated = np.array([[f.evaluate(float(t)) for t in times[:k]] for f in made])  # (9, K)
        local = rig.local_points(frames, evaluated)
        rest_local = rest - fitted.centre
        point_tolerance = tolerance / max(float(np.abs(evaluated[6:9]).max()), rig.MIN_SCALE)
    elif was_rig:  # the object back at the origin, unturned, unscaled: local is world
        obj.location, obj.rotation_euler, obj.scale = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
        local, rest_local, point_tolerance = frames, rest, tolerance
    else:  # where the object is (never baked as a rig: at the origin, unless someone moved it)
        local = np.array(_world_to_local(obj, frames.tolist()))
        rest_local = np.array(_world_to_local(obj, rest.tolist()))
        point_tolerance = tolerance / _object_scale(obj)
    values = rig.spline_channels(local).reshape(k, -1).T  # (18 N, K)
    rest_values = rig.spline_channels(rest_local).reshape(-1)
    plan = rig.reduce_keys(times, wrap(values), point_tolerance, cyclic=loop, rest=rest_values)
    base = np.where(plan.constant, plan.constant_value, rest_values)
    _write_spline_values(curve, base.reshape(count, 18))
    data_bag = _channelbag(curve, "CURVE", f"{obj.name} Motion")
    paths = rig.spline_channel_paths(count)
    _remove_fcurves(data_bag, paths)
    tolerances = np.full(len(paths), point_tolerance)
    made, settled = _write_channels(data_bag, paths, plan, tolerances, keyed)
    counts["settled"] += settled
    counts["point_keys"] = sum(len(f.keyframe_points) for f in made if f is not None)
    counts["keys"] = counts["object_keys"] + counts["point_keys"]
    counts["fcurves"] = sum(f is not None for f in made) + (9 if mode == "RIG" else 0)
    obj[BAKE_MODE_PROPERTY] = mode
    obj[START_FRAME_PROPERTY] = int(start_frame)
    obj[FRAME_STEP_PROPERTY] = int(frame_step)
    obj[FRAME_COUNT_PROPERTY] = k
    obj[KEY_TOLERANCE_PROPERTY] = tolerance
    scene.frame_start = start_frame
    scene.frame_end = int(times[k - 1])
    return counts


# --- Grease Pencil v3 objects ---------------------------------------------------------------------


def document_loops(document_json: str) -> bool:
    """Whether the motion of a document (its JSON) loops; False for text that is not one."""
    try:
        document = json.loads(document_json) if document_json else None
    except ValueError:
        return False
    return isinstance(document, dict) and rig.motion_loops(document.get("settings"))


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
    bake_mode: str = "RIG",
    key_tolerance: float = DEFAULT_KEY_TOLERANCE,
    loop: bool | None = None,
) -> list[bpy.types.Object]:
    """The objects of one sketch document, as Generate, Import and the batch make them.

    ``output`` (one of :data:`OUTPUTS`, any case) asks for a Curve object named ``name``, a Grease
    Pencil object named ``pencil_name`` (default ``name``), or both; each holds the document JSON.
    ``depth_colours`` colours the Grease Pencil strokes by depth; the Curve keeps the black ink.
    ``frames`` (K, N, 4, 3), when given, are baked onto every object made, at
    ``start_frame + k * frame_step``: the Curve's with :func:`bake_curve_frames` in ``bake_mode``
    (``"RIG"`` by default, or ``"POINTS"``) within ``key_tolerance``, the control points its rest;
    ``loop`` (None: as the document's ``settings.motion.stage2.loop`` says) makes it cycle.
    ``preview``, the Curve a live preview drew, becomes the sketch's Curve (moved to the document's
    points and renamed) or, when no Curve is asked for, is removed.
    With ``select`` the objects made are the selection and the first is active, as after any "Add".
    ``radius``: half the strokes' width in scene units, the Curve's bevel and the pencil's radius
    (callers pass ``core.config.recorded.stroke_radius(document.settings)``, the width the guidance saw);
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
            bake_curve_frames(
                curve,
                frames,
                start_frame=start_frame,
                frame_step=frame_step,
                mode=bake_mode,
                rest=control_points,
                key_tolerance=key_tolerance,
                loop=document_loops(document_json) if loop is None else loop,
            )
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
