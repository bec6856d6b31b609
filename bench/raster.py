"""Rasterizer benchmark: forward + backward of 4 views at 512² for 16 and 64 strokes.

Prints one JSON line per configuration: the fast rasterizer's median milliseconds, the dense
reference's median measured in the same run at the same settings, their ratio, and peak memory
(CUDA: max allocated; CPU: growth of the process's peak resident set, each configuration measured
in a fresh subprocess so one does not hide another).

    python bench/raster.py                   # both configurations, CPU (or --device cuda)
    python bench/raster.py --dense-repeats 0 # skip the (slow) dense reference
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

import torch
from doodle4d.core.geometry.cameras import CameraSettings, canonical_cameras
from doodle4d.core.render.raster import RasterSettings, render

VIEWS = ["front", "left", "right", "back"]


def sketch(num_strokes: int, seed: int = 0) -> torch.Tensor:
    """Strokes about as large as an optimised sketch: starts in a ball of radius 0.3, three
    chained segments of 0.1 m (≈ 140 px long at 512² with the default camera)."""
    gen = torch.Generator().manual_seed(seed)
    start = torch.randn(num_strokes, 3, generator=gen)
    radius = 0.3 * torch.rand(num_strokes, 1, generator=gen) ** (1 / 3)
    start = start / start.norm(dim=-1, keepdim=True) * radius
    steps = torch.randn(num_strokes, 3, 3, generator=gen)
    steps = steps / steps.norm(dim=-1, keepdim=True) * 0.1
    return torch.cat([start[:, None], start[:, None] + steps.cumsum(1)], 1)  # (N, 4, 3)


def peak_bytes(device: torch.device) -> int:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device)
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def time_one(points, cams, settings, dense: bool, repeats: int, warmup: int, device) -> list[float]:
    target = torch.full((len(cams), cams.settings.height, cams.settings.width), 0.5, device=device)
    times = []
    for i in range(warmup + repeats):
        points.grad = None
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        out = render(points, cams, settings, dense=dense)
        ((out.image - target) ** 2).mean().backward()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if i >= warmup:
            times.append((time.perf_counter() - start) * 1e3)
    return times


def run_config(args: argparse.Namespace) -> dict:
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    cams = canonical_cameras(VIEWS, CameraSettings(width=args.size, height=args.size)).to(device)
    settings = RasterSettings()
    points = sketch(args.strokes[0]).to(device).requires_grad_()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    base = 0 if device.type == "cuda" else peak_bytes(device)
    fast = time_one(points, cams, settings, False, args.repeats, args.warmup, device)
    fast_peak = peak_bytes(device) - base
    result = {
        "bench": "raster",
        "device": str(device),
        "threads": torch.get_num_threads(),
        "views": len(VIEWS),
        "size": args.size,
        "strokes": args.strokes[0],
        "line_width": settings.line_width,
        "fast_median_ms": round(statistics.median(fast), 3),
        "fast_min_ms": round(min(fast), 3),
        "fast_repeats": len(fast),
        "fast_peak_mb": round(fast_peak / 2**20, 1),
    }
    if args.dense_repeats > 0:
        dense = time_one(points, cams, settings, True, args.dense_repeats, 0, device)
        result.update(
            dense_median_ms=round(statistics.median(dense), 1),
            dense_repeats=len(dense),
            dense_peak_mb=round((peak_bytes(device) - base) / 2**20, 1),
            speedup=round(statistics.median(dense) / statistics.median(fast), 1),
        )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--strokes", type=int, nargs="+", default=[16, 64])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--dense-repeats", type=int, default=1)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(run_config(args)), flush=True)
        return
    for strokes in args.strokes:
        cmd = [sys.executable, __file__, "--one", "--device", args.device, "--size", str(args.size),
               "--strokes", str(strokes), "--repeats", str(args.repeats), "--warmup", str(args.warmup),
               "--dense-repeats", str(args.dense_repeats), "--threads", str(args.threads)]
        subprocess.run(cmd, check=True)


if __name__ == "__main__":
    main()
