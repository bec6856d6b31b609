"""The exports draw strokes as wide as the guidance saw them: the document's recorded stroke width
(a fraction of the image height) in views.png, the SVG and the GLB's tubes."""

from __future__ import annotations

import re

import numpy as np
import pytest
import trimesh
from PIL import Image

from doodle4d.core.config.recorded import stroke_radius
from doodle4d.core.config.settings import DEFAULT_LINE_WIDTH, CameraSettings
from doodle4d.core.document.exports import document_raster, write_glb, write_svg, write_views_png
from doodle4d.core.document.sketch import SketchDocument

# One straight stroke along x through the origin, seen side-on by the front and back views.
STROKE = np.array([[[-0.3, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.1, 0.0, 0.0], [0.3, 0.0, 0.0]]])


def document(line_width: float | None) -> SketchDocument:
    settings = {} if line_width is None else {"stage1": {"raster": {"line_width": line_width}}}
    return SketchDocument(STROKE, settings=settings)


def test_the_recorded_width_is_read_and_old_keys_are_left_out():
    assert document(None).settings == {} and document_raster(document(None)).line_width == DEFAULT_LINE_WIDTH
    assert document_raster(document(0.03)).line_width == 0.03
    old = SketchDocument(STROKE, settings={"stage1": {"raster": {"stroke_width": 2.0, "spacing": 0.25}}})
    raster = document_raster(old)
    assert (raster.line_width, raster.spacing) == (DEFAULT_LINE_WIDTH, 0.25)
    motion = SketchDocument(STROKE, settings={"motion": {"stage2": {"raster": {"line_width": 0.02}}}})
    assert document_raster(motion, "stage2").line_width == 0.02


@pytest.mark.parametrize("size", [256, 512])
def test_svg_stroke_width_is_the_fraction_of_its_height(tmp_path, size):
    text = write_svg(document(0.02), tmp_path / "front.svg", "front", size=size).read_text()
    width = float(re.search(r'stroke-width="([0-9.]+)"', text).group(1))
    assert width == pytest.approx(0.02 * size, abs=0.01)


def test_views_png_ink_grows_with_the_recorded_width(tmp_path):
    def inked(line_width: float) -> int:
        path = write_views_png(document(line_width), tmp_path / f"{line_width}.png", size=256)
        with Image.open(path) as image:
            grey = np.asarray(image.convert("L"), dtype=float)
        front = grey[:, :256]  # the strip's first panel
        # One depth, so the near colour (0.05, 0.1, 0.45) throughout: grey = 1 − ink·(1 − 0.125);
        # the rows above half ink span the stroke's width at half maximum.
        near_grey = 0.299 * 0.05 + 0.587 * 0.1 + 0.114 * 0.45
        rows = (front < 255 * (1 - 0.5 * (1 - near_grey))).any(axis=1).sum()
        return int(rows)

    thin, thick = inked(0.013), inked(0.04)
    assert thin == pytest.approx(0.013 * 256, abs=1.5)
    assert thick == pytest.approx(0.04 * 256, abs=1.5)


def test_glb_tubes_are_as_wide_as_the_strokes_at_the_camera(tmp_path):
    path = write_glb(document(0.02), tmp_path / "sketch.glb")
    mesh = trimesh.load(path, force="mesh")
    # glTF is Y up: Blender's (x, y, z) is glTF's (x, z, -y); the stroke runs along x.
    vertices = np.asarray(mesh.vertices)
    radius = np.linalg.norm(vertices[:, 1:], axis=1)
    expected = 0.5 * 0.02 * CameraSettings().visible_height()
    assert radius.max() == pytest.approx(expected, rel=1e-3)
    assert CameraSettings().visible_height() == pytest.approx(2 * 1.5 * np.tan(np.radians(20)))
    assert stroke_radius(document(0.02).settings) == pytest.approx(expected)
    assert stroke_radius({}) == pytest.approx(0.5 * DEFAULT_LINE_WIDTH * 1.0919, rel=1e-3)  # 7.1 mm
    assert stroke_radius({"stage1": {"raster": {"line_width": -1}}}) == stroke_radius({})  # refused: defaults
