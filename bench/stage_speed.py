"""Seconds per iteration and peak memory of Stage I and Stage II with real-size (random) models.

    python -m bench.stage_speed --stage 1                 # SD 2.1-base sized SDS, 4 views at 512²
    python -m bench.stage_speed --stage 2 --frames 8      # ModelScope sized video SDS, 2 views
    python -m bench.stage_speed --stage 1 --dtype bf16 --no-sdpa --sequential-views
    python -m bench.stage_speed --stage 1 --dtype bf16 --sweep   # each option changed alone, then the winners
    python -m bench.stage_speed --stage both --sweep --configs tiny --size 64 --frames 2   # the path only
    python -m bench.stage_speed --stage both --dtype bf16 --compare-encoders --iterations 1   # VAE vs TAESD
    python -m bench.stage_speed --device cuda --stage both --sweep \
        --results bench/results/stage_speed_sweep_cuda.jsonl    # the day a GPU is lent

The networks are the real architectures (``bench/real_configs.py``: SD 2.1-base UNet, the SD VAE,
the OpenCLIP ViT-H text encoder, ModelScope's UNet3D, TAESD for ``--encoder tiny``) with RANDOM
weights: no download is needed, and compute and memory depend on the shapes only. They are handed
to the project's own guidance (``StableDiffusionGuidance`` / ``VideoSDSGuidance`` through
``components=``), and the iterations are the product's own: ``core.optim.stage1.run_stage1`` (the 4
views, the top view turned off so every iteration renders the same 4) and ``core.optim.stage2.run_stage2``
(front and side, the motion schedules held where a 1000-step run is at 3/4: global and local
motion both on), timed through their ``hook`` by ``bench/laps.py``, which says where each piece
begins and ends:

    motion          Stage II: the motion field's displacements (MotionField.displacement)
    render          the rasterizer forward (core.render.raster.render)
    encode          the encoder forward (encode_images / encode_frames): the VAE's, or TAESD's
    unet            timestep/noise draw + the CFG UNet call(s) (no gradients)
    vae_backward    the SDS gradient back through the encoder (VAE or TAESD) to the images (+ the small
                    geometric / smoothness loss, which autograd takes first)
    render_backward the images' gradient back through the rasterizer
    motion_backward Stage II: back through the motion field
    step            Adam

``--sequential-views``: Stage II's ``VideoSDSettings.batch_views`` off; in Stage I (whose guidance
always batches the views) the guidance's UNet call is made once per view, the same loss.
``--encoder tiny``: the views are encoded by TAESD (``SDSettings.encoder``), the VAE let go.
``--compile``: ``torch.compile`` of the UNet (the encoders are left as they are).

"own code" is motion + render + render_backward + motion_backward + step; the networks are the
rest. Peak memory: on CUDA ``torch.cuda.max_memory_allocated`` over the iterations; on CPU the
process's resident set, sampled every 50 ms (and ``ru_maxrss``), above what it was once the models
were built. ``--max-rss-gb`` aborts the run (with a JSON line saying so) before it exhausts RAM.
Prints one JSON line per run; ``--sweep`` runs the given combination, then each option of
``--sweep-options`` changed alone (the encoder and ``torch.compile`` among them), then the changes
that helped together, each in a fresh process, and ends with a line naming the fastest combination
it found. ``--compare-encoders`` runs the given combination with the VAE and with TAESD, each in a
fresh process, then a line with their ratios (seconds per iteration and peak memory).
``--results FILE`` appends every line to FILE too (``bench/results/``, which
``bench/estimate_table.py`` turns into the estimate table the product reads).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import torch
from diffusers import (
    AutoencoderKL,
    AutoencoderTiny,
    DDPMScheduler,
    UNet2DConditionModel,
    UNet3DConditionModel,
)
from diffusers.models.attention_processor import AttnProcessor, AttnProcessor2_0
from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

from bench import real_configs as rc
from bench.laps import medians, own_seconds, time_stage1, time_stage2
from doodle4d.core.config.estimate import hardware
from doodle4d.core.config.requests import SDSettings, Stage2Settings, VideoSDSettings
from doodle4d.core.config.settings import ENCODERS, CameraSettings, InitSettings, Schedule, Stage1Settings
from doodle4d.core.geometry.initialization import random_strokes
from doodle4d.core.guidance.sd import StableDiffusionGuidance
from doodle4d.core.guidance.sd_loading import SDComponents
from doodle4d.core.guidance.video import VideoSDComponents, VideoSDSGuidance
from doodle4d.core.models.devices import auto_on_cpu

DTYPES = {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}
STAGE1_VIEWS = ["front", "left", "right", "back"]
PROGRESS = ["build"]  # the last finished piece, for the memory watch's abort message


# ---------------------------------------------------------------- memory


class MemoryWatch:
    """Samples this process's resident set every ``period`` s; ends the process past ``limit_mb``."""

    def __init__(self, limit_mb: float, info: dict, period: float = 0.05) -> None:
        self.limit_mb, self.info, self.period = limit_mb, info, period
        self.peak_mb = self.base_mb = rss_mb()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def reset(self) -> None:
        self.peak_mb = self.base_mb = rss_mb()

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            now = rss_mb()
            self.peak_mb = max(self.peak_mb, now)
            if self.limit_mb and now > self.limit_mb:
                error = f"aborted: resident set {now:.0f} MB > limit, after {PROGRESS[-1]}"
                print(json.dumps({**self.info, "error": error}))
                sys.stdout.flush()
                os._exit(3)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# ---------------------------------------------------------------- models


def build_text_side(folder: Path, device: torch.device, config: dict) -> tuple[CLIPTextModel, CLIPTokenizer]:
    """The text encoder of ``config`` (random) and a tiny-vocabulary tokenizer padding to 77 tokens."""
    from tests.tiny_models import write_tiny_clip_tokenizer

    write_tiny_clip_tokenizer(folder)
    tokenizer = CLIPTokenizer.from_pretrained(folder, model_max_length=rc.TOKENS)
    text_encoder = CLIPTextModel(CLIPTextConfig(**config)).to(device)
    return text_encoder, tokenizer


def build_components(args: argparse.Namespace, folder: Path):
    """Random real-size models of the stage, built directly in the run's dtype, frozen."""
    device, dtype = torch.device(args.device), DTYPES[args.dtype]
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)  # no fp32 copy first: half the peak while building in bf16
    try:
        with torch.no_grad():
            configs = rc.TINY if args.configs == "tiny" else rc.REAL
            text_encoder, tokenizer = build_text_side(folder, device, configs["text"])
            vae = AutoencoderKL(**configs["vae"]).to(device)
            tiny = AutoencoderTiny(**configs["taesd"]).to(device) if args.encoder == "tiny" else None
            if args.stage == 1:
                unet = UNet2DConditionModel(**configs["unet2d"]).to(device)
            else:
                unet = UNet3DConditionModel(**configs["unet3d"]).to(device)
    finally:
        torch.set_default_dtype(previous)
    for module in (unet, vae, text_encoder, tiny):
        if module is not None:
            module.requires_grad_(False).eval()
    processor = AttnProcessor2_0 if args.sdpa else AttnProcessor
    unet.set_attn_processor(processor())
    vae.set_attn_processor(processor())
    scheduler = DDPMScheduler(**rc.SD_SCHEDULER)
    kind = SDComponents if args.stage == 1 else VideoSDComponents
    return kind(
        unet=unet,
        vae=vae,
        text_encoder=text_encoder,
        tokenizer=tokenizer,
        scheduler=scheduler,
        tiny_encoder=tiny,
    )


def build_guidance(args: argparse.Namespace, folder: Path):
    components = build_components(args, folder)
    common = dict(
        device=args.device,
        dtype=args.dtype,
        enable_vae_slicing=args.vae_slicing,
        gradient_checkpointing=args.vae_checkpointing,
        channels_last=args.channels_last,  # the guidance converts the 2D convolutions
        encoder=args.encoder,
    )
    if args.stage == 1:
        settings = SDSettings(model="random SD 2.1-base", resolution=args.size, **common)
        guidance = StableDiffusionGuidance(settings, "a horse", components=components)
    else:  # the frames' own size (render = SDS size) and count (Stage2Settings.num_frames)
        settings = VideoSDSettings(model="random ModelScope", batch_views=not args.sequential_views, **common)
        guidance = VideoSDSGuidance(settings, "a horse galloping", components=components)
    components.text_encoder = None  # the guidance released its own reference once prompts were encoded
    if args.encoder == "tiny":
        components.vae = None  # as the guidance let its own go: TAESD encodes
    if args.compile:
        guidance.unet = torch.compile(guidance.unet)
    return guidance


# ---------------------------------------------------------------- the stages' own runs

# Stage II's schedules held where a 1000-step run is at 3/4 (global and local motion both on), as
# this bench always timed it: a run of a few iterations would otherwise start with α ≈ 0 and the
# local part off.
HELD_AT = 0.75


def held(schedule: Schedule, fraction: float = HELD_AT) -> Schedule:
    value = schedule(fraction)
    return Schedule(value, value)


def one_view_at_a_time(guidance: StableDiffusionGuidance) -> None:
    """--sequential-views in Stage I: the guidance's CFG UNet call made once per view (batch 2)
    instead of once for all views (batch 2V); the same ε̂_cfg, so the same loss and gradient."""
    predict = guidance.predict_noise

    def per_view(x_t: torch.Tensor, t: torch.Tensor, views) -> torch.Tensor:
        return torch.cat([predict(x_t[v : v + 1], t[v : v + 1], views[v : v + 1]) for v in range(len(t))])

    guidance.predict_noise = per_view


class CpuLaps:
    """The process's CPU seconds (all its threads, ``time.process_time``) of each piece, ended
    where ``bench/laps.py`` ends the wall-clock pieces. On a machine others are busy on, the wall
    clock stretches with their share of the cores; the CPU time much less, so two runs made under
    different loads compare better by it."""

    def __init__(self) -> None:
        self.iterations: list[dict[str, float]] = []
        self._spans: dict[str, float] = {}
        self._last = time.process_time()

    def lap(self, name: str) -> None:
        now = time.process_time()
        self._spans[name] = self._spans.get(name, 0.0) + now - self._last
        self._last = now

    def end(self) -> None:
        spans, self._spans = self._spans, {}
        spans["total"] = sum(spans.values())
        self.iterations.append(spans)


def time_run(
    guidance, args: argparse.Namespace, total: int
) -> tuple[list[dict[str, float]], list[dict[str, float]]]:
    """``total`` iterations of ``run_stage1`` (4 views, the top view off so every iteration renders
    the same 4) or ``run_stage2`` (2 views, schedules held at 3/4), timed by ``bench/laps.py``:
    each iteration's wall-clock pieces, and the same pieces' CPU seconds (:class:`CpuLaps`)."""
    device = guidance.device
    camera = CameraSettings(width=args.size, height=args.size)
    cpu = CpuLaps()

    def lap(name: str) -> None:
        PROGRESS.append(name)
        cpu.lap(name)

    def report(done: int, spans: dict[str, float]) -> None:
        cpu.end()
        print(f"iteration {done}/{total}: {spans['total']:.1f} s", file=sys.stderr, flush=True)

    options = dict(device=device, on_lap=lap, on_iteration=report)
    if args.stage == 1:
        if args.sequential_views:
            one_view_at_a_time(guidance)
        settings = Stage1Settings(
            iterations=total, views=tuple(STAGE1_VIEWS), top_view_probability=0.0, camera=camera
        )
        return time_stage1(guidance, settings, **options), cpu.iterations
    defaults = Stage2Settings()
    settings = Stage2Settings(
        iterations=total, num_frames=args.frames, camera=camera,
        alpha=held(defaults.alpha), local_ramp=held(defaults.local_ramp),
    )  # fmt: skip
    sketch = (random_strokes(InitSettings(), 0) * 2.5).numpy()  # a sketch-sized spread, as stage2_speed
    return time_stage2(guidance, sketch, settings, **options), cpu.iterations


# ---------------------------------------------------------------- one run


def options_of(args: argparse.Namespace) -> dict:
    return {
        "dtype": args.dtype,
        "sdpa": args.sdpa,
        "channels_last": args.channels_last,
        "compile": args.compile,
        "sequential_views": args.sequential_views,
        "vae_slicing": args.vae_slicing,
        "vae_checkpointing": args.vae_checkpointing,
        "encoder": args.encoder,
    }


def run_once(args: argparse.Namespace) -> dict:
    device = torch.device(args.device)
    info = {
        "bench": "stage_speed",
        "stage": args.stage,
        "models": ("SD 2.1-base" if args.stage == 1 else "ModelScope t2v 1.7b")
        + (" + TAESD" if args.encoder == "tiny" else "")
        + (" (random)" if args.configs == "real" else " miniature (random; timings not meaningful)"),
        "device": str(device),
        "threads": torch.get_num_threads(),
        "hardware": hardware(str(device)),  # the estimate prefers rows of the same CPU model or GPU
        "size": args.size,
        **({"frames": args.frames} if args.stage == 2 else {"views": len(STAGE1_VIEWS)}),
        "options": options_of(args),
    }
    watch = MemoryWatch(args.max_rss_gb * 1024 if device.type == "cpu" else 0, info)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        guidance = build_guidance(args, Path(tmp))
    build_s = time.perf_counter() - start
    model_mb = rss_mb() if device.type == "cpu" else torch.cuda.memory_allocated(device) / 2**20
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    watch.reset()
    maxrss_before = maxrss_mb()
    warmup = args.warmup if args.warmup >= 0 else (1 if device.type == "cuda" or args.compile else 0)
    total = warmup + args.iterations
    load_before = os.getloadavg()[0]
    runs, cpu_runs = time_run(guidance, args, total)
    watch.stop()
    median = medians(runs[warmup:])
    own = own_seconds(median)
    if device.type == "cuda":
        peak = {"peak_memory_mb": round(torch.cuda.max_memory_allocated(device) / 2**20, 1)}
    else:
        peak = {
            "peak_memory_mb": round(watch.peak_mb - watch.base_mb, 1),  # sampled RSS above the models
            "peak_rss_mb": round(watch.peak_mb, 1),
            "maxrss_growth_mb": round(maxrss_mb() - maxrss_before, 1),
        }
    result = {
        **info,
        "build_s": round(build_s, 1),
        "model_memory_mb": round(model_mb, 1),
        "iterations": args.iterations,
        "warmup": warmup,
        **{f"{k}_s": round(v, 3) for k, v in median.items()},
        "iteration_s": [round(r["total"], 2) for r in runs],
        "cpu_s": {k: round(v, 3) for k, v in medians(cpu_runs[warmup:]).items()},
        "load_average": [round(load_before, 2), round(os.getloadavg()[0], 2)],  # 1-minute, before and after
        "own_code_share": round(own / median["total"], 4),
        "network_share": round(1 - own / median["total"], 4),
        **peak,
    }
    if args.compile and warmup:  # the first call compiles: its excess over a compiled call
        result["compile_s"] = round(runs[0]["unet"] - median["unet"], 1)
    return result


# ---------------------------------------------------------------- sweep

SWEEPABLE = (
    "dtype", "sdpa", "channels_last", "compile", "sequential_views", "vae_checkpointing", "vae_slicing",
    "encoder",
)  # fmt: skip


def command_of(options: dict, args: argparse.Namespace) -> list[str]:
    """The command line of one run with ``options`` (as ``options_of`` gives them)."""
    cmd = [
        sys.executable, "-m", "bench.stage_speed", "--stage", str(args.stage), "--dtype", options["dtype"],
        "--iterations", str(args.iterations), "--warmup", str(args.warmup), "--size", str(args.size),
        "--frames", str(args.frames), "--device", args.device, "--max-rss-gb", str(args.max_rss_gb),
        "--configs", args.configs, "--sdpa" if options["sdpa"] else "--no-sdpa",
        "--encoder", options.get("encoder", "vae"),
    ]  # fmt: skip
    for flag in ("channels_last", "vae_checkpointing", "vae_slicing"):
        cmd.append(("--" if options[flag] else "--no-") + flag.replace("_", "-"))
    for flag in ("compile", "sequential_views"):
        if options[flag]:
            cmd.append("--" + flag.replace("_", "-"))
    return cmd


def run_in_child(options: dict, args: argparse.Namespace) -> dict:
    """One run in a fresh process (clean memory numbers), with a wall-clock limit."""
    cmd = command_of(options, args)
    try:
        root = Path(__file__).resolve().parents[1]  # -m bench.stage_speed: from the repository root
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=args.run_timeout, cwd=root)
    except subprocess.TimeoutExpired:
        return {"stage": args.stage, "options": options, "error": f"over {args.run_timeout:.0f} s"}
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if not lines:
        last = (done.stderr.strip().splitlines() or [""])[-1]
        return {"stage": args.stage, "options": options, "error": f"exit {done.returncode}: {last}"}
    return json.loads(lines[-1])


def variations(base: dict, names: list[str]) -> list[tuple[str, dict]]:
    """The base combination with ONE option changed, for each option in ``names``."""
    out = []
    for name in names:
        if name == "dtype":
            for dtype in ("fp16", "bf16", "fp32"):
                if dtype != base["dtype"]:
                    out.append((f"dtype={dtype}", {**base, "dtype": dtype}))
        elif name == "encoder":
            for encoder in ENCODERS:
                if encoder != base["encoder"]:
                    out.append((f"encoder={encoder}", {**base, "encoder": encoder}))
        else:
            out.append((f"{name}={not base[name]}", {**base, name: not base[name]}))
    return out


def sweep(args: argparse.Namespace) -> None:
    """One-option-at-a-time search from the given combination, then the winners together.

    A full grid of 7 options is 2^7·(dtypes) runs of minutes each at real size; instead the base is
    run, then each option changed alone, then (when two or more changes beat the base by
    ``--min-gain``) those changes together, then the base again, whose spread from the first base
    run shows the noise of one figure. Each run is a fresh process; one JSON line each, then the best.
    """
    names = [name.strip() for name in args.sweep_options.split(",") if name.strip()]
    unknown = sorted(set(names) - set(SWEEPABLE))
    if unknown:
        raise SystemExit(f"--sweep-options: unknown {', '.join(unknown)}; choose from {', '.join(SWEEPABLE)}")
    base = options_of(args)
    runs: list[tuple[str, dict]] = []

    def run(label: str, options: dict) -> dict:
        result = {**run_in_child(options, args), "sweep": label}
        emit(result, args)
        runs.append((label, result))
        return result

    base_result = run("base", base)
    base_s = base_result.get("total_s")
    winners: dict = {}
    for label, options in variations(base, names):
        result = run(label, options)
        threshold = None if base_s is None else base_s * (1 - args.min_gain)
        faster = "total_s" in result and (threshold is None or result["total_s"] < threshold)
        if faster:
            (name,) = [k for k in options if options[k] != base[k]]
            best_so_far = winners.get(name)
            if best_so_far is None or result["total_s"] < best_so_far[1]:
                winners[name] = (options[name], result["total_s"])
    combined = {**base, **{name: value for name, (value, _) in winners.items()}}
    if len(winners) > 1:
        run("combined", combined)
    again = run("base again", base)  # the spread of the two base runs is the noise of one figure
    ok = [(label, r) for label, r in runs if "total_s" in r]
    label, best = min(ok, key=lambda item: item[1]["total_s"]) if ok else (None, {})
    emit(
        {
            "bench": "stage_speed_sweep",
            "stage": args.stage,
            "device": args.device,
            "configs": args.configs,
            "runs": len(runs),
            "failed": [label for label, r in runs if "total_s" not in r],
            "best": best.get("options"),
            "best_run": label,
            "best_total_s": best.get("total_s"),
            "best_peak_memory_mb": best.get("peak_memory_mb"),
            "base_total_s": base_s,
            "base_again_total_s": again.get("total_s"),
            "min_gain": args.min_gain,
            "speedup_over_base": round(base_s / best["total_s"], 2) if base_s and best else None,
        },
        args,
    )


# ---------------------------------------------------------------- the encoders side by side

# What --compare-encoders reports of each run, and the speed-up aimed at per stage.
COMPARED = ("total_s", "encode_s", "unet_s", "vae_backward_s", "peak_rss_mb", "peak_memory_mb", "build_s")
SPEEDUP_GOAL = {1: 2.0, 2: 1.4}


def compare_encoders(args: argparse.Namespace) -> None:
    """The given combination with the VAE, then with TAESD, each in a fresh process (clean memory
    numbers); then one line with TAESD's speed-up (VAE s / TAESD s per iteration) and memory ratio."""
    base = options_of(args)
    results = {}
    for encoder in ENCODERS:
        result = {**run_in_child({**base, "encoder": encoder}, args), "compare": encoder}
        emit(result, args)
        results[encoder] = result
    vae, tiny = results["vae"], results["tiny"]
    line = {
        "bench": "stage_speed_encoders",
        "stage": args.stage,
        "device": args.device,
        "configs": args.configs,
        "size": args.size,
        **({"frames": args.frames} if args.stage == 2 else {"views": len(STAGE1_VIEWS)}),
        "options": {k: v for k, v in base.items() if k != "encoder"},
        **{f"{encoder}_{key}": results[encoder].get(key) for encoder in ENCODERS for key in COMPARED},
        "failed": [encoder for encoder in ENCODERS if "total_s" not in results[encoder]],
    }
    if "total_s" in vae and "total_s" in tiny:
        speedup = vae["total_s"] / tiny["total_s"]
        # The UNet's work is the same in both runs: with the VAE run's UNet seconds in the TAESD
        # run's total, a difference in the machine's load during the two UNet calls drops out.
        matched = vae["total_s"] / (tiny["total_s"] - tiny["unet_s"] + vae["unet_s"])
        line.update(
            speedup=round(speedup, 2),
            speedup_unet_matched=round(matched, 2),
            speedup_cpu=round(vae["cpu_s"]["total"] / tiny["cpu_s"]["total"], 2),
            cpu_total_s={encoder: results[encoder]["cpu_s"]["total"] for encoder in ENCODERS},
            goal=SPEEDUP_GOAL[args.stage],
            goal_met=speedup >= SPEEDUP_GOAL[args.stage],
            encoder_s_vae=round(vae["encode_s"] + vae["vae_backward_s"], 3),
            encoder_s_tiny=round(tiny["encode_s"] + tiny["vae_backward_s"], 3),
            load_average={encoder: results[encoder]["load_average"] for encoder in ENCODERS},
        )
        if "peak_rss_mb" in vae and "peak_rss_mb" in tiny:
            line["peak_rss_ratio"] = round(tiny["peak_rss_mb"] / vae["peak_rss_mb"], 3)
        if "peak_memory_mb" in vae and "peak_memory_mb" in tiny and vae["peak_memory_mb"]:
            line["peak_memory_ratio"] = round(tiny["peak_memory_mb"] / vae["peak_memory_mb"], 3)
    emit(line, args)


def emit(line: dict, args: argparse.Namespace) -> None:
    """One JSON line on stdout, and appended to ``--results`` when given."""
    text = json.dumps(line)
    print(text, flush=True)
    if args.results:
        with open(args.results, "a", encoding="utf-8") as f:
            f.write(text + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stage", choices=("1", "2", "both"), default="1")
    parser.add_argument("--iterations", type=int, default=0, help="measured iterations (2 on CPU, 10 on GPU)")
    parser.add_argument("--warmup", type=int, default=-1, help="left-out iterations (0 on CPU, 1 on GPU)")
    parser.add_argument("--dtype", choices=tuple(DTYPES), default="fp32")
    parser.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=None,
                        help="channels-last UNet/VAE weights (default: auto, on for the CPU)")  # fmt: skip
    parser.add_argument("--sdpa", action=argparse.BooleanOptionalAction, default=True,
                        help="AttnProcessor2_0 (torch SDPA) or the plain AttnProcessor")  # fmt: skip
    parser.add_argument("--compile", action="store_true", help="torch.compile the UNet (first call compiles)")
    parser.add_argument("--sequential-views", action="store_true", help="one view per UNet call")
    parser.add_argument("--encoder", choices=ENCODERS, default="vae", help="SDS encoder: the VAE or TAESD")
    parser.add_argument("--compare-encoders", action="store_true",
                        help="the combination with the VAE, then with TAESD, and their ratios")  # fmt: skip
    parser.add_argument("--results", default="", help="append every JSON line to this file too")
    parser.add_argument("--frames", type=int, default=24, help="Stage II frames per view")
    parser.add_argument("--size", type=int, default=0, help="render = SDS size (512 Stage I, 256 Stage II)")
    parser.add_argument("--vae-slicing", action=argparse.BooleanOptionalAction, default=None,
                        help="SDSettings.enable_vae_slicing (default: auto, on for the CPU)")  # fmt: skip
    parser.add_argument("--vae-checkpointing", action=argparse.BooleanOptionalAction, default=None,
                        help="SDSettings.gradient_checkpointing (default: auto, on for the CPU)")  # fmt: skip
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--max-rss-gb", type=float, default=14.0, help="CPU: abort past this resident set")
    parser.add_argument("--configs", choices=("real", "tiny"), default="real",
                        help="real-size networks, or miniatures that test this script's path")  # fmt: skip
    parser.add_argument("--sweep", action="store_true", help="each option changed alone, then the winners")
    parser.add_argument("--sweep-options", default=",".join(SWEEPABLE), help="the options --sweep changes")
    parser.add_argument("--min-gain", type=float, default=0.05,
                        help="sweep: a change must beat the base by this fraction")  # fmt: skip
    parser.add_argument("--run-timeout", type=float, default=1800, help="sweep: seconds one run may take")
    args = parser.parse_args()
    torch.set_flush_denormal(True)  # random weights must not hit slow denormal paths
    for knob in ("channels_last", "vae_slicing", "vae_checkpointing"):  # resolve auto: the JSON says what ran
        if getattr(args, knob) is None:
            setattr(args, knob, auto_on_cpu(None, torch.device(args.device)))
    on_gpu = torch.device(args.device).type != "cpu"
    args.iterations = args.iterations or (10 if on_gpu else 2)
    stages = (1, 2) if args.stage == "both" else (int(args.stage),)
    explicit_size = args.size
    for stage in stages:
        args.stage = stage
        args.size = explicit_size or (512 if stage == 1 else 256)
        if args.sweep:
            sweep(args)
        elif args.compare_encoders:
            compare_encoders(args)
        else:
            emit(run_once(args), args)


if __name__ == "__main__":
    main()
