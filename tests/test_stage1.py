"""Stage I end to end with a tiny Stable Diffusion on CPU: progress, cancel, resume, seeds, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from doodle4d.core.config.requests import SDSettings
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.geometry.cameras import CameraSettings
from doodle4d.core.geometry.initialization import InitSettings
from doodle4d.core.guidance.base import GuidanceOutput
from doodle4d.core.guidance.sd import StableDiffusionGuidance
from doodle4d.core.mesh.loading import mesh_from_arrays
from doodle4d.core.optim.loop import CancelToken, ProgressReport
from doodle4d.core.optim.stage1 import Stage1Settings, geometric_loss, run_stage1

ITERATIONS = 8


@pytest.fixture(scope="module")
def sd_guidance(tiny_sd_eps):
    return StableDiffusionGuidance(SDSettings(model=str(tiny_sd_eps), resolution=64), "a horse")


def settings(**changes) -> Stage1Settings:
    base = dict(
        iterations=ITERATIONS,
        preview_every=3,
        checkpoint_every=4,
        camera=CameraSettings(width=64, height=64),
    )
    base.update(changes)
    return Stage1Settings(**base)


@pytest.mark.models
def test_end_to_end_with_tiny_sd(sd_guidance):
    events: list[ProgressReport] = []
    result = run_stage1(sd_guidance, settings(), seed=3, progress=events.append)
    assert result.control_points.shape == (16, 4, 3)
    assert np.isfinite(result.control_points).all()
    assert not result.cancelled and result.iterations_done == ITERATIONS
    assert [e.iteration for e in events] == list(range(1, ITERATIONS + 1))
    assert all(e.total == ITERATIONS and e.stage == "stage1" and np.isfinite(e.loss) for e in events)
    assert {"sds", "t", "geometric"} <= set(events[0].terms)
    previews = [e.iteration for e in events if e.control_points is not None]
    assert previews == [3, 6, 8]
    assert np.array_equal(events[-1].control_points, result.control_points)
    from doodle4d.core.geometry.initialization import random_strokes

    start = random_strokes(InitSettings(), 3).numpy()
    assert not np.allclose(start, result.control_points)  # the guidance moved the strokes
    doc = result.document("a horse", 3, {"iterations": ITERATIONS})
    assert doc.num_strokes == 16 and doc.prompt == "a horse"
    from doodle4d.core.worker.service import progress_message

    assert progress_message(events[0]).wire()["type"] == "progress"


@pytest.mark.models
def test_same_seed_same_result(sd_guidance):
    a = run_stage1(sd_guidance, settings(), seed=11)
    b = run_stage1(sd_guidance, settings(), seed=11)
    c = run_stage1(sd_guidance, settings(), seed=12)
    assert np.array_equal(a.control_points, b.control_points)
    assert not np.allclose(a.control_points, c.control_points)


@pytest.mark.models
def test_cancel_stops_within_one_iteration_and_resume_equals_uninterrupted(sd_guidance, tmp_path):
    full = run_stage1(sd_guidance, settings(), seed=5)
    token = CancelToken()
    seen: list[int] = []

    def cancel_at_three(event: ProgressReport) -> None:
        seen.append(event.iteration)
        if event.iteration == 3:
            token.cancel()

    ckpt = tmp_path / "stage1.ckpt"
    part = run_stage1(
        sd_guidance, settings(), seed=5, progress=cancel_at_three, cancel=token, checkpoint=ckpt
    )
    assert part.cancelled and part.iterations_done == 3 and seen == [1, 2, 3]
    assert ckpt.exists()
    rest: list[int] = []
    resumed = run_stage1(
        sd_guidance, settings(), seed=5, checkpoint=ckpt, progress=lambda e: rest.append(e.iteration)
    )
    assert rest == list(range(4, ITERATIONS + 1))
    assert np.array_equal(resumed.control_points, full.control_points)
    assert not ckpt.exists()  # a finished run leaves no checkpoint behind


@pytest.mark.models
def test_resume_after_a_crash_from_the_periodic_checkpoint(sd_guidance, tmp_path):
    full = run_stage1(sd_guidance, settings(), seed=6)
    ckpt = tmp_path / "stage1.ckpt"

    def crash_at_six(event: ProgressReport) -> None:
        if event.iteration == 6:
            raise RuntimeError("worker killed")

    with pytest.raises(RuntimeError):
        run_stage1(sd_guidance, settings(), seed=6, progress=crash_at_six, checkpoint=ckpt)
    assert ckpt.exists()  # written at iteration 4
    resumed = run_stage1(sd_guidance, settings(), seed=6, checkpoint=ckpt)
    assert np.array_equal(resumed.control_points, full.control_points)


@pytest.mark.models
def test_checkpoint_of_another_run_is_refused(sd_guidance, tmp_path):
    ckpt = tmp_path / "stage1.ckpt"
    token = CancelToken()
    token.cancel()
    run_stage1(sd_guidance, settings(), seed=1, cancel=token, checkpoint=ckpt)
    with pytest.raises(Doodle4DError, match="another run"):
        run_stage1(sd_guidance, settings(), seed=2, checkpoint=ckpt)
    ckpt.write_bytes(b"not a checkpoint")
    with pytest.raises(Doodle4DError, match="cannot be read"):
        run_stage1(sd_guidance, settings(), seed=1, checkpoint=ckpt)


class RecordingGuidance:
    """A weight-free guidance that pulls all ink toward the image centre and records the views."""

    def __init__(self) -> None:
        self.views: list[list[str]] = []

    def __call__(self, images, views, *, step, total, generator=None) -> GuidanceOutput:
        self.views.append(list(views))
        return GuidanceOutput(loss=(1 - images).mean())


def test_views_and_top_view_probability():
    always = RecordingGuidance()
    run_stage1(always, settings(top_view_probability=1.0, camera=CameraSettings(width=16, height=16)))
    assert all(v == ["front", "left", "right", "back", "top"] for v in always.views)
    never = RecordingGuidance()
    run_stage1(never, settings(top_view_probability=0.0, camera=CameraSettings(width=16, height=16)))
    assert all(v == ["front", "left", "right", "back"] for v in never.views)
    sometimes = RecordingGuidance()
    run_stage1(
        sometimes,
        settings(iterations=400, top_view_probability=0.1, camera=CameraSettings(width=8, height=8)),
    )
    share = sum("top" in v for v in sometimes.views) / 400
    assert 0.05 < share < 0.16


def test_refines_given_strokes():
    given = np.array([[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0], [0.3, 0.0, 0.05]]] * 3)
    first: list[np.ndarray] = []
    result = run_stage1(
        RecordingGuidance(),
        settings(iterations=2, preview_every=1, camera=CameraSettings(width=16, height=16)),
        init_points=given,
        progress=lambda e: first.append(e.control_points),
    )
    assert result.control_points.shape == (3, 4, 3)
    assert np.abs(first[0] - given).max() < 0.01  # one Adam step from the artist's strokes


def test_geometric_loss():
    straight = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]])
    assert float(geometric_loss(straight)) < 1e-10
    corner = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 2, 0]]])
    # Two turns: 90° (|u1 - u0|² = 2) and straight (0), over N = 1 stroke.
    assert abs(float(geometric_loss(corner)) - 2.0) < 1e-5
    degenerate = torch.zeros(2, 4, 3, requires_grad=True)
    loss = geometric_loss(degenerate)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(degenerate.grad).all()


@pytest.mark.parametrize(
    "change, message",
    [
        ({"iterations": 0}, "iterations"),
        ({"iterations": -5}, "iterations"),
        ({"init": InitSettings(num_strokes=0)}, "strokes"),
        ({"init": InitSettings(num_strokes=-1)}, "strokes"),
        ({"lr": 0.0}, "learning rate"),
    ],
)
def test_bad_settings(change, message):
    with pytest.raises(Doodle4DError, match=message):
        run_stage1(RecordingGuidance(), settings(**change))


@pytest.mark.models
def test_bad_inputs_give_one_clear_error(tiny_sd_eps, tmp_path, monkeypatch):
    with pytest.raises(Doodle4DError, match="prompt is empty"):
        StableDiffusionGuidance(SDSettings(model=str(tiny_sd_eps), resolution=64), "   ")
    with pytest.raises(Doodle4DError, match="does not exist"):
        StableDiffusionGuidance(SDSettings(model=str(tmp_path / "missing.safetensors")), "a horse")
    import huggingface_hub.constants

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    with pytest.raises(Doodle4DError) as info:
        StableDiffusionGuidance(SDSettings(model="nobody/no-such-model-4doodle"), "a horse")
    assert "\n" not in str(info.value)
    with pytest.raises(Doodle4DError, match="no faces"):
        mesh_from_arrays(np.zeros((3, 3)), np.zeros((0, 3), dtype=int))
