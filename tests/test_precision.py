"""Locked strokes and pinned frames come back bit for bit at the precision they were given: a float64
sketch far from the origin (where float32 moves a point by millimetres) keeps its locked strokes and
its pinned frames exactly, through the run and through the document's JSON (the document holds
float64; float32 input keeps its float32 values)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from doodle4d.core.config.requests import AnimateRequest, GenerateRequest, Stage2Settings
from doodle4d.core.config.settings import CameraSettings, MeshSettings, RasterSettings, Stage1Settings
from doodle4d.core.document.sketch import SketchDocument
from doodle4d.core.geometry.cameras import MOTION_VIEWS
from doodle4d.core.guidance.video_targets import VideoTargetGuidance
from doodle4d.core.mesh.loading import mesh_from_arrays
from doodle4d.core.optim.pipeline import animate, generate

BOX = mesh_from_arrays(
    [[x, y, z] for x in (-0.3, 0.3) for y in (-0.3, 0.3) for z in (-0.3, 0.3)],
    [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
)  # fmt: skip


def far_strokes(count: int, offset: float, dtype) -> np.ndarray:
    """Strokes near ``offset`` on every axis, with digits float32 cannot hold there. (N, 4, 3)"""
    rng = np.random.default_rng(7)
    start = rng.uniform(-1, 1, (count, 1, 3))
    steps = rng.uniform(-0.3, 0.3, (count, 3, 3)).cumsum(1)
    return (np.concatenate([start, start + steps], 1) + offset + 1e-7 * np.pi).astype(dtype)


def tiny_stage1() -> Stage1Settings:
    return Stage1Settings(
        iterations=3, camera=CameraSettings(width=32, height=32), raster=RasterSettings(line_width=0.04)
    )


def request() -> GenerateRequest:
    return GenerateRequest(mesh_sketch=MeshSettings(strokes=8, iterations=3), stage1=tiny_stage1())


@pytest.mark.slow
@pytest.mark.parametrize("offset", [1e5, -3.3e4, 0.0])
def test_float64_locked_strokes_come_back_bit_for_bit(offset):
    given = far_strokes(6, offset, np.float64)
    assert not np.array_equal(given.astype(np.float32).astype(np.float64), given) or offset == 0.0
    document, _ = generate(request(), init_points=given, locked=[0, 2, 5], mesh=BOX)
    assert document.control_points.dtype == np.float64
    assert np.array_equal(document.control_points[[0, 2, 5]], given[[0, 2, 5]])
    again = SketchDocument.from_json(document.to_json())  # the file the batch writes and reads back
    assert np.array_equal(again.control_points[[0, 2, 5]], given[[0, 2, 5]])


@pytest.mark.slow
def test_float32_input_keeps_its_float32_values_and_lists_are_read_as_float64():
    given = far_strokes(4, 100.0, np.float32)
    document, _ = generate(request(), init_points=given, locked=[1], mesh=BOX)
    assert np.array_equal(document.control_points[1], given[1])  # float32's values, held exactly
    as_lists = far_strokes(4, 1e5, np.float64)
    document, _ = generate(request(), init_points=as_lists.tolist(), locked=[3], mesh=BOX)
    assert np.array_equal(document.control_points[3], as_lists[3])


def test_float64_pinned_frames_come_back_bit_for_bit():
    static = far_strokes(3, 1e5, np.float64)
    frames = np.stack([static + 0.01 * k for k in range(4)])  # (K, N, 4, 3) float64
    document = SketchDocument(control_points=static, frames=frames, fps=8, prompt="far", pinned=[0, 3])
    camera = CameraSettings(width=32, height=32)
    stage2 = Stage2Settings(num_frames=4, iterations=2, warm_start_iterations=2, camera=camera)
    guidance = VideoTargetGuidance({view: torch.ones(4, 32, 32) for view in MOTION_VIEWS})
    result, _ = animate(document, AnimateRequest(stage2=stage2), guidance=guidance)
    assert np.array_equal(result.frames[[0, 3]], frames[[0, 3]])
    assert np.array_equal(result.control_points, static)
