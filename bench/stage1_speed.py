"""Seconds per Stage I iteration, split into render, VAE encode, UNet, backward and optimizer step.

    python -m bench.stage1_speed                         # the tests' tiny SD, built on the fly
    python -m bench.stage1_speed --model PATH_OR_ID      # any SD model the guidance loads

The iterations are ``core.optim.stage1.run_stage1``'s own (the 4 views, the top view turned off so every
iteration renders the same 4), timed piece by piece through its ``hook`` by ``bench/laps.py``,
with the backward split at the images: "own code" is the rasterizer forward and backward and the
Adam step; the networks are the VAE encoder (forward and backward) and the UNet. The small
geometric loss falls in ``vae_backward`` (autograd takes its branch first). The first
``--warmup`` iterations are left out. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import torch

from bench.laps import PLAIN, medians, own_seconds, speed_parser, time_stage1
from doodle4d.core.config.requests import SDSettings
from doodle4d.core.config.settings import CameraSettings, Stage1Settings
from doodle4d.core.guidance.sd import StableDiffusionGuidance


def main() -> None:
    parser = speed_parser(__doc__, "SD reference; default: build the tiny test model", 20, 3)
    parser.add_argument("--resolution", type=int, default=0, help="SDS resolution (default: 64 tiny, 512)")
    parser.add_argument("--render-size", type=int, default=512)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        model = args.model
        if not model:
            from tests.tiny_models import save_tiny_sd

            model = str(save_tiny_sd(Path(tmp) / "tiny", "epsilon"))
        resolution = args.resolution or (512 if args.model else 64)
        knobs = {} if args.model else PLAIN
        guidance = StableDiffusionGuidance(
            SDSettings(model=model, resolution=resolution, device=args.device, **knobs),
            "a horse",
        )
        result = measure(guidance, args)
    result.update(
        model=args.model or "tiny (tests/tiny_models.py)",
        sds_resolution=resolution,
        knobs="defaults" if args.model else "fp32, knobs off",
    )
    print(json.dumps(result))


def measure(guidance: StableDiffusionGuidance, args: argparse.Namespace) -> dict:
    device = guidance.device
    settings = Stage1Settings(
        iterations=args.warmup + args.iterations,
        top_view_probability=0.0,
        camera=CameraSettings(width=args.render_size, height=args.render_size),
    )
    runs = time_stage1(guidance, settings, device=device)
    median = medians(runs[args.warmup :])
    own = own_seconds(median)  # render, render_backward, step
    return {
        "bench": "stage1_speed",
        "device": str(device),
        "threads": torch.get_num_threads(),
        "render_size": args.render_size,
        "iterations": args.iterations,
        **{f"{k}_s": round(v, 5) for k, v in median.items()},
        "own_code_share": round(own / median["total"], 3),
    }


if __name__ == "__main__":
    main()
