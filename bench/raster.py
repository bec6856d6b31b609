"""Rasterizer benchmark: forward + backward of 4 views at 512² for 16, 32 and 64 strokes.

Prints one JSON line per configuration: the fast rasterizer's median milliseconds and, with
``--baseline``, another version's rasterizer measured in the same process on the same strokes,
their repeats interleaved (alternating which goes first) so that the ratio holds up on a shared
machine; the two images' largest difference and the cosine of the two gradients; whether 20
repeats of the fast path's image and gradient are identical bit for bit; and optionally the dense
reference. Peak memory: CUDA max allocated, or the growth of the process's peak resident set, each
configuration in a fresh subprocess, the fast path's measured before anything else runs.

    python -m bench.raster --baseline HEAD --dense-repeats 0   # this tree against the last commit
    python -m bench.raster --baseline HEAD~1 --threads 1       # after committing, against the one before
    python -m bench.raster --baseline /path/to/raster.py       # any file of core/render/raster.py
    python -m bench.raster                                     # fast vs the dense reference (minutes)
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

import torch

from doodle4d.core.geometry.cameras import CameraSettings, canonical_cameras
from doodle4d.core.render import raster
from doodle4d.core.render.raster import RasterSettings, render

VIEWS = ["front", "left", "right", "back"]
REPOSITORY = Path(__file__).resolve().parent.parent
RASTER_FILE = "core/render/raster.py"
REPEATS_FOR_DETERMINISM = 20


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


# Where the rasterizer lay before the core had rooms, and how its imports read then.
FLAT_RASTER_FILE = "core/render/raster.py"
FLAT_IMPORTS = {
    "from .cameras import": "from ..geometry.cameras import",
    "from .settings import": "from ..config.settings import",
}


def baseline_file(spec: str) -> tuple[Path, str]:
    """A rasterizer file and what it is: ``spec`` is a path, or a git revision whose
    core/render/raster.py (or, before the core had rooms, core/render/raster.py with its imports read
    as they are now) is written to a temporary file."""
    if Path(spec).is_file():
        return Path(spec).resolve(), str(Path(spec).resolve())
    commit = git("rev-parse", spec).strip()
    path = Path(tempfile.mkdtemp(prefix="raster-baseline-")) / "raster.py"
    files = git("ls-tree", "-r", "--name-only", commit, "core").split()
    if RASTER_FILE in files:
        text = git("show", f"{commit}:{RASTER_FILE}")
    else:
        text = git("show", f"{commit}:{FLAT_RASTER_FILE}")
        for old, new in FLAT_IMPORTS.items():
            text = text.replace(old, new)
    path.write_text(text, encoding="utf-8")
    return path, f"{spec} ({commit[:10]})"


def git(*args: str) -> str:
    done = subprocess.run(["git", "-C", str(REPOSITORY), *args], check=True, capture_output=True, text=True)
    return done.stdout


def load_baseline(path: Path) -> ModuleType:
    """The file as a module inside the package, so that its relative imports resolve."""
    spec = importlib.util.spec_from_file_location("doodle4d.core.render.raster.render.raster_baseline", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up while they are made
    spec.loader.exec_module(module)
    return module


def peak_bytes(device: torch.device) -> int:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device)
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def step(render_fn, points, cams, settings, target, device, dense=False) -> tuple[float, torch.Tensor]:
    """One forward + backward: its milliseconds and the image."""
    points.grad = None
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    out = render_fn(points, cams, settings, dense=dense)
    ((out.image - target) ** 2).mean().backward()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - start) * 1e3, out.image.detach()


def summary(name: str, times: list[float]) -> dict:
    return {f"{name}_median_ms": round(statistics.median(times), 3), f"{name}_min_ms": round(min(times), 3)}


def run_config(args: argparse.Namespace) -> dict:
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    cams = canonical_cameras(VIEWS, CameraSettings(width=args.size, height=args.size)).to(device)
    settings = RasterSettings()
    points = sketch(args.strokes[0]).to(device).requires_grad_()
    target = torch.full((len(cams), args.size, args.size), 0.5, device=device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    base = 0 if device.type == "cuda" else peak_bytes(device)
    inputs = (points, cams, settings, target, device)
    for _ in range(args.warmup):
        step(render, *inputs)
    result = {
        "bench": "raster",
        "device": str(device),
        "threads": torch.get_num_threads(),
        "views": len(VIEWS),
        "size": args.size,
        "strokes": args.strokes[0],
        "line_width": settings.line_width,
        "fast_peak_mb": round((peak_bytes(device) - base) / 2**20, 1),
        "load_average_start": round(os.getloadavg()[0], 2),
    }
    images, grads = [], []
    for _ in range(REPEATS_FOR_DETERMINISM):
        images.append(step(render, *inputs)[1])
        grads.append(points.grad.clone())
    result["deterministic_repeats"] = REPEATS_FOR_DETERMINISM
    result["bitwise_identical"] = all(
        torch.equal(i, images[0]) and torch.equal(g, grads[0]) for i, g in zip(images, grads, strict=True)
    )
    if args.baseline:
        result.update(compare_with_baseline(args, inputs, images[0], grads[0]))
    else:
        fast = [step(render, *inputs)[0] for _ in range(args.repeats)]
        result.update(summary("fast", fast), fast_repeats=len(fast))
    if args.dense_repeats > 0:
        dense = [step(render, *inputs, dense=True)[0] for _ in range(args.dense_repeats)]
        result.update(
            dense_median_ms=round(statistics.median(dense), 1),
            dense_repeats=len(dense),
            dense_peak_mb=round((peak_bytes(device) - base) / 2**20, 1),
            speedup=round(statistics.median(dense) / result["fast_median_ms"], 1),
        )
    result["load_average_end"] = round(os.getloadavg()[0], 2)
    return result


def compare_with_baseline(args: argparse.Namespace, inputs: tuple, image, grad) -> dict:
    """Interleaved timings of this tree's rasterizer and the baseline's, and how far apart their
    images and gradients are."""
    old = load_baseline(Path(args.baseline_path))
    points, cams, settings = inputs[:3]
    for _ in range(args.warmup):
        step(old.render, *inputs)
    old_image = step(old.render, *inputs)[1]
    old_grad = points.grad.clone()
    fast, slow = [], []
    for i in range(args.repeats):
        pair = [(render, fast), (old.render, slow)]
        for render_fn, times in pair if i % 2 == 0 else pair[::-1]:
            times.append(step(render_fn, *inputs)[0])
    cosine = torch.nn.functional.cosine_similarity(grad.double().flatten(), old_grad.double().flatten(), 0)
    return {
        **summary("fast", fast),
        "fast_repeats": len(fast),
        "baseline": args.baseline,
        **summary("baseline", slow),
        "speedup_vs_baseline": round(statistics.median(slow) / statistics.median(fast), 2),
        "speedup_vs_baseline_paired": round(statistics.median(map(float.__truediv__, slow, fast)), 2),
        "image_max_abs_diff": float((image - old_image).abs().max()),
        "grad_cosine": round(float(cosine), 8),
        "grad_max_abs_diff": float((grad - old_grad).abs().max()),
        "samples": raster_samples(points, cams, settings),
    }


def raster_samples(points, cams, settings) -> int:
    """Curve samples over all views: the work the rasterizer splats."""
    with torch.no_grad():
        pixels = cams.project(points)[0].reshape(-1, points.shape[0], 4, 2)
        samples = raster.sample_curves(pixels, settings.sigma(cams.settings.height), settings)
    return samples.position.shape[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--strokes", type=int, nargs="+", default=[16, 32, 64])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--dense-repeats", type=int, default=1)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--baseline", default="", help="a git revision or a raster.py file to compare with")
    parser.add_argument("--baseline-path", default="", help=argparse.SUPPRESS)
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(run_config(args)), flush=True)
        return
    baseline = []
    if args.baseline:
        path, label = baseline_file(args.baseline)
        baseline = ["--baseline", label, "--baseline-path", str(path)]
    for strokes in args.strokes:
        cmd = [
            sys.executable,
            __file__,
            "--one",
            "--device",
            args.device,
            "--size",
            str(args.size),
            "--strokes",
            str(strokes),
            "--repeats",
            str(args.repeats),
            "--warmup",
            str(args.warmup),
            "--dense-repeats",
            str(args.dense_repeats),
            "--threads",
            str(args.threads),
            *baseline,
        ]
        subprocess.run(cmd, check=True)


if __name__ == "__main__":
    main()
