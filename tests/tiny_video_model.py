"""A tiny, randomly initialised ModelScope-style text-to-video model, saved like the real repo.

The real ``ali-vilab/text-to-video-ms-1.7b`` is a diffusers folder: ``model_index.json``
(``_class_name: TextToVideoSDPipeline``) + ``unet/`` (UNet3DConditionModel) ``vae/``
(AutoencoderKL, the SD VAE) ``text_encoder/`` (CLIPTextModel) ``tokenizer/`` (CLIPTokenizer,
vocab.json + merges.txt) ``scheduler/`` (DDIMScheduler, epsilon, scaled_linear betas). This
module writes the same layout with the real classes at toy sizes, so the code under test loads it
through exactly the path a hub id takes.

The VAE, text encoder and tokenizer are the tiny Stable Diffusion ones (tests/tiny_models.py):
64 px frames -> (4, 8, 8) latents, CLIP hidden size 32, 32 tokens per prompt. The UNet3D has
widths (32, 64), one layer per block and 4 attention heads, on 8x8 latents.
"""

from __future__ import annotations

import json
from pathlib import Path

import diffusers
import torch
from diffusers import DDIMScheduler, UNet3DConditionModel

from bench.train_toy import video_unet
from tests.tiny_models import TEXT_HIDDEN, build_tiny_pipeline

# The betas and flags of the real ModelScope scheduler config.
MODELSCOPE_SCHEDULE = {
    "num_train_timesteps": 1000,
    "beta_start": 0.00085,
    "beta_end": 0.012,
    "beta_schedule": "scaled_linear",
    "clip_sample": False,
    "set_alpha_to_one": False,
    "steps_offset": 1,
}


def build_tiny_unet3d(seed: int = 0) -> UNet3DConditionModel:
    """A UNet3DConditionModel that takes (B, 4, F, 8, 8) latents and (B, L, 32) text states: the
    toy video prior's architecture (bench/train_toy.py) with the tiny CLIP's width, randomly set."""
    torch.manual_seed(seed)
    return video_unet(cross_attention_dim=TEXT_HIDDEN, norm_num_groups=8)


def save_tiny_t2v(
    folder: Path, seed: int = 0, prediction_type: str = "epsilon", safetensors: bool = True
) -> Path:
    """Build the tiny text-to-video model and save it in diffusers' layout; returns ``folder``.

    ``prediction_type`` ``v_prediction`` gives the same architecture with a v-prediction
    scheduler config (ModelScope itself is epsilon). ``safetensors=False`` writes the UNet and VAE
    as pickled ``.bin`` files, as older hub repos have them (transformers 5 always writes the
    text encoder as safetensors).
    """
    folder.mkdir(parents=True, exist_ok=True)
    # The tiny SD parts; its UNet2D and scheduler are dropped. The tokenizer lands in tokenizer/
    # as vocab.json + merges.txt, the way the real repo ships it.
    sd = build_tiny_pipeline("epsilon", folder / "tokenizer", seed)
    sd.text_encoder.save_pretrained(folder / "text_encoder")
    sd.vae.save_pretrained(folder / "vae", safe_serialization=safetensors)
    build_tiny_unet3d(seed).save_pretrained(folder / "unet", safe_serialization=safetensors)
    DDIMScheduler(**MODELSCOPE_SCHEDULE, prediction_type=prediction_type).save_pretrained(
        folder / "scheduler"
    )
    # Written by hand: TextToVideoSDPipeline is deprecated in diffusers, but the real repo names it.
    model_index = {
        "_class_name": "TextToVideoSDPipeline",
        "_diffusers_version": diffusers.__version__,
        "scheduler": ["diffusers", "DDIMScheduler"],
        "text_encoder": ["transformers", "CLIPTextModel"],
        "tokenizer": ["transformers", "CLIPTokenizer"],
        "unet": ["diffusers", "UNet3DConditionModel"],
        "vae": ["diffusers", "AutoencoderKL"],
    }
    (folder / "model_index.json").write_text(json.dumps(model_index, indent=2))
    return folder
