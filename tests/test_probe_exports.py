"""Issue 42, class 10: the files written from a sketch say what the document says, as the
libraries that read them see it. Each motion GIF has one frame per animation frame, read back
with Pillow, also where the motion stands still or the sketch is a dot."""

from __future__ import annotations

import numpy as np
import pytest
from doodle4d.core.document.exports import write_motion_gifs, write_outputs
from doodle4d.core.document.sketch import SketchDocument
from PIL import Image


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
