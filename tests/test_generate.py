"""The job requests' precision and memory settings reach the guidance they build."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from core.cameras import CameraSettings
from core.devices import default_dtype
from core.errors import Doodle4DError
from core.generate import AnimateRequest, GenerateRequest, build_guidance, build_video_guidance
from core.stage2 import Stage2Settings

CPU = torch.device("cpu")


def image_request(model: Path, **changes) -> GenerateRequest:
    return GenerateRequest(prompt="a horse", image_model=str(model), sds_resolution=64, **changes)


def video_request(model: Path, **changes) -> AnimateRequest:
    stage2 = Stage2Settings(num_frames=2, camera=CameraSettings(width=64, height=64))
    return AnimateRequest(motion_prompt="a horse galloping", video_model=str(model), stage2=stage2, **changes)


def test_image_request_defaults_and_overrides(tiny_sd_eps: Path):
    default = build_guidance(image_request(tiny_sd_eps), CPU)
    assert default.dtype == default_dtype(CPU)
    assert default.vae.is_gradient_checkpointing and default.vae.use_slicing  # auto: on for the CPU
    low = build_guidance(image_request(tiny_sd_eps, precision="fp32", low_memory=True), CPU)
    assert low.dtype == torch.float32 and low.unet.dtype == torch.float32
    assert low.vae.is_gradient_checkpointing and low.vae.use_slicing
    half = build_guidance(image_request(tiny_sd_eps, precision="bf16"), CPU)
    assert half.unet.dtype == half.vae.dtype == torch.bfloat16


def test_video_request_low_memory_runs_the_views_one_at_a_time(tiny_t2v_eps: Path):
    default = build_video_guidance(video_request(tiny_t2v_eps), CPU)
    assert default.settings.batch_views and default.dtype == default_dtype(CPU)
    low = build_video_guidance(video_request(tiny_t2v_eps, precision="fp32", low_memory=True), CPU)
    assert not low.settings.batch_views and low.dtype == torch.float32
    assert low.vae.is_gradient_checkpointing and low.vae.use_slicing


def test_unknown_precision_is_one_sentence(tiny_sd_eps: Path):
    with pytest.raises(Doodle4DError, match="Unknown precision 'fp8'"):
        build_guidance(image_request(tiny_sd_eps, precision="fp8"), CPU)
