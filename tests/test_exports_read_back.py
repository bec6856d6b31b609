"""The files written from a sketch say what the document says, as
the libraries that read them see it. Each motion GIF has one frame per animation frame, read back
with Pillow, also where the motion stands still or the sketch is a dot; the USD extent holds the
extent USD itself computes (widths included) at the default time and at every time sample, static
and animated, at several stroke widths, and passes usd-core's validators."""

from __future__ import annotations

import numpy as np
import pygltflib
import pytest
from PIL import Image

from doodle4d.core.document.exports import write_motion_gifs, write_outputs
from doodle4d.core.document.interchange import write_glb, write_usd
from doodle4d.core.document.sketch import SketchDocument


def strokes(n: int = 3, seed: int = 0) -> np.ndarray:
    return (np.random.default_rng(seed).random((n, 4, 3)) * 0.3 - 0.15).astype(np.float32)  # (N, 4, 3)


# ---------------------------------------------------------------- 10. a GIF frame per motion frame


def gif_frames(path) -> int:
    with Image.open(path) as image:
        return image.n_frames


def moving(points: np.ndarray, frames: int, still_from: int | None = None) -> np.ndarray:
    """(K, N, 4, 3): ``points`` sliding along x, standing still from ``still_from`` on."""
    steps = np.arange(frames, dtype=np.float32)
    if still_from is not None:
        steps = np.minimum(steps, still_from)
    return points[None] + 0.02 * steps[:, None, None, None] * np.array([1, 0, 0], np.float32)


@pytest.mark.parametrize(
    ("case", "frames"),
    [("still", 4), ("still", 8), ("pauses", 8), ("moving", 6), ("dot", 4), ("still", 2)],
)
def test_every_motion_gif_has_one_frame_per_animation_frame(case, frames, tmp_path):
    points = strokes()
    if case == "dot":  # a degenerate sketch: every control point in one place
        points = np.zeros((2, 4, 3), np.float32)
    motion = {
        "still": np.stack([points] * frames),
        "dot": np.stack([points] * frames),
        "pauses": moving(points, frames, still_from=3),
        "moving": moving(points, frames),
    }[case]
    document = SketchDocument(points, motion, fps=8.0)
    written = write_motion_gifs(document, tmp_path, size=64)
    assert [p.name for p in written] == ["motion_front.gif", "motion_side.gif"]
    for path in written:
        assert gif_frames(path) == frames, path.name
        with Image.open(path) as image:
            assert image.info["loop"] == 0
            assert image.info["duration"] == 120  # 1000 / 8 fps in GIF's hundredths


def test_the_batch_outputs_of_a_motion_that_stands_still_hold_every_frame(tmp_path):
    points = strokes()
    document = SketchDocument(points, np.stack([points] * 8))
    write_outputs(document, tmp_path)
    assert gif_frames(tmp_path / "motion_front.gif") == gif_frames(tmp_path / "motion_side.gif") == 8


def test_a_moving_gif_shows_the_motion_frame_by_frame(tmp_path):
    points = strokes()
    document = SketchDocument(points, moving(points, 4))
    (front, _) = write_motion_gifs(document, tmp_path, size=64)
    with Image.open(front) as image:
        pictures = []
        for k in range(image.n_frames):
            image.seek(k)
            pictures.append(np.asarray(image.convert("RGB"), dtype=np.int16))
    assert all(np.abs(pictures[k] - pictures[k - 1]).max() > 0 for k in range(1, 4))
    assert pictures[0].min() < 128 < pictures[0].max()  # strokes on a light page


# --------------------------------------------------------------- 11. USD's extent holds the curves


def usd_extents(path):
    """(authored, computed) extents of /Sketch/Strokes at the default time and every time sample."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    curves = UsdGeom.BasisCurves(stage.GetPrimAtPath("/Sketch/Strokes"))
    times = [Usd.TimeCode.Default()] + [Usd.TimeCode(t) for t in curves.GetPointsAttr().GetTimeSamples()]
    pairs = []
    for time in times:
        authored = np.array(curves.GetExtentAttr().Get(time), dtype=np.float64)
        computed = np.array(UsdGeom.Boundable.ComputeExtentFromPlugins(curves, time), dtype=np.float64)
        pairs.append((authored, computed))
    return pairs


def with_width(document: SketchDocument, line_width: float) -> SketchDocument:
    document.settings = {"stage1": {"raster": {"line_width": line_width}}}
    return document


@pytest.mark.parametrize("line_width", [0.002, 0.013, 0.1, 0.5])
@pytest.mark.parametrize("animated", [False, True])
def test_the_usd_extent_holds_what_usd_computes_at_every_time(animated, line_width, tmp_path):
    points = strokes(5)
    frames = np.stack([points * (1 + k) + 0.3 * k for k in range(4)]) if animated else None
    document = with_width(SketchDocument(points, frames), line_width)
    path = write_usd(document, tmp_path / "sketch.usda")
    pairs = usd_extents(path)
    assert len(pairs) == (5 if animated else 1)
    for authored, computed in pairs:
        tolerance = 1e-6 * max(1.0, np.abs(computed).max())
        assert (authored[0] <= computed[0] + tolerance).all() and (
            authored[1] >= computed[1] - tolerance
        ).all()


def test_the_usd_extent_of_a_moving_sketch_follows_each_frame_and_passes_usds_validators(tmp_path):
    from pxr import Usd, UsdValidation

    points = strokes(4)
    frames = np.stack([points + np.array([2.0 * k, 0, 0], np.float32) for k in range(3)])
    path = write_usd(with_width(SketchDocument(points, frames), 0.05), tmp_path / "sketch.usda")
    for authored, computed in usd_extents(path):
        np.testing.assert_allclose(authored, computed, rtol=1e-6, atol=1e-7)  # not one box of all frames
    registry = UsdValidation.ValidationRegistry()
    names = ("usdGeomValidators:", "usdValidation:")
    validators = [v for v in registry.GetOrLoadAllValidators() if str(v.GetMetadata().name).startswith(names)]
    assert len(validators) >= 4
    stage = Usd.Stage.Open(str(path))
    errors = [e for v in validators for e in v.Validate(stage)]
    assert not errors, [e.GetMessage() for e in errors]


def test_a_glb_of_the_same_sketch_still_loads(tmp_path):
    points = strokes()
    path = write_glb(SketchDocument(points, np.stack([points] * 3)), tmp_path / "sketch.glb")
    assert pygltflib.GLTF2().load(str(path)).animations
