"""Train the toy priors from scratch on the product's own drawings (:mod:`bench.toy_data`), with a
fixed seed, and save them in diffusers' folder layout where the model name ``toy`` finds them.

Both priors are the classes the product loads for Stable Diffusion and ModelScope, at toy sizes:

- a CLIP BPE tokenizer whose merges spell the closed world's words (every other word still
  tokenises, letter by letter) and a 2-layer CLIPTextModel;
- an AutoencoderKL (factor 8: 64 px → 4 × 8 × 8 latents), trained first as an autoencoder, then
  given Stable Diffusion's latent scale (raw latents of std 5.5, ``scaling_factor`` 0.18215:
  :func:`as_stable_diffusion`), so the scaled latents the UNets learn have unit variance;
- the image prior: a UNet2DConditionModel on those latents, trained with the text encoder by
  ε-prediction under Stable Diffusion's scaled-linear schedule, the caption dropped (the empty
  prompt, the product's negative prompt) one time in ten for classifier-free guidance;
- the video prior: a UNet3DConditionModel on 8-frame clips whose strokes are coloured by depth
  (:mod:`bench.toy_data`), with an AutoencoderKL of its own trained on their frames (colour, which
  the image prior's grey one cannot carry) and given the same latent scale, trained the same way
  but with its text encoder frozen at its initialisation, as ModelScope's is frozen: trained
  jointly, the encoder let the states of "turning left" and "turning right" fall 3.2 % apart (the
  clips taught it nothing about them before the UNet could use them), where frozen they stay 17 %
  apart and the UNet learns what tells the two turns apart.

Then two recognisers (small CNNs, :mod:`bench.toy_recognizer`) are trained on renders of
sketches the priors never saw (other mesh-path seeds) and scored on a third set: which object a
view shows, and (for the five meshes, whose front and back differ) which view it is.

    .venv/bin/python -m bench.train_toy --out core/models/toy          # the shipped priors
    .venv/bin/python -m bench.train_toy --quick --out /tmp/toy-quick   # a minute, for the test

It writes ``OUT/image``, ``OUT/video``, ``OUT/recognizer.safetensors``, ``OUT/views.safetensors``,
``OUT/toy.json`` (the objects and the meshes they were drawn from, the motions and their
definitions, the training record) and ``OUT/training.png`` (the loss curves), and prints one JSON
line per stage.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import diffusers
import numpy as np
import torch
import torch.nn.functional as F
from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel, UNet3DConditionModel
from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

from bench import toy_data
from bench.toy_recognizer import Recognizer

MAX_TOKENS = 16
TEXT_HIDDEN = 64
DROP_CAPTION = 0.1
SCHEDULE = {
    "num_train_timesteps": 1000,
    "beta_start": 0.00085,
    "beta_end": 0.012,
    "beta_schedule": "scaled_linear",
    "prediction_type": "epsilon",
    "clip_sample": False,
}
WORDS = (
    "a an the of view front back left right top side and is up down turning jumping swaying "
    "spinning moving dancing sketch drawing"
).split()


@dataclass(frozen=True)
class Budget:
    """How long one stage trains: optimiser steps, and examples a step."""

    steps: int
    batch: int


# The full run's and ``--quick``'s, by stage (the recogniser's batch is its own, 64).
FULL = {
    "vae": Budget(700, 16),
    "video-vae": Budget(700, 16),
    "image": Budget(2400, 48),
    "video": Budget(3000, 8),
    "recognizer": Budget(600, 64),
}
QUICK = {
    "vae": Budget(6, 4),
    "video-vae": Budget(6, 4),
    "image": Budget(6, 4),
    "video": Budget(4, 2),
    "recognizer": Budget(6, 64),
}


# ------------------------------------------------------------------------------ the models


def _bytes_to_unicode() -> list[str]:
    """GPT-2 / CLIP's byte → printable-character table, so every byte has a vocabulary entry."""
    printable = [
        *range(ord("!"), ord("~") + 1),
        *range(ord("¡"), ord("¬") + 1),
        *range(ord("®"), ord("ÿ") + 1),
    ]
    codes, extra = printable[:], 0
    for byte in range(256):
        if byte not in printable:
            codes.append(256 + extra)
            extra += 1
    return [chr(c) for c in codes]


def write_tokenizer(folder: Path, words: list[str], max_tokens: int = MAX_TOKENS) -> CLIPTokenizer:
    """A CLIP BPE tokenizer folder like a real SD ``tokenizer/`` (``vocab.json`` / ``merges.txt``):
    every byte-level character with and without the end-of-word marker, so any prompt tokenises,
    and merges that build each of ``words`` (in their order) into one token."""
    folder.mkdir(parents=True, exist_ok=True)
    chars = _bytes_to_unicode()
    tokens = [*chars, *(c + "</w>" for c in chars)]
    merges: list[str] = []
    known = set(tokens)
    for word in dict.fromkeys(words):
        pieces = [*word[:-1], word[-1] + "</w>"]
        left = pieces[0]
        for piece in pieces[1:]:
            merged = left + piece
            if f"{left} {piece}" not in merges:
                merges.append(f"{left} {piece}")
            if merged not in known:
                known.add(merged)
                tokens.append(merged)
            left = merged
    tokens += ["<|startoftext|>", "<|endoftext|>"]
    (folder / "vocab.json").write_text(json.dumps({tok: i for i, tok in enumerate(tokens)}))
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n")
    (folder / "tokenizer_config.json").write_text(
        json.dumps({"tokenizer_class": "CLIPTokenizer", "model_max_length": max_tokens})
    )
    return CLIPTokenizer.from_pretrained(folder)


def text_encoder(
    tokenizer: CLIPTokenizer, hidden: int = TEXT_HIDDEN, intermediate: int = 128
) -> CLIPTextModel:
    """A 2-layer, 4-head CLIPTextModel for ``tokenizer`` (its length and special tokens)."""
    return CLIPTextModel(
        CLIPTextConfig(
            vocab_size=len(tokenizer),
            hidden_size=hidden,
            intermediate_size=intermediate,
            num_attention_heads=4,
            num_hidden_layers=2,
            max_position_embeddings=tokenizer.model_max_length,
            projection_dim=hidden,
            bos_token_id=tokenizer.bos_token_id,
            eos_token_id=tokenizer.eos_token_id,
            pad_token_id=tokenizer.pad_token_id,
        )
    )


def autoencoder(
    widths: tuple[int, ...] = (8, 16, 32, 32), groups: int = 8, size: int = toy_data.SIZE
) -> AutoencoderKL:
    """Stable Diffusion's AutoencoderKL kind at toy widths: factor 8, 4 latent channels, one layer
    per block (the tests' tiny SD takes it narrower)."""
    return AutoencoderKL(
        in_channels=3,
        out_channels=3,
        latent_channels=4,
        block_out_channels=widths,
        down_block_types=("DownEncoderBlock2D",) * len(widths),
        up_block_types=("UpDecoderBlock2D",) * len(widths),
        layers_per_block=1,
        norm_num_groups=groups,
        sample_size=size,
    )


# What the two UNets share: 8 × 8 latents of 4 channels, one layer per block.
UNET_LATENTS = {"sample_size": toy_data.SIZE // 8, "in_channels": 4, "out_channels": 4, "layers_per_block": 1}


def image_unet() -> UNet2DConditionModel:
    return UNet2DConditionModel(
        **UNET_LATENTS,
        block_out_channels=(48, 96),
        down_block_types=("CrossAttnDownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
        cross_attention_dim=TEXT_HIDDEN,
        attention_head_dim=8,
        norm_num_groups=16,
    )


def video_unet(cross_attention_dim: int = TEXT_HIDDEN, norm_num_groups: int = 16) -> UNet3DConditionModel:
    """A ModelScope-style UNet3DConditionModel on (B, 4, F, 8, 8) latents, widths (32, 64), one
    layer per block, 4 attention heads (the tests' tiny video model is this one, narrower text)."""
    return UNet3DConditionModel(
        **UNET_LATENTS,
        block_out_channels=(32, 64),
        down_block_types=("CrossAttnDownBlock3D", "DownBlock3D"),
        up_block_types=("UpBlock3D", "CrossAttnUpBlock3D"),
        cross_attention_dim=cross_attention_dim,
        attention_head_dim=4,  # diffusers' naming: for UNet3D, the number of heads
        norm_num_groups=norm_num_groups,
    )


# ------------------------------------------------------------------------------ training


def as_rgb(images: torch.Tensor) -> torch.Tensor:
    """uint8 (B, S, S) grey or (B, 3, S, S) colour → float (B, 3, S, S) in [-1, 1], as the product
    hands images to a VAE."""
    x = images.float().div(255)
    if x.dim() == 3:
        x = x.unsqueeze(1).expand(-1, 3, -1, -1)
    return 2 * x - 1


def fit(optimiser, loss_of, steps: int, stage: str, log, *, clip=None, schedule=None) -> list[float]:
    """``steps`` optimiser steps on ``loss_of(step)``; the gradient norm of ``clip`` (parameters)
    held to 1 and ``schedule`` stepped where given; logs the mean loss every 100 steps and at the
    last. Returns every step's loss."""
    losses = []
    for step in range(steps):
        loss = loss_of(step)
        optimiser.zero_grad()
        loss.backward()
        if clip is not None:
            torch.nn.utils.clip_grad_norm_(clip, 1.0)
        optimiser.step()
        if schedule is not None:
            schedule.step()
        losses.append(float(loss.detach()))
        if step % 100 == 0 or step == steps - 1:
            log({"stage": stage, "step": step, "loss": float(np.mean(losses[-100:]))})
    return losses


def opponent(x: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) → (B, 2, H, W): the two colour-opponent channels, red − blue and red + blue −
    2 green (zero for grey, whatever its darkness)."""
    return torch.stack([x[:, 0] - x[:, 2], x[:, 0] + x[:, 2] - 2 * x[:, 1]], 1)


def train_vae(
    images: torch.Tensor, budget: Budget, log, stage: str = "vae", colour_weight: float = 0.0
) -> tuple[AutoencoderKL, list[float]]:
    """The autoencoder on ``images`` (grey or colour uint8): L1 + MSE reconstruction, ``colour_weight``
    times the MSE of the colour-opponent channels (:func:`opponent`: the colour a thin stroke's few
    pixels carry would otherwise be lost to its darkness), and a small KL term."""
    vae = autoencoder()
    optimiser = torch.optim.AdamW(vae.parameters(), lr=2e-3)

    def loss_of(step: int) -> torch.Tensor:
        batch = as_rgb(images[torch.randint(len(images), (budget.batch,))])
        posterior = vae.encode(batch).latent_dist
        recon = vae.decode(posterior.sample()).sample
        loss = F.mse_loss(recon, batch) + 0.5 * (recon - batch).abs().mean() + 1e-6 * posterior.kl().mean()
        if colour_weight:
            loss = loss + colour_weight * F.mse_loss(opponent(recon), opponent(batch))
        return loss

    losses = fit(optimiser, loss_of, budget.steps, stage, log)
    vae.eval().requires_grad_(False)
    return vae, losses


# The video autoencoder's weight on colour (:func:`train_vae`): with none (strokes twice the product's
# width), its reconstructions' red − blue erred by 79 % of the strokes' own on their pixels; with 3
# (and strokes four times as wide), by 47 %.
VIDEO_VAE_COLOUR = 3.0
SD_SCALING_FACTOR = 0.18215


@torch.no_grad()
def as_stable_diffusion(vae: AutoencoderKL, std: float) -> None:
    """Give the autoencoder Stable Diffusion's latent scale without changing what it does: its
    raw latents (posterior means of std ``std``) are stretched by c = 1 / (0.18215 · std) in the
    encoder's last layer (the means' half of ``quant_conv``; the log-variances shift by 2 ln c) and
    shrunk back in the decoder's first (``post_quant_conv``'s inputs), and ``scaling_factor``
    becomes 0.18215. The UNets then see the same s · E(x) as before, and a run that forgets the
    factor meets latents 5.5 times too large, as it would with Stable Diffusion's VAE."""
    c = 1.0 / (SD_SCALING_FACTOR * std)
    channels = vae.config.latent_channels
    vae.quant_conv.weight[:channels] *= c
    vae.quant_conv.bias[:channels] *= c
    vae.quant_conv.bias[channels:] += 2 * math.log(c)
    vae.post_quant_conv.weight /= c
    vae.register_to_config(scaling_factor=SD_SCALING_FACTOR)


@torch.no_grad()
def encode(vae: AutoencoderKL, grey: torch.Tensor, chunk: int = 256) -> torch.Tensor:
    """Posterior means of uint8 (B, S, S) or (B, 3, S, S) images, unscaled: (B, 4, S/8, S/8)."""
    return torch.cat([vae.encode(as_rgb(part)).latent_dist.mean for part in grey.split(chunk)])


def tokens(tokenizer: CLIPTokenizer, captions: list[str]) -> torch.Tensor:
    return tokenizer(
        captions, padding="max_length", max_length=MAX_TOKENS, truncation=True, return_tensors="pt"
    ).input_ids


def diffusion_step(unet, text_model, scheduler, latents, ids, empty_ids, generator) -> torch.Tensor:
    """One ε-prediction loss on ``latents`` (B, 4, ...) captioned by ``ids`` (B, L), each caption
    replaced by the empty prompt with probability :data:`DROP_CAPTION`."""
    b = latents.shape[0]
    drop = torch.rand(b, generator=generator) < DROP_CAPTION
    ids = torch.where(drop[:, None], empty_ids.expand(b, -1), ids)
    states = text_model(ids)[0]
    t = torch.randint(0, scheduler.config.num_train_timesteps, (b,), generator=generator)
    noise = torch.randn(latents.shape, generator=generator)
    noisy = scheduler.add_noise(latents, noise, t)
    return F.mse_loss(unet(noisy, t, encoder_hidden_states=states).sample, noise)


def train_prior(
    unet, text_model, latents, ids, steps, batch, lr, empty_ids, stage, log, generator, train_text=True
):
    """``unet`` (and ``text_model`` with ``train_text``; else it stays as it is) by
    :func:`diffusion_step`, AdamW with a warm-up and a cosine decay."""
    scheduler = DDPMScheduler(**SCHEDULE)
    text_model.requires_grad_(train_text)
    trained = [*unet.parameters(), *(text_model.parameters() if train_text else ())]
    optimiser = torch.optim.AdamW(trained, lr=lr, weight_decay=1e-4)
    warm = max(1, steps // 20)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda s: min(1.0, (s + 1) / warm) * 0.5 * (1 + math.cos(math.pi * min(s / steps, 1.0)))
    )

    def loss_of(step: int) -> torch.Tensor:
        pick = torch.randint(len(latents), (batch,), generator=generator)
        return diffusion_step(unet, text_model, scheduler, latents[pick], ids[pick], empty_ids, generator)

    losses = fit(optimiser, loss_of, steps, stage, log, clip=list(unet.parameters()), schedule=schedule)
    unet.eval().requires_grad_(False)
    text_model.eval().requires_grad_(False)
    return losses


def shifted(grey: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Random shifts of up to 4 px and scales of ±10 %: what an optimised sketch varies by."""
    b = grey.shape[0]
    scale = 1 + (torch.rand(b, generator=generator) - 0.5) * 0.2
    shift = (torch.rand(b, 2, generator=generator) - 0.5) * 0.25
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0] = theta[:, 1, 1] = scale
    theta[:, :, 2] = shift
    grid = F.affine_grid(theta, (b, 1, *grey.shape[-2:]), align_corners=False)
    x = F.grid_sample(1.0 - grey.unsqueeze(1), grid, align_corners=False, padding_mode="zeros")
    return 1.0 - x.squeeze(1)


def train_recognizer(
    held: dict, budget: Budget, generator: torch.Generator, log, of: str = "objects"
) -> tuple[Recognizer, dict, list[float]]:
    """Which of ``held``'s objects a view shows (``of="objects"``), or which view it is
    (``of="views"``, on the objects of :data:`toy_data.SHARED` alone: a cube's front and back
    look the same, a teapot's are mirror images). Trained on every seed of ``held`` but its last,
    scored on that last one."""
    per_sketch = len(held["images"]) // len(held["sketches"])
    seeds = torch.tensor([s["seed"] for s in held["sketches"]]).repeat_interleave(per_sketch)
    labels = held["image_objects"] if of == "objects" else held["image_views"]
    keep = torch.ones(len(labels), dtype=torch.bool)
    shared = [held["objects"].index(name) for name in toy_data.SHARED if name in held["objects"]]
    if of == "views" and shared:  # (--quick draws two shapes only: it learns their views)
        keep = torch.isin(held["image_objects"], torch.tensor(shared))
    images, labels, seeds = held["images"][keep].float() / 255, labels[keep], seeds[keep]
    test = seeds == seeds.max()
    train_x, train_y, test_x, test_y = images[~test], labels[~test], images[test], labels[test]
    model = Recognizer(len(held[of]))
    optimiser = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-3)

    def loss_of(step: int) -> torch.Tensor:
        pick = torch.randint(len(train_x), (budget.batch,), generator=generator)
        return F.cross_entropy(model(shifted(train_x[pick], generator)), train_y[pick])

    stage = "recognizer" if of == "objects" else "view recognizer"
    losses = fit(optimiser, loss_of, budget.steps, stage, log)
    predicted = model.predict(test_x)
    views = held["image_views"][keep][test]
    accuracy = {
        "held_out_accuracy": float((predicted == test_y).float().mean()),
        "held_out_views": int(test.sum()),
        "per_view": {
            name: float((predicted[views == i] == test_y[views == i]).float().mean())
            for i, name in enumerate(held["views"])
            if (views == i).any()
        },
    }
    log({"stage": stage, **accuracy})
    return model, accuracy, losses


def image_captions(data: dict) -> list[str]:
    names, views = data["objects"], data["views"]
    return [
        toy_data.VIEW_PROMPT.format(view=views[v], name=names[o])
        for o, v in zip(data["image_objects"].tolist(), data["image_views"].tolist(), strict=True)
    ]


def clip_captions(data: dict, generator: torch.Generator) -> list[str]:
    """ "a teapot turning left"; one in five only the motion, "turning left"."""
    names, motions = data["objects"], data["motions"]
    short = torch.rand(len(data["clip_objects"]), generator=generator) < 0.2
    return [
        motions[m] if s else toy_data.MOTION_PROMPT.format(name=names[o], motion=motions[m])
        for o, m, s in zip(
            data["clip_objects"].tolist(), data["clip_motions"].tolist(), short.tolist(), strict=True
        )
    ]


# ------------------------------------------------------------------------------ saving


def save_common(folder: Path, vae: AutoencoderKL, text_model: CLIPTextModel, tokenizer_dir: Path) -> None:
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    vae.save_pretrained(folder / "vae")
    text_model.save_pretrained(folder / "text_encoder")
    shutil.copytree(tokenizer_dir, folder / "tokenizer")
    DDPMScheduler(**SCHEDULE).save_pretrained(folder / "scheduler")


def model_index(folder: Path, pipeline: str, unet_class: str) -> None:
    index = {
        "_class_name": pipeline,
        "_diffusers_version": diffusers.__version__,
        "scheduler": ["diffusers", "DDPMScheduler"],
        "text_encoder": ["transformers", "CLIPTextModel"],
        "tokenizer": ["transformers", "CLIPTokenizer"],
        "unet": ["diffusers", unet_class],
        "vae": ["diffusers", "AutoencoderKL"],
    }
    if pipeline == "StableDiffusionPipeline":
        index |= {
            "safety_checker": [None, None],
            "feature_extractor": [None, None],
            "requires_safety_checker": False,
        }
    (folder / "model_index.json").write_text(json.dumps(index, indent=2) + "\n")


def plot_losses(curves: dict[str, list[float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(curves), figsize=(4 * len(curves), 3))
    for ax, (name, values) in zip(np.atleast_1d(axes), curves.items(), strict=True):
        values = np.asarray(values)
        window = max(1, len(values) // 50)
        smooth = np.convolve(values, np.ones(window) / window, mode="valid")
        ax.plot(values, alpha=0.25)
        ax.plot(np.arange(len(smooth)) + window // 2, smooth)
        ax.set_title(name)
        ax.set_xlabel("step")
        ax.set_yscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ------------------------------------------------------------------------------ the run


def parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m bench.train_toy", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for image/, video/, toy.json")
    parser.add_argument(
        "--data",
        type=Path,
        help="where the drawings are kept (default OUT/../toy-data, or a temporary folder with --quick)",
    )
    parser.add_argument(
        "--quick", action="store_true", help="two objects, a few steps: checks the script runs"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument(
        "--stages",
        default="data,vae,image,video-vae,video,recognizer,views",
        help="which stages to run; later ones load earlier ones' results from OUT",
    )
    return parser.parse_args(argv)


def drawings(args: argparse.Namespace, data_dir: Path, log) -> tuple[dict, dict]:
    """The priors' drawings and the recogniser's (other seeds), made once and kept in ``data_dir``."""
    if args.quick:
        objects = ("cube", "cone")
        train = toy_data.build(data_dir, range(0, 1), (6,), 1, iterations=5, objects=objects, log=log)
        held = toy_data.build(
            data_dir, range(3, 5), (6,), 1, iterations=5, objects=objects, save_as="recognizer", log=log
        )
        return train, held
    if not (data_dir / "data.pt").exists():
        toy_data.build(data_dir, range(0, 3), (12, 16, 24), 6, log=log)
    if not (data_dir / "recognizer.pt").exists():
        toy_data.build(data_dir, range(3, 6), (16,), 4, save_as="recognizer", log=log)
    return (
        torch.load(data_dir / "data.pt", weights_only=False),
        torch.load(data_dir / "recognizer.pt", weights_only=False),
    )


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    budget = QUICK if args.quick else FULL
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    data_dir = args.data or (out / "data" if args.quick else out.parent / "toy-data")
    stages = set(args.stages.split(","))
    start = time.perf_counter()
    record = {"seed": args.seed, "budget": {stage: b.__dict__ for stage, b in budget.items()}, "seconds": {}}

    def log(event) -> None:
        if isinstance(event, str):
            event = {"stage": "data", "note": event}
        print(json.dumps({**event, "elapsed": round(time.perf_counter() - start, 1)}), flush=True)

    torch.manual_seed(args.seed)
    generator = torch.Generator().manual_seed(args.seed)
    train, held = drawings(args, data_dir, log)
    words = sorted({*WORDS, *train["objects"], *(w for m in train["motions"] for w in m.split())})
    tokenizer = write_tokenizer(data_dir / "tokenizer", words)
    empty = tokens(tokenizer, [""])
    curves = {}
    for path in data_dir.glob("curves-*.json"):  # the stages run earlier, maybe by another process
        curves.update(json.loads(path.read_text()))

    if "vae" in stages:
        vae, curves["vae"] = train_vae(train["images"], budget["vae"], log)
        as_stable_diffusion(vae, float(encode(vae, train["images"]).std()))
        vae.save_pretrained(data_dir / "vae")
    vae = AutoencoderKL.from_pretrained(data_dir / "vae")
    scale = vae.config.scaling_factor
    record["scaling_factor"] = scale

    def prior(kind: str, unet, latents, ids, pipeline: str, autoencoder, train_text: bool, rng) -> None:
        """Train ``unet`` with a new text encoder (trained with it, or frozen as it starts) on
        ``latents`` captioned by ``ids``, drawing from ``rng``; save OUT/KIND with ``autoencoder``."""
        text_model = text_encoder(tokenizer)
        steps, batch = budget[kind].steps, budget[kind].batch
        curves[kind] = train_prior(
            unet, text_model, latents, ids, steps, batch, 1e-3, empty, kind, log, rng, train_text
        )
        save_common(out / kind, autoencoder, text_model, data_dir / "tokenizer")
        unet.save_pretrained(out / kind / "unet")
        model_index(out / kind, pipeline, type(unet).__name__)

    if "image" in stages:
        latents = encode(vae, train["images"]) * scale
        prior(
            "image",
            image_unet(),
            latents,
            tokens(tokenizer, image_captions(train)),
            "StableDiffusionPipeline",
            vae,
            True,
            generator,
        )
    clips = train["clips"]  # (C, 2, K, 3, S, S): each view's clip is one training video
    c, v, k = clips.shape[:3]
    if "video-vae" in stages:  # on every frame of every clip (colour: the image VAE is grey)
        torch.manual_seed(args.seed)  # each video stage is seeded on its own: it can run alone
        frame_set = clips.reshape(-1, *clips.shape[-3:])
        video_vae, curves["video-vae"] = train_vae(
            frame_set, budget["video-vae"], log, "video-vae", colour_weight=VIDEO_VAE_COLOUR
        )
        as_stable_diffusion(video_vae, float(encode(video_vae, frame_set[::4]).std()))
        video_vae.save_pretrained(data_dir / "video-vae")
    if "video" in stages:
        torch.manual_seed(args.seed)
        video_generator = torch.Generator().manual_seed(args.seed)
        video_vae = AutoencoderKL.from_pretrained(data_dir / "video-vae")
        frames = encode(video_vae, clips.reshape(-1, *clips.shape[-3:])) * scale  # (C·2·K, 4, h, w)
        videos = (
            frames.reshape(c * v, k, *frames.shape[1:]).permute(0, 2, 1, 3, 4).contiguous()
        )  # (C·2, 4, K, h, w)
        ids = tokens(tokenizer, clip_captions(train, video_generator)).repeat_interleave(v, dim=0)
        prior("video", video_unet(), videos, ids, "TextToVideoSDPipeline", video_vae, False, video_generator)

    if "recognizer" in stages:
        recogniser, accuracy, curves["recognizer"] = train_recognizer(
            held, budget["recognizer"], generator, log
        )
        recogniser.save(out / "recognizer.safetensors")
        record["recognizer"] = accuracy
    if "views" in stages:  # seeded on its own, so it can be trained again without the rest
        torch.manual_seed(args.seed)
        views, accuracy, curves["views"] = train_recognizer(
            held, budget["recognizer"], torch.Generator().manual_seed(args.seed), log, of="views"
        )
        views.save(out / "views.safetensors")
        record["view_recognizer"] = accuracy

    for stage in stages & set(curves):
        (data_dir / f"curves-{stage}.json").write_text(json.dumps({stage: curves[stage]}))
    plot_losses(curves, out / "training.png")
    write_world(out, train, record, start)
    log({"stage": "done", "out": str(out)})
    return 0


def write_world(out: Path, train: dict, record: dict, start: float) -> None:
    """``toy.json``: what the priors know, and how they were trained."""
    old = json.loads((out / "toy.json").read_text()) if (out / "toy.json").exists() else {}
    meshes = {name: f"../shared/meshes/{name}.obj" for name in toy_data.SHARED}
    world = {
        "objects": [
            {"name": name, "mesh": meshes.get(name, f"trimesh.creation ({name}, made by bench/toy_data.py)")}
            for name in train["objects"]
        ],
        "motions": [{"name": m.name, "definition": m.definition} for m in toy_data.MOTIONS],
        "views": list(toy_data.IMAGE_VIEWS),
        "image_size": toy_data.SIZE,
        "render_size": toy_data.RENDER,
        "frames": toy_data.FRAMES,
        "view_prompt": "A {view} view of a {object}",
        "motion_prompt": "a {object} {motion}",
        "training": {
            **old.get("training", {}),
            **record,
            "images": len(train["images"]),
            "clips": int(train["clips"].shape[0]),
        },
    }
    world["training"]["seconds"] = {
        **world["training"].get("seconds", {}),
        "last_run": round(time.perf_counter() - start, 1),
    }
    (out / "toy.json").write_text(json.dumps(world, indent=2) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
