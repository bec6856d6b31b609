"""Objects ↔ sketch documents: read the strokes of any sketch object (generated, or drawn by an
artist as a Curve or Grease Pencil, whose polylines :func:`strokes.fit_cubic` turns into cubics),
and bake a document's frames onto it."""

from __future__ import annotations

import numpy as np

from ..core.errors import Doodle4DError
from ..core.sketch import SketchDocument
from . import objects
from .strokes import fit_cubic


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


def document_of(obj) -> SketchDocument:
    """The sketch an object holds: its stored document (with the strokes as the object shows them
    now, for a Curve an artist may have edited), or one read from what was drawn by hand."""
    stored = stored_document(obj)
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


def bake_document(obj, document: SketchDocument, start_frame: int, frame_step: int) -> None:
    """Keyframes (Curve) or one drawing per frame (Grease Pencil) from the document's frames."""
    if document.frames is None:
        raise Doodle4DError("This sketch has no motion yet: press Animate first.")
    refusal = too_many_to_key(obj.type, obj.name, document)
    if refusal:
        raise Doodle4DError(refusal)
    frames = document.frames.tolist()
    if obj.type == "CURVE":
        objects.bake_curve_frames(obj, frames, start_frame=start_frame, frame_step=frame_step)
    elif obj.type == "GREASEPENCIL":
        objects.bake_grease_pencil_frames(obj, frames, start_frame=start_frame, frame_step=frame_step)
