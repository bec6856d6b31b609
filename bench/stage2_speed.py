"""Seconds per Stage II iteration and peak memory, through ``core.optim.stage2.run_stage2`` itself.

    python -m bench.stage2_speed                      # the tests' tiny text-to-video model
    python -m bench.stage2_speed --model PATH_OR_ID   # any ModelScope-layout model

The time per iteration is the median of a real run's iterations (the first ``--warmup`` left out),
each timed through ``run_stage2``'s ``hook`` by ``bench/laps.py`` and split into motion, render,
encode, unet, vae_backward, render_backward, motion_backward and step as ``bench/stage_speed.py``
splits it ("own code": motion, render, the two backwards through them, and Adam). Peak memory:
CUDA max allocated, or on CPU the growth of the process's peak resident set over the run. Prints
one JSON line.
"""

from __future__ import annotations

import json
import resource
import tempfile
import time
from pathlib import Path

import torch

from bench.laps import PLAIN, medians, own_seconds, speed_parser, time_stage2
from doodle4d.core.config.requests import Stage2Settings, VideoSDSettings
from doodle4d.core.config.settings import CameraSettings, InitSettings
from doodle4d.core.geometry.initialization import random_strokes
from doodle4d.core.guidance.video import VideoSDSGuidance


def main() -> None:
    parser = speed_parser(__doc__, "text-to-video reference; default: the tiny test model", 12, 2)
    parser.add_argument("--size", type=int, default=0, help="video size (default: 64 tiny, 256)")
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--sequential-views", action="store_true", help="one view per UNet call")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        model = args.model
        if not model:
            from tests.tiny_video_model import save_tiny_t2v

            model = str(save_tiny_t2v(Path(tmp) / "tiny"))
        size = args.size or (256 if args.model else 64)
        guidance = VideoSDSGuidance(
            VideoSDSettings(  # the frames' own size and count: Stage2Settings' camera and num_frames
                model=model, device=args.device, batch_views=not args.sequential_views,
                **({} if args.model else PLAIN),
            ),
            "a horse galloping",
        )  # fmt: skip
        device = guidance.device
        settings = Stage2Settings(
            iterations=args.warmup + args.iterations,
            num_frames=args.frames,
            camera=CameraSettings(width=size, height=size),
        )
        static = random_strokes(InitSettings(), 0).numpy() * 2.5  # a sketch-sized spread
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        start = time.perf_counter()
        runs = time_stage2(guidance, static, settings, device=device)
        wall = time.perf_counter() - start
        if device.type == "cuda":
            peak_mb = torch.cuda.max_memory_allocated(device) / 2**20
        else:
            peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024
    median = medians(runs[args.warmup :])
    own = own_seconds(median)
    print(
        json.dumps(
            {
                "bench": "stage2_speed",
                "model": args.model or "tiny (tests/tiny_video_model.py)",
                "device": str(device),
                "threads": torch.get_num_threads(),
                "frames": args.frames,
                "size": size,
                "views_batched": not args.sequential_views,
                "seconds_per_iteration": round(median["total"], 4),
                "run_wall_s": round(wall, 2),
                "peak_memory_mb": round(peak_mb, 1),
                **{f"{k}_s": round(v, 5) for k, v in median.items()},
                "own_code_share": round(own / median["total"], 3),
            }
        )
    )


if __name__ == "__main__":
    main()
