"""The job requests' precision and memory settings reach the guidance they build."""

from __future__ import annotations

import weakref
from pathlib import Path

import pytest
import torch

import doodle4d.core.optim.pipeline as pipeline_module
from doodle4d.core.config.requests import (
    AnimateRequest,
    GenerateRequest,
    SDSettings,
    Stage2Settings,
    VideoSDSettings,
)
from doodle4d.core.config.settings import CameraSettings, InitSettings, Stage1Settings
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.guidance.registry import build_guidance
from doodle4d.core.models.devices import default_dtype
from doodle4d.core.optim.pipeline import pipeline

pytestmark = [pytest.mark.models]

CPU = torch.device("cpu")


def image_request(model: Path, **changes) -> GenerateRequest:
    return GenerateRequest(prompt="a horse", image=SDSettings(model=str(model), resolution=64), **changes)


def video_request(model: Path, **changes) -> AnimateRequest:
    stage2 = Stage2Settings(num_frames=2, camera=CameraSettings(width=64, height=64))
    video = VideoSDSettings(model=str(model))
    return AnimateRequest(motion_prompt="a horse galloping", video=video, stage2=stage2, **changes)


def test_image_request_defaults_and_overrides(tiny_sd_eps: Path):
    default = build_guidance(image_request(tiny_sd_eps), CPU)
    assert default.dtype == default_dtype(CPU)
    assert default.vae.is_gradient_checkpointing and default.vae.use_slicing  # auto: on for the CPU
    assert default.settings.enable_vae_slicing is None and default.settings.gradient_checkpointing is None
    low = build_guidance(image_request(tiny_sd_eps, precision="fp32", low_memory=True), CPU)
    assert low.dtype == torch.float32 and low.unet.dtype == torch.float32
    assert low.vae.is_gradient_checkpointing and low.vae.use_slicing
    assert low.settings.enable_vae_slicing is True and low.settings.gradient_checkpointing is True
    half = build_guidance(image_request(tiny_sd_eps, precision="bf16"), CPU)
    assert half.unet.dtype == half.vae.dtype == torch.bfloat16


def test_video_request_low_memory_runs_the_views_one_at_a_time(tiny_t2v_eps: Path):
    default = build_guidance(video_request(tiny_t2v_eps), CPU)
    assert default.settings.batch_views and default.dtype == default_dtype(CPU)
    assert default.settings.enable_vae_slicing is None and default.settings.gradient_checkpointing is None
    low = build_guidance(video_request(tiny_t2v_eps, precision="fp32", low_memory=True), CPU)
    assert not low.settings.batch_views and low.dtype == torch.float32
    assert low.vae.is_gradient_checkpointing and low.vae.use_slicing
    assert low.settings.enable_vae_slicing is True and low.settings.gradient_checkpointing is True


def test_unknown_precision_is_one_sentence(tiny_sd_eps: Path):
    with pytest.raises(Doodle4DError, match="Unknown precision 'fp8'"):
        build_guidance(image_request(tiny_sd_eps, precision="fp8"), CPU)


def small_stage1(request: GenerateRequest) -> GenerateRequest:
    request.stage1 = Stage1Settings(
        iterations=2, init=InitSettings(num_strokes=3), camera=CameraSettings(width=64, height=64)
    )
    return request


def test_pipeline_loads_the_video_model_only_after_stage1_released_its_models(
    tiny_sd_eps: Path, tiny_t2v_eps: Path, monkeypatch
):
    image_unets: list[weakref.ref] = []
    seen_alive: list[bool] = []
    real_build = pipeline_module.build_guidance

    def build(request, device, **inputs):
        if isinstance(request, AnimateRequest):
            seen_alive.append(image_unets[0]() is not None)
        guidance = real_build(request, device, **inputs)
        if isinstance(request, GenerateRequest):
            image_unets.append(weakref.ref(guidance.unet))
        return guidance

    monkeypatch.setattr(pipeline_module, "build_guidance", build)
    animate = video_request(tiny_t2v_eps)
    animate.stage2.iterations = 2
    document, cancelled = pipeline(small_stage1(image_request(tiny_sd_eps)), animate)
    assert not cancelled and document.frames is not None
    assert seen_alive == [False]  # Stage I's UNet was gone when the video model was built
    expected = str(default_dtype(CPU)).removeprefix("torch.")
    assert document.settings["model_dtype"] == expected  # what precision="auto" became


@pytest.mark.parametrize("which", ["missing", "image model"])
def test_pipeline_refuses_a_wrong_video_model_before_stage1(tiny_sd_eps: Path, tmp_path: Path, which: str):
    steps: list = []
    video_model = tmp_path / "nowhere" if which == "missing" else tiny_sd_eps
    message = "does not exist" if which == "missing" else "not a text-to-video"
    with pytest.raises(Doodle4DError, match=message):
        pipeline(
            small_stage1(image_request(tiny_sd_eps)),
            video_request(video_model),
            progress=steps.append,
        )
    assert steps == []  # no Stage I iteration ran
