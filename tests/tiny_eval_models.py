"""Tiny random CLIP and X-CLIP models (real transformers classes, saved with save_pretrained) for
bench/evaluation.py, and the pieces a tiny LLaVA is built from: the scores mean nothing, the
loaders, processors and formulas are real."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch


def quietly(build: Callable[[Path], Path], folder: Path) -> Path:
    """``build(folder)`` with transformers' warnings off (random weights, unused tokens)."""
    import transformers

    before = transformers.logging.get_verbosity()
    transformers.logging.set_verbosity_error()
    try:
        return build(folder)
    finally:
        transformers.logging.set_verbosity(before)


def clip_tokenizer(folder: Path, max_length: int = 32):
    from transformers import CLIPTokenizer

    from tests.tiny_models import write_tiny_clip_tokenizer  # imports diffusers: only when asked

    write_tiny_clip_tokenizer(folder)
    return CLIPTokenizer.from_pretrained(folder, model_max_length=max_length)


def byte_tokenizer():
    """A byte-level BPE tokenizer without merges (one token per byte) that decodes exactly what it
    encoded, as real VLM tokenizers do (CLIP's inserts spaces: "4.5" comes back as "4 . 5")."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    from bench.train_toy import _bytes_to_unicode

    backend = Tokenizer(models.BPE(vocab={c: i for i, c in enumerate(_bytes_to_unicode())}, merges=[]))
    backend.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    backend.decoder = decoders.ByteLevel()
    return PreTrainedTokenizerFast(
        tokenizer_object=backend,
        bos_token="<s>",
        eos_token="</s>",
        pad_token="</s>",
        additional_special_tokens=["<image>"],
        model_max_length=1024,
    )


def tiny_configs(tokenizer) -> tuple[dict, dict]:
    text = dict(
        vocab_size=len(tokenizer),
        hidden_size=32,
        intermediate_size=37,
        num_hidden_layers=2,
        num_attention_heads=4,
        max_position_embeddings=32,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
        pad_token_id=tokenizer.pad_token_id,
    )
    vision = dict(
        hidden_size=32,
        intermediate_size=37,
        num_hidden_layers=2,
        num_attention_heads=4,
        image_size=32,
        patch_size=8,
    )
    return text, vision


def clip_image_processor():
    from transformers import CLIPImageProcessor

    return CLIPImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32})


def save_tiny_clip(folder: Path) -> Path:
    """A tiny random CLIP in save_pretrained layout."""
    from transformers import CLIPConfig, CLIPModel, CLIPProcessor

    tokenizer = clip_tokenizer(folder / "tok")
    text, vision = tiny_configs(tokenizer)
    torch.manual_seed(0)
    CLIPModel(CLIPConfig(text_config=text, vision_config=vision, projection_dim=16)).save_pretrained(folder)
    CLIPProcessor(image_processor=clip_image_processor(), tokenizer=tokenizer).save_pretrained(folder)
    return folder


def save_tiny_xclip(folder: Path) -> Path:
    """A tiny random X-CLIP of 4 frame positions."""
    from transformers import XCLIPConfig, XCLIPModel, XCLIPProcessor

    tokenizer = clip_tokenizer(folder / "tok")
    text, vision = tiny_configs(tokenizer)
    vision.update(mit_hidden_size=16, mit_intermediate_size=24, mit_num_attention_heads=2, num_frames=4)
    config = XCLIPConfig(
        text_config=text, vision_config=vision, projection_dim=16, prompt_num_attention_heads=2
    )
    torch.manual_seed(1)
    XCLIPModel(config).save_pretrained(folder)
    XCLIPProcessor(image_processor=clip_image_processor(), tokenizer=tokenizer).save_pretrained(folder)
    return folder
