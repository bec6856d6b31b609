"""Tiny, randomly initialised Stable Diffusion models, saved the way real ones are published.

No weights can be downloaded here, so tests build the real diffusers/transformers classes at toy
sizes and save them in diffusers' folder layout (``model_index.json`` + ``unet/ vae/ text_encoder/
tokenizer/ scheduler/``). The code under test then loads them through exactly the path a hub id
takes. ``save_ldm_single_file`` writes the same weights in the original (LDM / A1111) single-file
key layout, so ``StableDiffusionPipeline.from_single_file`` can be exercised too.

Sizes: 64 px images -> VAE (factor 8) -> (4, 8, 8) latents; UNet widths (32, 64); CLIP text
encoder with hidden size 32 and a 517-token byte-level BPE vocabulary, 32 tokens per prompt.
"""

from __future__ import annotations

from pathlib import Path

import torch
from diffusers import (
    AutoencoderKL,
    DDIMScheduler,
    DDPMScheduler,
    PNDMScheduler,
    StableDiffusionPipeline,
    UNet2DConditionModel,
)
from safetensors.torch import save_file

from bench.train_toy import UNET_LATENTS, autoencoder, write_tokenizer
from bench.train_toy import text_encoder as build_text_encoder

IMAGE_SIZE = 64
MAX_TOKENS = 32
TEXT_HIDDEN = 32


def write_tiny_clip_tokenizer(folder: Path) -> None:
    """Write ``vocab.json`` / ``merges.txt`` like a real SD ``tokenizer/`` folder: every
    byte-level character with and without the end-of-word marker, so any prompt tokenises
    (character by character); three merges make the BPE path non-trivial, as in transformers' own
    CLIP tokenizer tests (the toy priors' tokenizer writer, bench/train_toy.py, with two words)."""
    write_tokenizer(folder, ["low", "er"], MAX_TOKENS)


def scaled_linear_alphas_cumprod() -> torch.Tensor:
    """ᾱ of SD's and ModelScope's scaled_linear betas, from the formula rather than from a loaded
    scheduler: (1000,)."""
    betas = torch.linspace(0.00085**0.5, 0.012**0.5, 1000, dtype=torch.float64) ** 2
    return torch.cumprod(1 - betas, 0).float()


def assert_loaded_for_guidance(components, prediction_type: str) -> None:
    """What a loader hands a guidance: DDPM with the checkpoint's prediction type on Stable
    Diffusion's scaled-linear schedule, and every module frozen in eval mode."""
    assert isinstance(components.scheduler, DDPMScheduler)
    assert components.scheduler.config.prediction_type == prediction_type
    torch.testing.assert_close(components.scheduler.alphas_cumprod, scaled_linear_alphas_cumprod())
    for module in (components.unet, components.vae, components.text_encoder):
        assert not module.training
        assert not any(p.requires_grad for p in module.parameters())


def losses_on_one_draw(guidances, inputs: torch.Tensor, views) -> list[float]:
    """Each guidance's loss on ``inputs`` with the same seeded draw of t and noise."""
    return [
        float(g(inputs, views, step=0, total=1, generator=torch.Generator().manual_seed(13)).loss)
        for g in guidances
    ]


def hand_embedding(components, text: str) -> torch.Tensor:
    """CLIP hidden states of ``text`` by hand from the components' tokenizer and text encoder: (1, L, D)."""
    ids = components.tokenizer(
        text, padding="max_length", max_length=components.tokenizer.model_max_length, return_tensors="pt"
    )
    with torch.no_grad():
        return components.text_encoder(ids.input_ids)[0]


def build_tiny_pipeline(prediction_type: str, tokenizer_dir: Path, seed: int = 0) -> StableDiffusionPipeline:
    """A StableDiffusionPipeline of tiny random models.

    ``epsilon`` mirrors SD 2.1-base (PNDM scheduler config, conv attention projections);
    ``v_prediction`` mirrors SD 2.1-768 (DDIM scheduler config, linear projections), so the
    loader's conversion to DDPMScheduler and both UNet layouts are exercised.
    """
    torch.manual_seed(seed)
    tokenizer = write_tokenizer(tokenizer_dir, ["low", "er"], MAX_TOKENS)
    text_encoder = build_text_encoder(tokenizer, hidden=TEXT_HIDDEN, intermediate=37)
    v_pred = prediction_type == "v_prediction"
    unet = UNet2DConditionModel(
        **UNET_LATENTS,  # 8 × 8 latents of a 64 px image, as the toy priors'
        block_out_channels=(32, 64),
        down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
        cross_attention_dim=TEXT_HIDDEN,
        attention_head_dim=(2, 4) if v_pred else 8,
        use_linear_projection=v_pred,
        norm_num_groups=8,
    )
    vae = autoencoder(widths=(8, 8, 16, 16), groups=4, size=IMAGE_SIZE)
    # The betas and flags of the real SD 2.1 scheduler configs.
    schedule = {
        "num_train_timesteps": 1000,
        "beta_start": 0.00085,
        "beta_end": 0.012,
        "beta_schedule": "scaled_linear",
        "prediction_type": prediction_type,
        "set_alpha_to_one": False,
        "steps_offset": 1,
    }
    if v_pred:
        scheduler = DDIMScheduler(**schedule, clip_sample=False)
    else:
        scheduler = PNDMScheduler(**schedule, skip_prk_steps=True)
    parts = {"vae": vae, "text_encoder": text_encoder, "tokenizer": tokenizer, "unet": unet}
    no_checker = {"safety_checker": None, "feature_extractor": None, "requires_safety_checker": False}
    return StableDiffusionPipeline(**parts, scheduler=scheduler, **no_checker)


def save_tiny_sd(folder: Path, prediction_type: str, seed: int = 0, safetensors: bool = True) -> Path:
    """Build a tiny SD model and save it in diffusers' layout; returns ``folder``.

    ``safetensors=False`` writes pickled ``.bin`` weights, as older hub repos have them. The saved
    ``tokenizer/`` is replaced by vocab.json + merges.txt, which is how the real SD repos ship it
    (transformers converts it to a fast tokenizer on load, as it will for a real id).
    """
    pipe = build_tiny_pipeline(prediction_type, folder.parent / f"{folder.name}-tokenizer", seed)
    pipe.save_pretrained(folder, safe_serialization=safetensors)
    for saved in (folder / "tokenizer").iterdir():
        saved.unlink()
    write_tiny_clip_tokenizer(folder / "tokenizer")
    return folder


def _unet_to_ldm(unet: UNet2DConditionModel) -> dict[str, torch.Tensor]:
    """Rename a diffusers UNet state dict to the original ``model.diffusion_model.*`` layout.

    The inverse of diffusers' ``convert_ldm_unet_checkpoint`` for SD-style UNets of any depth:
    ``input_blocks`` hold conv_in, then per level ``layers_per_block`` (resnet, attention) pairs
    and a downsampler; ``middle_block`` is resnet/attention/resnet; ``output_blocks`` hold
    ``layers_per_block + 1`` (resnet, attention) pairs per level, the upsampler last.
    """
    sd = unet.state_dict()
    per_level = unet.config.layers_per_block
    levels = len(unet.config.block_out_channels)
    renames = {
        "time_embedding.linear_1.": "time_embed.0.",
        "time_embedding.linear_2.": "time_embed.2.",
        "conv_in.": "input_blocks.0.0.",
        "conv_norm_out.": "out.0.",
        "conv_out.": "out.2.",
        "mid_block.resnets.0.": "middle_block.0.",
        "mid_block.attentions.0.": "middle_block.1.",
        "mid_block.resnets.1.": "middle_block.2.",
    }
    for level in range(levels):
        for layer in range(per_level):
            block = 1 + level * (per_level + 1) + layer
            renames[f"down_blocks.{level}.resnets.{layer}."] = f"input_blocks.{block}.0."
            renames[f"down_blocks.{level}.attentions.{layer}."] = f"input_blocks.{block}.1."
        down = 1 + level * (per_level + 1) + per_level
        renames[f"down_blocks.{level}.downsamplers.0.conv."] = f"input_blocks.{down}.0.op."
        for layer in range(per_level + 1):
            block = level * (per_level + 1) + layer
            renames[f"up_blocks.{level}.resnets.{layer}."] = f"output_blocks.{block}.0."
            renames[f"up_blocks.{level}.attentions.{layer}."] = f"output_blocks.{block}.1."
        up_slot = 2 if f"up_blocks.{level}.attentions.0.norm.weight" in sd else 1
        last = level * (per_level + 1) + per_level
        renames[f"up_blocks.{level}.upsamplers.0.conv."] = f"output_blocks.{last}.{up_slot}.conv."
    resnet_parts = {
        "norm1": "in_layers.0",
        "conv1": "in_layers.2",
        "norm2": "out_layers.0",
        "conv2": "out_layers.3",
        "time_emb_proj": "emb_layers.1",
        "conv_shortcut": "skip_connection",
    }
    out = {}
    for key, value in sd.items():
        prefix = next(p for p in renames if key.startswith(p))
        rest = key[len(prefix) :]
        if ".resnets." in prefix:
            part, _, param = rest.partition(".")
            rest = f"{resnet_parts[part]}.{param}"
        out["model.diffusion_model." + renames[prefix] + rest] = value
    return out


def _vae_to_ldm(vae: AutoencoderKL) -> dict[str, torch.Tensor]:
    """Rename a diffusers VAE state dict to the original ``first_stage_model.*`` layout.

    The decoder's up blocks are numbered in reverse in LDM, and the mid-block attention's linear
    layers were 1x1 convolutions there (so they get their trailing (1, 1) back).
    """
    levels = len(vae.config.block_out_channels)
    attention_parts = {
        "group_norm.": "norm.",
        "to_q.": "q.",
        "to_k.": "k.",
        "to_v.": "v.",
        "to_out.0.": "proj_out.",
    }
    renames = {"encoder.conv_norm_out.": "encoder.norm_out.", "decoder.conv_norm_out.": "decoder.norm_out."}
    for part in ("encoder", "decoder"):
        renames[f"{part}.mid_block.resnets.0."] = f"{part}.mid.block_1."
        renames[f"{part}.mid_block.resnets.1."] = f"{part}.mid.block_2."
        renames[f"{part}.mid_block.attentions.0."] = f"{part}.mid.attn_1."
    for i in range(levels):
        renames[f"encoder.down_blocks.{i}.resnets."] = f"encoder.down.{i}.block."
        renames[f"encoder.down_blocks.{i}.downsamplers.0."] = f"encoder.down.{i}.downsample."
        renames[f"decoder.up_blocks.{i}.resnets."] = f"decoder.up.{levels - 1 - i}.block."
        renames[f"decoder.up_blocks.{i}.upsamplers.0."] = f"decoder.up.{levels - 1 - i}.upsample."
    out = {}
    for key, value in vae.state_dict().items():
        prefix = next((p for p in renames if key.startswith(p)), "")
        rest = key[len(prefix) :].replace("conv_shortcut", "nin_shortcut")
        if prefix.endswith("attentions.0."):
            part = next(p for p in attention_parts if rest.startswith(p))
            rest = attention_parts[part] + rest[len(part) :]
            if rest.endswith(".weight") and value.ndim == 2:
                value = value[:, :, None, None]
        out["first_stage_model." + renames.get(prefix, prefix) + rest] = value
    return out


def ldm_state_dict(pipe: StableDiffusionPipeline) -> dict[str, torch.Tensor]:
    """The whole pipeline as one original-layout state dict (SD 1.x-style CLIP text encoder keys)."""
    text = {
        "cond_stage_model.transformer.text_model." + key: value
        for key, value in pipe.text_encoder.state_dict().items()
    }
    tensors = {**_unet_to_ldm(pipe.unet), **_vae_to_ldm(pipe.vae), **text}
    return {key: value.contiguous() for key, value in tensors.items()}


def save_ldm_single_file(folder: Path, path: Path) -> Path:
    """Save the tiny diffusers model in ``folder`` as one original-layout file at ``path``.

    ``.safetensors`` is written with safetensors; any other suffix (``.ckpt``) with ``torch.save``
    under a ``state_dict`` key, as the original checkpoints were.
    """
    pipe = StableDiffusionPipeline.from_pretrained(folder, safety_checker=None, feature_extractor=None)
    tensors = ldm_state_dict(pipe)
    if path.suffix == ".safetensors":
        save_file(tensors, str(path))
    else:
        torch.save({"state_dict": tensors}, path)
    return path
