"""Objects ↔ sketch documents: read the strokes of any sketch object (generated, or drawn by an
artist as a Curve or Grease Pencil, whose polylines :func:`strokes.fit_cubic` turns into cubics),
bake a document's frames onto it, and read a baked Curve's motion back (whatever an animator did to
its keys) as the document's frames."""

from __future__ import annotations

import math

import bpy
import numpy as np

from ..bake import rig
from ..bake.strokes import fit_cubic
from ..core.document.sketch import SketchDocument
from ..core.errors import Doodle4DError
from . import objects


def is_stroke_curve(obj) -> bool:
    """Whether a Curve holds one two-point Bézier spline per stroke (what 4-Doodle makes)."""
    splines = obj.data.splines
    return len(splines) > 0 and all(s.type == "BEZIER" and len(s.bezier_points) == 2 for s in splines)


def curve_strokes(obj) -> list:
    """(N, 4, 3) strokes of any Curve: each Bézier segment as it is, other splines fitted."""
    strokes = objects.curve_control_points(obj)  # Bézier splines, segment by segment
    matrix = obj.matrix_world
    for spline in obj.data.splines:
        if spline.type != "BEZIER" and len(spline.points) >= 2:
            line = [list(matrix @ p.co.to_3d()) for p in spline.points]
            strokes.append(fit_cubic(line))
    return strokes


def stored_document(obj) -> SketchDocument | None:
    """The sketch document stored on an object, or None; a damaged one (edited by hand, cut short)
    is one sentence that names the object and says how to go on, never a traceback."""
    text = obj.get(objects.DOCUMENT_PROPERTY)
    if text is None:
        return None
    try:
        if not isinstance(text, str):
            raise Doodle4DError(f"its {objects.DOCUMENT_PROPERTY!r} property is not text")
        return SketchDocument.from_json(text)
    except Doodle4DError as exc:
        reason = str(exc).rstrip(".")
        raise Doodle4DError(
            f"The sketch stored on {obj.name!r} is damaged ({reason[0].lower()}{reason[1:]}); delete its "
            f"{objects.DOCUMENT_PROPERTY!r} custom property to use the strokes as drawn, or regenerate it."
        ) from exc


def read_frames(obj, count: int, start_frame: int, frame_step: int) -> np.ndarray:
    """(K, N, 4, 3): the Curve's world-space control points as the scene shows them at each of the
    ``count`` frames ``start_frame + k * frame_step``: the object's transform and its spline points
    evaluated by Blender (``scene.frame_set``), so whatever drives them (keys an animator edited,
    F-curve modifiers, drivers, constraints) is in them. The scene's frame is put back after."""
    scene = bpy.context.scene
    now, subframe = scene.frame_current, scene.frame_subframe
    frames = []
    try:
        for number in rig.sample_times(count, start_frame, frame_step, loop=False):
            scene.frame_set(int(number))
            frames.append(objects.curve_control_points(obj))
    finally:
        scene.frame_set(now, subframe=subframe)
    return np.asarray(frames, dtype=np.float64)


def baked_from(obj, document: SketchDocument) -> dict | None:
    """What the last bake recorded on a Curve (:func:`objects.bake_info`) when its keys were baked
    from this document's motion (as many frames and strokes), else None."""
    info = objects.bake_info(obj) if obj.type == "CURVE" else None
    if (
        info is None
        or document.frames is None
        or info["frame_count"] != document.num_frames
        or not is_stroke_curve(obj)
        or len(obj.data.splines) != document.num_strokes
    ):
        return None
    return info


def with_baked_motion(obj, document: SketchDocument) -> SketchDocument:
    """The document with the motion a Curve's keys show as its frames, read at the frames the last
    bake keyed, when the object was baked from it (:func:`baked_from`): where the keys show the
    document's own frames (within the bake's tolerance) those are kept as they are, so re-baking an
    unedited motion is exact; otherwise (an animator retimed, damped or exaggerated it) the frames
    become what the keys show, and the frames that changed are ``pinned`` (Animate with Keep My
    Keys optimises the motion around them). The static strokes stay the document's."""
    info = baked_from(obj, document)
    if info is None:
        return document
    shown = read_frames(obj, info["frame_count"], info["start_frame"], info["frame_step"])
    # Blender keeps single-precision floats: its rounding, relative to the coordinates, is no edit.
    slack = 1e-6 * max(rig.sketch_size(document.control_points), float(np.abs(document.frames).max()), 1e-9)
    off = np.linalg.norm(shown - document.frames, axis=-1).reshape(len(shown), -1).max(axis=1)  # (K,)
    edited = [int(k) for k in np.flatnonzero(off > math.sqrt(3) * info["key_tolerance"] + slack)]
    if edited:  # the frames the animator changed are pinned: a re-animation keeps them as they are
        document.frames = shown
        document.pinned = sorted(set(document.pinned) | set(edited))
    return document


def document_of(obj) -> SketchDocument:
    """The sketch an object holds: its stored document (for a baked Curve with the motion its keys
    show now, :func:`with_baked_motion`; for any other Curve with the strokes as the object shows
    them now, which an artist may have edited), or one read from what was drawn by hand."""
    stored = stored_document(obj)
    if stored is not None and baked_from(obj, stored) is not None:
        return with_baked_motion(obj, stored)
    if obj.type == "CURVE":
        strokes = curve_strokes(obj)
    elif obj.type == "GREASEPENCIL":
        strokes = [fit_cubic(line) for line in objects.grease_pencil_polylines(obj) if line]
        if stored is not None:
            return stored
    else:
        raise Doodle4DError(f"{obj.name} is not a sketch: select a Curve or Grease Pencil object.")
    if not strokes:
        raise Doodle4DError(f"{obj.name} has no strokes to animate.")
    if stored is not None:
        if len(strokes) == stored.num_strokes:
            stored.control_points = np.asarray(strokes, dtype=np.float64)
        return stored
    return SketchDocument(control_points=np.asarray(strokes, dtype=np.float64), prompt=obj.name)


# Keying a Curve grows with the square of its strokes (Blender's fcurves.new looks through every
# F-curve of the action: bench/blender_import.py, 4000 strokes × 24 frames take 17 s), so above
# this a Curve's motion is not keyed in one go; a Grease Pencil bake is linear and has no bound.
MAX_CURVE_BAKE_STROKES = 4096


def too_many_to_key(kind: str, name: str, document: SketchDocument) -> str | None:
    """Why the document's motion is not keyed onto an object of type ``kind`` named ``name`` (a
    Curve of too many strokes), or None."""
    if kind == "CURVE" and document.num_strokes > MAX_CURVE_BAKE_STROKES:
        return (
            f"{name} has {document.num_strokes:,} strokes; a Curve's motion is keyed for at most "
            f"{MAX_CURVE_BAKE_STROKES:,} (it would freeze Blender for minutes): bake it onto a Grease "
            "Pencil object instead."
        )
    return None


MAX_KEY_TOLERANCE = 0.1  # a tenth of the sketch's size: past it the keys no longer follow the motion


def check_bake(frame_step: int, key_tolerance: float) -> None:
    """The Frame Step and Key Tolerance a bake uses, refused in one sentence when out of bounds
    (their properties have soft bounds only, so Blender does not clamp them silently)."""
    if frame_step < 1:
        raise Doodle4DError(f"Frame Step must be at least 1, not {frame_step}.")
    if not 0.0 <= key_tolerance <= MAX_KEY_TOLERANCE:
        raise Doodle4DError(f"Key Tolerance must be from 0 to {MAX_KEY_TOLERANCE}, not {key_tolerance:g}.")


def bake_document(
    obj,
    document: SketchDocument,
    start_frame: int,
    frame_step: int,
    mode: str = "RIG",
    key_tolerance: float = objects.DEFAULT_KEY_TOLERANCE,
) -> None:
    """Keyframes (Curve: in ``mode``, RIG or POINTS, within ``key_tolerance``, the document's control
    points the rest, cycling when its motion loops) or one drawing per frame (Grease Pencil) from
    the document's frames."""
    if document.frames is None:
        raise Doodle4DError("This sketch has no motion yet: press Animate first.")
    refusal = too_many_to_key(obj.type, obj.name, document)
    if refusal:
        raise Doodle4DError(refusal)
    if obj.type == "CURVE":
        objects.bake_curve_frames(
            obj,
            document.frames,
            start_frame=start_frame,
            frame_step=frame_step,
            mode=mode,
            rest=document.control_points,
            key_tolerance=key_tolerance,
            loop=rig.motion_loops(document.settings),
        )
    elif obj.type == "GREASEPENCIL":
        frames = document.frames.tolist()
        objects.bake_grease_pencil_frames(obj, frames, start_frame=start_frame, frame_step=frame_step)
