"""Objects ↔ sketch documents: read the strokes of any sketch object (generated, or drawn by an
artist as a Curve or Grease Pencil), and bake a document's frames onto it."""

from __future__ import annotations

import numpy as np

from ..core.errors import Doodle4DError
from ..core.sketch import SketchDocument
from . import objects


def fit_cubic(points: np.ndarray) -> np.ndarray:
    """Least-squares cubic Bézier (4, 3) through a polyline (M, 3), ends fixed, with chord-length
    parameters; a stroke of fewer than 4 points becomes a straight cubic."""
    points = np.asarray(points, dtype=np.float64)
    p0, p3 = points[0], points[-1]
    chords = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if len(points) < 4 or chords.sum() <= 0:
        return np.stack([p0, p0 + (p3 - p0) / 3, p0 + 2 * (p3 - p0) / 3, p3])
    t = np.concatenate([[0.0], np.cumsum(chords)]) / chords.sum()
    b0, b1, b2, b3 = (1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t**2 * (1 - t), t**3
    rhs = points - np.outer(b0, p0) - np.outer(b3, p3)  # (M, 3)
    inner, *_ = np.linalg.lstsq(np.stack([b1, b2], axis=1), rhs, rcond=None)  # (2, 3)
    return np.stack([p0, inner[0], inner[1], p3])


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
            strokes.append(fit_cubic(line).tolist())
    return strokes


def document_of(obj) -> SketchDocument:
    """The sketch an object holds: its stored document (with the strokes as the object shows them
    now, for a Curve an artist may have edited), or one read from what was drawn by hand."""
    stored = objects.stored_document(obj)
    if obj.type == "CURVE":
        strokes = curve_strokes(obj)
    elif obj.type == "GREASEPENCIL":
        strokes = [fit_cubic(line).tolist() for line in objects.grease_pencil_polylines(obj) if line]
        if stored:
            return SketchDocument.from_dict(stored)
    else:
        raise Doodle4DError(f"{obj.name} is not a sketch: select a Curve or Grease Pencil object.")
    if not strokes:
        raise Doodle4DError(f"{obj.name} has no strokes to animate.")
    if stored:
        document = SketchDocument.from_dict(stored)
        if len(strokes) == document.num_strokes:
            document.control_points = np.asarray(strokes, dtype=np.float64)
        return document
    return SketchDocument(control_points=np.asarray(strokes, dtype=np.float64), prompt=obj.name)


def bake_document(obj, document: SketchDocument, start_frame: int, frame_step: int) -> None:
    """Keyframes (Curve) or one drawing per frame (Grease Pencil) from the document's frames."""
    if document.frames is None:
        raise Doodle4DError("This sketch has no motion yet: press Animate first.")
    frames = document.frames.tolist()
    if obj.type == "CURVE":
        objects.bake_curve_frames(obj, frames, start_frame=start_frame, frame_step=frame_step)
    elif obj.type == "GREASEPENCIL":
        objects.bake_grease_pencil_frames(obj, frames, start_frame=start_frame, frame_step=frame_step)
