"""doodle4d_addon/bake/strokes.py without Blender: the geometry and colours the Blender objects are made of.

The module is loaded from its file, not through the ``operators`` package (whose ``__init__`` imports
bpy), with ``bpy`` made unimportable: it must run in a plain Python.
"""

from __future__ import annotations

import ast
import importlib.util
import sys
from types import ModuleType

import numpy as np
import pytest

from tests.helpers import ROOT

PATH = ROOT / "doodle4d_addon" / "bake" / "strokes.py"


def load_strokes() -> ModuleType:
    spec = importlib.util.spec_from_file_location("doodle4d_strokes", PATH)
    module = importlib.util.module_from_spec(spec)
    saved = sys.modules.get("bpy", ...)
    sys.modules["bpy"] = None  # an `import bpy` anywhere in the module raises ImportError
    try:
        spec.loader.exec_module(module)
    finally:
        if saved is ...:
            del sys.modules["bpy"]
        else:
            sys.modules["bpy"] = saved
    return module


strokes = load_strokes()


def bezier(stroke, t) -> np.ndarray:
    """B(t) of a cubic (4, 3) at the parameters t (M,), shape (M, 3)."""
    t = np.asarray(t, dtype=np.float64)[:, None]
    p0, p1, p2, p3 = np.asarray(stroke, dtype=np.float64)
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def distance_to_curve(points: np.ndarray, stroke) -> float:
    """The largest distance from any of ``points`` (M, 3) to the cubic (densely sampled)."""
    curve = bezier(stroke, np.linspace(0.0, 1.0, 4001))
    return float(np.min(np.linalg.norm(points[:, None] - curve[None], axis=2), axis=1).max())


CURVED = [[0.0, 0.0, 0.0], [0.3, 0.2, 0.1], [0.7, -0.1, 0.3], [1.0, 0.1, 0.4]]  # (4, 3)


def test_module_imports_only_the_standard_library() -> None:
    names = set()
    for node in ast.walk(ast.parse(PATH.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, "strokes.py stands alone: no relative imports"
            names.add((node.module or "").split(".")[0])
    assert names <= {"__future__", "math", "collections"}, names


# --- sampling and handles -------------------------------------------------------------------------


def test_sample_bezier_count_ends_and_midpoint() -> None:
    points = np.array(strokes.sample_bezier(CURVED, 7))
    assert points.shape == (7, 3)
    np.testing.assert_array_equal(points[0], CURVED[0])
    np.testing.assert_array_equal(points[-1], CURVED[3])
    p0, p1, p2, p3 = np.array(CURVED)
    np.testing.assert_allclose(points[3], (p0 + 3 * p1 + 3 * p2 + p3) / 8, atol=1e-15)  # B(1/2)
    np.testing.assert_allclose(points, bezier(CURVED, np.linspace(0, 1, 7)), atol=1e-15)


def test_sample_bezier_needs_two_samples() -> None:
    assert len(strokes.sample_bezier(CURVED, 2)) == 2
    with pytest.raises(ValueError, match="at least 2 samples"):
        strokes.sample_bezier(CURVED, 1)


def test_sampled_positions_are_flat_stroke_after_stroke() -> None:
    second = (np.array(CURVED) + 1.0).tolist()
    flat = strokes.sampled_positions([CURVED, second], 5)
    assert len(flat) == 2 * 5 * 3
    points = np.array(flat).reshape(2, 5, 3)
    np.testing.assert_allclose(points[0], bezier(CURVED, np.linspace(0, 1, 5)), atol=1e-15)
    np.testing.assert_allclose(points[1], bezier(second, np.linspace(0, 1, 5)), atol=1e-15)
    assert strokes.sampled_positions([], 5) == []
    for samples in (2, 5, 16):  # bit for bit what sample_bezier gives, stroke by stroke
        reference = [c for s in (CURVED, second) for p in strokes.sample_bezier(s, samples) for c in p]
        assert strokes.sampled_positions([CURVED, second], samples) == reference


def test_spline_handles_hold_p1_p2_and_mirror_them_outside() -> None:
    first, last = strokes.spline_point_values([[1, 1, 0], [2, 3, 0], [3, 2, 1], [4, 0, 1]])
    assert first == {"co": [1.0, 1.0, 0.0], "handle_left": [0.0, -1.0, 0.0], "handle_right": [2.0, 3.0, 0.0]}
    assert last == {"co": [4.0, 0.0, 1.0], "handle_left": [3.0, 2.0, 1.0], "handle_right": [5.0, -2.0, 1.0]}


# --- validation -----------------------------------------------------------------------------------


def test_as_strokes_reads_arrays_and_names_the_bad_stroke() -> None:
    array = np.arange(24, dtype=np.float32).reshape(2, 4, 3)
    nested = strokes.as_strokes(array)
    assert nested == array.tolist() and type(nested[1][3][2]) is float
    assert strokes.as_strokes([]) == []
    with pytest.raises(ValueError, match="stroke 1 has 3 control points, not 4"):
        strokes.as_strokes([CURVED, CURVED[:3]])
    with pytest.raises(ValueError, match="point 2 has 2 coordinates, not 3"):
        strokes.as_strokes([[[0, 0, 0], [1, 1, 1], [2, 2], [3, 3, 3]]])


def test_frame_numbers() -> None:
    assert strokes.frame_numbers(4, 10, 2) == [10, 12, 14, 16]
    assert strokes.frame_numbers(3) == [1, 2, 3]
    assert strokes.frame_numbers(0, 5, 3) == []
    with pytest.raises(ValueError, match="at least 1"):
        strokes.frame_numbers(3, 1, 0)


# --- fitting hand-drawn strokes -------------------------------------------------------------------


def test_fit_recovers_a_cubic_from_its_samples() -> None:
    samples = bezier(CURVED, np.linspace(0.0, 1.0, 101))
    fitted = np.array(strokes.fit_cubic(samples))
    assert fitted.shape == (4, 3)
    np.testing.assert_array_equal(fitted[[0, 3]], np.array(CURVED)[[0, 3]])  # ends fixed
    # Chord-length parameters are not the cubic's own t, so the inner points move a little (~2 %
    # of the stroke's size here) while the curve itself stays within 0.2 % of it.
    np.testing.assert_allclose(fitted, CURVED, atol=0.03)
    assert distance_to_curve(samples, fitted) < 2e-3


def test_fit_recovers_a_uniformly_parametrised_cubic_exactly() -> None:
    """Where chord length is the cubic's own parameter (constant speed), the fit is exact."""
    p0, p3 = np.array([0.2, -1.0, 0.5]), np.array([1.4, 0.6, -0.3])
    line = np.stack([p0, p0 + (p3 - p0) / 3, p0 + 2 * (p3 - p0) / 3, p3])
    samples = bezier(line, np.linspace(0.0, 1.0, 9))
    np.testing.assert_allclose(strokes.fit_cubic(samples), line, atol=1e-12)


def test_fit_is_the_least_squares_optimum_at_chord_length_parameters() -> None:
    rng = np.random.default_rng(3)
    polyline = np.cumsum(rng.normal(size=(30, 3)), axis=0)  # a wobbly hand-drawn line, (30, 3)
    fitted = np.array(strokes.fit_cubic(polyline.tolist()))
    chords = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    t = np.concatenate([[0.0], np.cumsum(chords)]) / chords.sum()
    basis = np.stack([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t**2 * (1 - t), t**3], axis=1)  # (30, 4)
    rhs = polyline - np.outer(basis[:, 0], polyline[0]) - np.outer(basis[:, 3], polyline[-1])
    inner, *_ = np.linalg.lstsq(basis[:, 1:3], rhs, rcond=None)  # (2, 3)
    np.testing.assert_allclose(fitted[1:3], inner, atol=1e-9)

    def residual(stroke: np.ndarray) -> float:
        return float(np.sum((basis @ stroke - polyline) ** 2))

    best = residual(fitted)
    for _ in range(5):
        nudged = fitted.copy()
        nudged[1:3] += rng.normal(scale=1e-3, size=(2, 3))
        assert residual(nudged) > best


def test_fit_of_one_point_is_that_point() -> None:
    assert strokes.fit_cubic([[0.5, -1.0, 2.0]]) == [[0.5, -1.0, 2.0]] * 4


def test_fit_of_a_segment_is_straight_at_thirds() -> None:
    fitted = strokes.fit_cubic(np.array([[0.0, 0.0, 0.0], [3.0, -6.0, 9.0]]))
    np.testing.assert_allclose(fitted, [[0, 0, 0], [1, -2, 3], [2, -4, 6], [3, -6, 9]], atol=1e-12)


def test_fit_of_three_points_is_straight_from_first_to_last() -> None:
    fitted = strokes.fit_cubic([[0.0, 0.0, 0.0], [1.0, 5.0, 0.0], [3.0, 0.0, 0.0]])
    np.testing.assert_allclose(fitted, [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], atol=1e-12)


def test_fit_with_repeated_points() -> None:
    # Only two distinct points, the first four times over: a straight cubic, not one pulled to 0.
    fitted = strokes.fit_cubic([[1.0, 1.0, 1.0]] * 4 + [[4.0, 1.0, 1.0]])
    np.testing.assert_allclose(fitted, [[1, 1, 1], [2, 1, 1], [3, 1, 1], [4, 1, 1]], atol=1e-12)
    assert strokes.fit_cubic([[2.0, 2.0, 2.0]] * 6) == [[2.0, 2.0, 2.0]] * 4
    # A pen resting on a point mid-stroke leaves a repeat; the curve is still fitted, and close.
    samples = bezier(CURVED, np.linspace(0.0, 1.0, 41))
    resting = np.insert(samples, 20, samples[20], axis=0)
    fitted = np.array(strokes.fit_cubic(resting))
    assert np.isfinite(fitted).all() and distance_to_curve(samples, fitted) < 3e-3


def test_fit_rejects_an_empty_line() -> None:
    with pytest.raises(ValueError, match="at least one point"):
        strokes.fit_cubic([])


# --- colours --------------------------------------------------------------------------------------

DEPTHS = [0.4, -0.2, 0.8, 0.0, 0.2]  # stroke depths along +Y, not sorted


def sketch_at_depths(depths: list[float]) -> list:
    rng = np.random.default_rng(7)
    control = rng.uniform(-0.3, 0.3, size=(len(depths), 4, 3))  # (N, 4, 3)
    control[:, :, 1] += np.subtract(depths, control[:, :, 1].mean(axis=1))[:, None]  # exact depths
    return control.tolist()


def test_depth_colours_are_in_range_and_ordered_near_to_far() -> None:
    colours = np.array(strokes.depth_cue_colours(sketch_at_depths(DEPTHS)))
    near, far = np.array(strokes.DEPTH_NEAR), np.array(strokes.DEPTH_FAR)
    assert colours.shape == (5, 3) and colours.min() >= 0.0 and colours.max() <= 1.0
    order = np.argsort(DEPTHS)
    np.testing.assert_allclose(colours[order[0]], near, atol=1e-12)  # depth −0.2
    np.testing.assert_allclose(colours[order[-1]], far, atol=1e-12)  # depth 0.8
    t = (np.array(DEPTHS) + 0.2) / 1.0
    np.testing.assert_allclose(colours, near + t[:, None] * (far - near), atol=1e-12)
    steps = np.diff(colours[order], axis=0)
    assert np.all(steps * np.sign(far - near) > 0)  # every channel moves one way, near → far


def test_depth_colours_follow_the_view_direction() -> None:
    sketch = sketch_at_depths(DEPTHS)
    backwards = np.array(strokes.depth_cue_colours(sketch, view_direction=(0.0, -2.0, 0.0)))
    np.testing.assert_allclose(backwards[2], strokes.DEPTH_NEAR, atol=1e-12)  # now nearest
    np.testing.assert_allclose(backwards[1], strokes.DEPTH_FAR, atol=1e-12)
    with pytest.raises(ValueError, match="must not be zero"):
        strokes.depth_cue_colours(sketch, view_direction=(0.0, 0.0, 0.0))


def test_depth_colours_of_a_flat_or_empty_sketch() -> None:
    flat = np.array(strokes.depth_cue_colours(sketch_at_depths([0.3, 0.3, 0.3])))
    np.testing.assert_allclose(flat, [strokes.DEPTH_NEAR] * 3, atol=1e-12)
    assert strokes.depth_cue_colours([]) == []


def test_stroke_colours() -> None:
    sketch = sketch_at_depths(DEPTHS)
    assert strokes.stroke_colours(None, sketch) is None
    depth = strokes.stroke_colours("depth", sketch)
    assert [c[3] for c in depth] == [1.0] * 5
    np.testing.assert_allclose([c[:3] for c in depth], strokes.depth_cue_colours(sketch))
    given = strokes.stroke_colours([(1, 0, 0), (0, 1, 0, 0.5)], sketch[:2])
    assert given == [(1.0, 0.0, 0.0, 1.0), (0.0, 1.0, 0.0, 0.5)]
    with pytest.raises(ValueError, match="2 colours for 5 strokes"):
        strokes.stroke_colours([(1, 0, 0)] * 2, sketch)
    with pytest.raises(ValueError, match="'rainbow'"):
        strokes.stroke_colours("rainbow", sketch)


def test_rgba_hex_and_flat_colours() -> None:
    assert strokes.rgba([0.1, 0.2, 0.3]) == (0.1, 0.2, 0.3, 1.0)
    with pytest.raises(ValueError, match="3 or 4 components, not 2"):
        strokes.rgba([0.1, 0.2])
    assert strokes.colour_hex((1.0, 0.5, 0.0)) == "ff8000"
    assert strokes.colour_hex((2.0, -1.0, 0.2, 0.3)) == "ff0033"  # clamped; alpha ignored
    flat = [0.1, 0.2, 0.3, 1.0, 0.4, 0.5, 0.6, 0.5]
    assert strokes.colours_from_flat(flat, 2) == [(0.1, 0.2, 0.3, 1.0), (0.4, 0.5, 0.6, 0.5)]
    assert strokes.colours_from_flat(flat, 3) is None  # stored for another number of strokes
    assert strokes.colours_from_flat(None, 2) is None
