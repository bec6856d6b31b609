"""Seconds per Stage I iteration, split into render, VAE encode, UNet, backward and optimizer step.

    python bench/stage1_speed.py                         # the tests' tiny SD, built on the fly
    python bench/stage1_speed.py --model PATH_OR_ID      # any SD model the guidance loads

The iteration is the one ``core.stage1.run_stage1`` runs (same calls, same order), timed piece by
piece, with the backward split at the images: "own code" is the rasterizer forward and backward,
the geometric loss and the Adam step; the networks are the VAE encoder (forward and backward) and
the UNet. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from core.cameras import CameraSettings, canonical_cameras  # noqa: E402
from core.guidance.sd import SDSettings, StableDiffusionGuidance  # noqa: E402
from core.initialization import InitSettings, random_strokes  # noqa: E402
from core.raster import RasterSettings, render  # noqa: E402
from core.stage1 import geometric_loss  # noqa: E402

# The tiny model runs with the CPU knobs off and in fp32, as when these figures were first taken:
# bf16, channels-last, slicing and checkpointing pay off at real size (bench/stage_speed.py), but
# on a model this small they only add overhead and would hide the share of the project's own code.
PLAIN = dict(dtype="fp32", channels_last=False, enable_vae_slicing=False, gradient_checkpointing=False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="", help="SD reference; default: build the tiny test model")
    parser.add_argument("--resolution", type=int, default=0, help="SDS resolution (default: 64 tiny, 512)")
    parser.add_argument("--render-size", type=int, default=512)
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--device", default="cpu")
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
    camera = CameraSettings(width=args.render_size, height=args.render_size)
    cameras = canonical_cameras(["front", "left", "right", "back"], camera).to(device)
    points = random_strokes(InitSettings(), 0).to(device).requires_grad_()
    optimizer = torch.optim.Adam([points], lr=1.5e-3)
    generator = torch.Generator().manual_seed(0)
    names = ("render", "encode", "unet", "vae_backward", "render_backward", "step", "total")
    parts: dict[str, list[float]] = {k: [] for k in names}

    def tick() -> float:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter()

    total = args.warmup + args.iterations
    for i in range(total):
        t0 = tick()
        images = render(points, cameras, RasterSettings()).rgb()
        t1 = tick()
        latents = guidance.encode_images(images)
        t2 = tick()
        t, noise = guidance.draw(latents.shape, i, total, generator)
        sds = guidance.sds_loss(latents, t, noise, cameras.names)
        t3 = tick()
        optimizer.zero_grad(set_to_none=True)
        (image_grad,) = torch.autograd.grad(sds, images)  # through the VAE encoder
        t4 = tick()
        images.backward(image_grad)  # through the rasterizer to the control points
        (0.1 * geometric_loss(points)).backward()
        t5 = tick()
        optimizer.step()
        t6 = tick()
        if i >= args.warmup:
            spans = (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5, t6 - t0)
            for key, value in zip(parts, spans, strict=True):
                parts[key].append(value)
    median = {k: statistics.median(v) for k, v in parts.items()}
    own = median["render"] + median["render_backward"] + median["step"]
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
