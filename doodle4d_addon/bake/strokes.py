"""Stroke geometry and colour for the Blender side, without bpy: plain Python on nested lists.

What turns a sketch's cubic Bézier strokes into the numbers Blender objects hold (spline handles,
Grease Pencil polylines, per-stroke colours), and what turns strokes drawn by hand back into cubics.
It imports only the standard library, so it runs in a stock Blender, in the headless batch and in a
plain test alike; ``objects`` (bpy) and ``documents`` (bpy + the sketch document) build on it.

A stroke is the four control points (P0, P1, P2, P3) of the cubic
B(t) = (1 − t)³ P0 + 3(1 − t)² t P1 + 3(1 − t) t² P2 + t³ P3, t ∈ [0, 1].
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Vector3 = Sequence[float]
Stroke = Sequence[Vector3]  # (4, 3): P0, P1, P2, P3
Strokes = Sequence[Stroke]  # (N, 4, 3)
Colours = Sequence[Sequence[float]]  # (N, 3) or (N, 4)
RGBA = tuple[float, float, float, float]

DEPTH_NEAR = (0.05, 0.1, 0.45)
DEPTH_FAR = (0.95, 0.55, 0.2)
FRONT_VIEW_DIRECTION = (0.0, 1.0, 0.0)  # the front camera looks from −Y along +Y


# --- validation -----------------------------------------------------------------------------------


def as_polyline(points: Sequence[Vector3]) -> list[list[float]]:
    """(M, 3) points as float lists (from lists, tuples, numpy arrays or mathutils vectors)."""
    line = [[float(c) for c in point] for point in points]
    for j, point in enumerate(line):
        if len(point) != 3:
            raise ValueError(f"point {j} has {len(point)} coordinates, not 3")
    return line


def as_strokes(control_points: Strokes) -> list[list[list[float]]]:
    """(N, 4, 3) control points as nested float lists; a ValueError names the first bad stroke."""
    strokes = []
    for i, stroke in enumerate(control_points):
        points = as_polyline(stroke)
        if len(points) != 4:
            raise ValueError(f"stroke {i} has {len(points)} control points, not 4")
        strokes.append(points)
    return strokes


def frame_numbers(count: int, start_frame: int = 1, frame_step: int = 1) -> list[int]:
    """The scene frames the K frames of a motion land on: ``start_frame + k * frame_step``."""
    if frame_step < 1:
        raise ValueError(f"the frame step must be at least 1, not {frame_step}")
    return [start_frame + k * frame_step for k in range(count)]


# --- Béziers --------------------------------------------------------------------------------------


def spline_point_values(stroke: Stroke) -> list[dict[str, list[float]]]:
    """``co`` and handles of the two Blender spline points that draw one cubic stroke.

    P0 and P3 are the points' ``co``, P1 the first point's right handle and P2 the second's left
    handle; the outer handles mirror the inner ones (2 P0 − P1 and 2 P3 − P2), so an artist who
    extends the spline gets a smooth join. Building and baking both use this one mapping.
    """
    p0, p1, p2, p3 = as_strokes([stroke])[0]
    return [
        {"co": p0, "handle_left": [2 * a - b for a, b in zip(p0, p1, strict=True)], "handle_right": p1},
        {"co": p3, "handle_left": p2, "handle_right": [2 * a - b for a, b in zip(p3, p2, strict=True)]},
    ]


def _bernstein(t: float) -> tuple[float, float, float, float]:
    s = 1.0 - t
    return s * s * s, 3 * s * s * t, 3 * s * t * t, t * t * t


def sample_bezier(stroke: Stroke, samples: int) -> list[tuple[float, float, float]]:
    """``samples`` points of the cubic Bézier (P0, P1, P2, P3) at uniform t in [0, 1].

    Grease Pencil strokes are polylines, so each Bézier stroke is flattened; uniform t keeps the ends
    exactly at P0 and P3, which is what matters for a line drawing (arc-length spacing would not change
    the look at the densities used).
    """
    if samples < 2:
        raise ValueError("a stroke needs at least 2 samples")
    p0, p1, p2, p3 = as_strokes([stroke])[0]
    points = []
    for j in range(samples):
        w0, w1, w2, w3 = _bernstein(j / (samples - 1))
        coords = zip(p0, p1, p2, p3, strict=True)
        x, y, z = (w0 * a + w1 * b + w2 * c + w3 * d for a, b, c, d in coords)  # as_strokes: 3 each
        points.append((x, y, z))
    return points


def sampled_positions(control_points: Strokes, samples: int) -> list[float]:
    """Every stroke sampled as :func:`sample_bezier` samples it (the same floats), flattened to
    (N · samples · 3) floats: the layout of a Grease Pencil drawing's ``position`` attribute for
    ``foreach_set``. The weights are computed once for all strokes: this is most of the time a
    Grease Pencil build takes (N strokes × samples points, per frame)."""
    if samples < 2:
        raise ValueError("a stroke needs at least 2 samples")
    weights = [_bernstein(j / (samples - 1)) for j in range(samples)]
    flat: list[float] = []
    for (ax, ay, az), (bx, by, bz), (cx, cy, cz), (dx, dy, dz) in control_points:
        for w0, w1, w2, w3 in weights:
            flat += (
                w0 * ax + w1 * bx + w2 * cx + w3 * dx,
                w0 * ay + w1 * by + w2 * cy + w3 * dy,
                w0 * az + w1 * bz + w2 * cz + w3 * dz,
            )
    return flat


def _straight_cubic(p0: list[float], p3: list[float]) -> list[list[float]]:
    """The cubic of the segment P0 → P3, inner points at its thirds."""
    return [
        p0,
        [a + (b - a) / 3 for a, b in zip(p0, p3, strict=True)],
        [a + 2 * (b - a) / 3 for a, b in zip(p0, p3, strict=True)],
        p3,
    ]


def fit_cubic(points: Sequence[Vector3]) -> list[list[float]]:
    """The least-squares cubic Bézier (4, 3) through a hand-drawn polyline (M, 3), ends fixed.

    A Grease Pencil stroke, or a poly / NURBS spline, becomes one stroke. With chord-length parameters
    t_j and the ends fixed at the first and last point, the inner control points minimise
    Σ_j ‖B(t_j) − q_j‖², a 2 × 2 linear system per axis (the normal equations of the Bernstein
    weights b1 = 3(1 − t)² t and b2 = 3(1 − t) t²). A line of fewer than 4 distinct points (a point
    repeated in a row counts once) leaves that system singular and becomes a straight cubic.
    """
    line = as_polyline(points)
    if not line:
        raise ValueError("a stroke to fit needs at least one point")
    chords = [math.dist(q, r) for q, r in zip(line[1:], line[:-1], strict=True)]  # (M − 1,)
    p0, p3 = line[0], line[-1]
    if sum(1 for chord in chords if chord > 0) < 3:
        return _straight_cubic(p0, p3)
    total, run, params = sum(chords), 0.0, [0.0]
    for chord in chords:
        run += chord
        params.append(run / total)
    a11 = a12 = a22 = 0.0
    r1, r2 = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    for t, q in zip(params, line, strict=True):
        b0, b1, b2, b3 = _bernstein(t)
        a11, a12, a22 = a11 + b1 * b1, a12 + b1 * b2, a22 + b2 * b2
        for axis in range(3):
            rest = q[axis] - b0 * p0[axis] - b3 * p3[axis]
            r1[axis] += b1 * rest
            r2[axis] += b2 * rest
    det = a11 * a22 - a12 * a12  # > 0: at least two distinct t in (0, 1)
    p1 = [(a22 * u - a12 * v) / det for u, v in zip(r1, r2, strict=True)]
    p2 = [(a11 * v - a12 * u) / det for u, v in zip(r1, r2, strict=True)]
    return [p0, p1, p2, p3]


# --- colours --------------------------------------------------------------------------------------


def rgba(colour: Sequence[float]) -> RGBA:
    """An (r, g, b) or (r, g, b, a) colour as four floats, alpha 1 when not given."""
    values = [float(c) for c in colour]
    if len(values) == 3:
        values.append(1.0)
    if len(values) != 4:
        raise ValueError(f"a colour has 3 or 4 components, not {len(values)}")
    return values[0], values[1], values[2], values[3]


def colour_hex(colour: Sequence[float]) -> str:
    """The hex code ``rrggbb`` of a colour's first three components, each clamped to [0, 1]."""
    r, g, b, _ = rgba(colour)
    return "".join(f"{round(max(0.0, min(1.0, c)) * 255):02x}" for c in (r, g, b))


def depth_cue_colours(
    control_points: Strokes,
    view_direction: Vector3 = FRONT_VIEW_DIRECTION,
    near: Sequence[float] = DEPTH_NEAR,
    far: Sequence[float] = DEPTH_FAR,
) -> list[tuple[float, float, float]]:
    """One (r, g, b) per stroke, ramping linearly from ``near`` to ``far`` with the stroke's depth.

    A 3D sketch seen from the front is flat: colouring each stroke by how far it lies along the view
    direction (the mean of its four control points; the front view looks along +Y) shows its depth.
    The ramp spans this sketch's own depth range, so the nearest stroke gets ``near`` and the farthest
    ``far``; a sketch with no depth extent is all ``near``.
    """
    length = sum(float(c) ** 2 for c in view_direction) ** 0.5
    if length == 0:
        raise ValueError("the view direction must not be zero")
    axis = [float(c) / length for c in view_direction]
    depths = []
    for stroke in as_strokes(control_points):
        mean = [sum(p[a] for p in stroke) / len(stroke) for a in range(3)]
        depths.append(sum(m * d for m, d in zip(mean, axis, strict=True)))
    if not depths:
        return []
    low, high = min(depths), max(depths)
    span = high - low
    colours = []
    for depth in depths:
        t = (depth - low) / span if span > 1e-12 else 0.0
        r, g, b = (float(n) + t * (float(f) - float(n)) for n, f in zip(near[:3], far[:3], strict=True))
        colours.append((r, g, b))
    return colours


def stroke_colours(colours: Colours | str | None, control_points: Strokes) -> list[RGBA] | None:
    """``None``, explicit per-stroke colours, or ``"depth"`` (:func:`depth_cue_colours`) → one RGBA
    per stroke, or None (every stroke in the one ink)."""
    if colours is None:
        return None
    if isinstance(colours, str):
        if colours != "depth":
            raise ValueError(f'colours must be None, "depth" or one colour per stroke, not {colours!r}')
        colours = depth_cue_colours(control_points)
    if len(colours) != len(control_points):
        raise ValueError(f"{len(colours)} colours for {len(control_points)} strokes")
    return [rgba(c) for c in colours]


def colours_from_flat(flat: Sequence[float] | None, strokes: int) -> list[RGBA] | None:
    """Per-stroke RGBA from ``strokes`` × 4 floats in a row (how an object's custom property stores
    them), or None when there are none or they are for another number of strokes."""
    if flat is None or len(flat) != 4 * strokes:
        return None
    values = [float(c) for c in flat]
    return [rgba(values[4 * i : 4 * i + 4]) for i in range(strokes)]
