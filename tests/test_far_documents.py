"""A sketch far from the origin with no recorded frame (exported from Blender after its object was
moved): views.png and the SVGs frame it as they frame any sketch, not a blank or off-canvas page; a
sketch in the usual place is drawn exactly as before."""

from __future__ import annotations

import re

import numpy as np
import pytest
from PIL import Image

from doodle4d.core.document.exports import document_camera, write_svg, write_views_png
from doodle4d.core.document.sketch import SketchDocument


def strokes(offset: float, scale: float = 0.3) -> np.ndarray:
    rng = np.random.default_rng(2)
    return rng.uniform(-scale, scale, (6, 4, 3)) + offset  # (N, 4, 3)


def inked(path) -> float:
    """The share of pixels that are not white."""
    image = np.asarray(Image.open(path).convert("L"))
    return float((image < 250).mean())


@pytest.mark.parametrize("offset", [0.0, 25.0, -1e4])
def test_views_and_svgs_frame_a_sketch_wherever_it_lies(tmp_path, offset):
    near, far = SketchDocument(strokes(0.0)), SketchDocument(strokes(offset))
    write_views_png(near, tmp_path / "near.png")
    write_views_png(far, tmp_path / "far.png")
    assert inked(tmp_path / "far.png") > 0.3 * inked(tmp_path / "near.png") > 0
    write_svg(far, tmp_path / "far.svg", "front", size=512)
    numbers = [float(x) for x in re.findall(r"-?\d+\.?\d*", " ".join(
        re.findall(r' d="([^"]+)"', (tmp_path / "far.svg").read_text())))]  # fmt: skip
    assert numbers and 0 <= min(numbers) and max(numbers) <= 512


def test_a_sketch_in_the_usual_place_keeps_its_camera():
    document = SketchDocument(strokes(0.0))
    camera = document_camera(document, 256)
    assert camera.target == (0.0, 0.0, 0.0) and camera.width == 256
    far = document_camera(SketchDocument(strokes(40.0)), 256)
    assert np.allclose(far.target, 40.0, atol=0.31) and far.distance > camera.distance
