"""The loss record: every iteration's loss and terms in the result and the document (resumed
runs included), the document's JSON round trip of it, and the convergence plot."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from doodle4d.core.config.settings import Stage1Settings
from doodle4d.core.document.exports import write_loss_plot, write_outputs
from doodle4d.core.document.sketch import SketchDocument
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.geometry.cameras import CameraSettings, canonical_cameras
from doodle4d.core.guidance.targets import ImageTargetGuidance
from doodle4d.core.optim.loop import CancelToken, ProgressReport
from doodle4d.core.optim.stage1 import run_stage1
from doodle4d.core.render.raster import RasterSettings, render

VIEWS = ["front", "left", "right", "back", "top"]


def target_guidance(size: int = 32) -> ImageTargetGuidance:
    strokes = torch.tensor([[[-0.2, 0.0, 0.0], [-0.1, 0.0, 0.1], [0.1, 0.0, 0.1], [0.2, 0.0, 0.0]]])
    cams = canonical_cameras(VIEWS, CameraSettings(width=size, height=size))
    images = render(strokes, cams, RasterSettings()).image
    return ImageTargetGuidance(dict(zip(VIEWS, images, strict=True)))


def settings(iterations: int = 12) -> Stage1Settings:
    return Stage1Settings(
        iterations=iterations,
        lr=1e-2,
        camera=CameraSettings(width=32, height=32),
        checkpoint_every=5,
        preview_every=100,
    )


def test_every_iteration_is_recorded_and_matches_the_progress_reports():
    events: list[ProgressReport] = []
    result = run_stage1(target_guidance(), settings(), seed=0, progress=events.append)
    history = result.history
    assert set(history) == {"loss", "image", "geometric", "top"}
    assert set(history["top"]) <= {0.0, 1.0}  # whether the iteration drew the top view too
    assert all(len(values) == 12 for values in history.values())
    assert history["loss"] == [pytest.approx(e.loss, rel=1e-5) for e in events]
    assert history["geometric"] == [pytest.approx(e.terms["geometric"], rel=1e-5, abs=1e-12) for e in events]
    for loss, image, geometric in zip(history["loss"], history["image"], history["geometric"], strict=True):
        assert loss == pytest.approx(image + 0.1 * geometric, rel=1e-4)  # L = L_3D + λ_g·L_geometric
    document = result.document("a stroke", 0, {})
    assert document.history == {"stage1": history}


def test_a_resumed_run_keeps_the_history_of_the_first_part(tmp_path):
    full = run_stage1(target_guidance(), settings(), seed=1)
    token, ckpt = CancelToken(), tmp_path / "stage1.ckpt"

    def stop_at_seven(event: ProgressReport) -> None:
        if event.iteration == 7:
            token.cancel()

    part = run_stage1(
        target_guidance(), settings(), seed=1, progress=stop_at_seven, cancel=token, checkpoint=ckpt
    )
    assert part.cancelled and len(part.history["loss"]) == 7
    resumed = run_stage1(target_guidance(), settings(), seed=1, checkpoint=ckpt)
    assert resumed.history == full.history


def test_history_round_trips_and_bad_history_is_refused(tmp_path):
    history = {"stage1": {"loss": [3.0, 2.5, None], "sds": [1.0, 0.5, 0.25]}, "stage2": {"loss": [1.0]}}
    document = SketchDocument(np.zeros((1, 4, 3)), history=history)
    back = SketchDocument.load(document.save(tmp_path / "sketch.json"))
    assert back.history == history
    assert SketchDocument(np.zeros((1, 4, 3)), history={"stage1": {"loss": [float("nan")]}}).history == {
        "stage1": {"loss": [None]}
    }
    data = json.loads(document.to_json())
    del data["history"]  # documents written before the history was kept
    assert SketchDocument.from_dict(data).history == {}
    for bad in ([1, 2], {"stage1": [1.0]}, {"stage1": {"loss": "1"}}, {"stage1": {"loss": [True]}}):
        data["history"] = bad
        with pytest.raises(Doodle4DError, match="history"):
            SketchDocument.from_dict(data)


def test_the_plot_is_drawn_from_the_history(tmp_path):
    result = run_stage1(target_guidance(), settings(30), seed=2)
    document = result.document("a stroke", 2, {})
    folder = tmp_path / "out"
    written = write_outputs(document, folder)
    assert folder / "loss.png" in written
    with Image.open(folder / "loss.png") as image:
        pixels = np.asarray(image.convert("L"))
    assert pixels.shape[1] >= 600 and (pixels < 128).mean() > 0.005  # axes, curves and labels
    flat = SketchDocument(document.control_points)
    with pytest.raises(Doodle4DError, match="no loss history"):
        write_loss_plot(flat, tmp_path / "none.png")
    assert "loss.png" not in {p.name for p in write_outputs(flat, tmp_path / "flat")}
