"""Where the models run and in which precision.

The UI offers ``auto`` plus explicit choices; an explicit choice the machine cannot honour is a
user error (wrong GPU index, CUDA build missing), reported with what *is* available.
"""

from __future__ import annotations

import gc

import torch

from ..config.estimate import cpu_has_native_bf16  # torch-free, so the estimate in Blender uses it too
from ..errors import Doodle4DError

DTYPES: dict[str, torch.dtype] = {
    "fp32": torch.float32,
    "fp16": torch.float16,
    "bf16": torch.bfloat16,
}


def available_devices() -> list[str]:
    """The device names this machine can run on, best first (e.g. ``["cuda:0", "cpu"]``)."""
    names = [f"cuda:{i}" for i in range(torch.cuda.device_count())] if torch.cuda.is_available() else []
    if torch.backends.mps.is_available():
        names.append("mps")
    names.append("cpu")
    return names


def resolve_device(name: str = "auto") -> torch.device:
    """Turn a device setting into a ``torch.device``.

    ``auto`` picks CUDA, then Apple's MPS, then the CPU. ``cuda`` means ``cuda:0``.
    """
    name = name.strip().lower()
    available = available_devices()
    if name == "auto":
        return torch.device(available[0])
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise Doodle4DError(
            f"Unknown device '{name}': choose auto or one of {', '.join(available)}."
        ) from err
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", 0)
    if str(device) not in available:
        raise Doodle4DError(
            f"Device '{name}' is not available on this machine: choose auto or one of {', '.join(available)}."
        )
    return device


def default_dtype(device: torch.device) -> torch.dtype:
    """The precision a frozen diffusion model runs in when the setting is ``auto``.

    fp16 on CUDA halves memory and is what SD checkpoints are usually run in. On a CPU with bf16 in
    hardware, bf16: at real size Stage I ran 2.0x (sweep) to 3.4x (tuned) faster than in fp32,
    with half the model memory (``bench/stage_speed.py``, docs/performance.md); on other CPUs fp32,
    whose kernels are the fast ones there. fp32 on MPS, where fp16 SD attention is fragile.
    """
    if device.type == "cuda":
        return torch.float16
    if device.type == "cpu" and cpu_has_native_bf16():
        return torch.bfloat16
    return torch.float32


def resolve_dtype(name: str, device: torch.device) -> torch.dtype:
    """Turn a dtype setting (``auto``, ``fp32``, ``fp16``, ``bf16``) into a ``torch.dtype``."""
    name = name.strip().lower()
    if name == "auto":
        return default_dtype(device)
    if name not in DTYPES:
        raise Doodle4DError(f"Unknown precision '{name}': choose auto, {', '.join(DTYPES)}.")
    return DTYPES[name]


def auto_on_cpu(setting: bool | None, device: torch.device) -> bool:
    """An on/off speed or memory knob whose ``None`` (auto) means on for the CPU only.

    Used for channels-last weights, VAE slicing and VAE gradient checkpointing. On this project's
    CPU, at real model size (bench/stage_speed.py, docs/performance.md), channels-last halved a Stage I
    iteration, and slicing plus checkpointing halved its memory (9.9 → 4.6 GB) at no measurable cost
    in time. On CUDA and MPS none of them is measured here, so auto leaves them off there.
    """
    return device.type == "cpu" if setting is None else bool(setting)


def to_channels_last(*modules: torch.nn.Module) -> None:
    """Give every 2D convolution of ``modules`` channels-last weights, in place (UNet3D's temporal
    convolutions are 5D and stay as they are)."""
    for module in modules:
        for layer in module.modules():
            if isinstance(layer, torch.nn.Conv2d):
                layer.to(memory_format=torch.channels_last)


def release_memory(device: torch.device) -> None:
    """Return freed model memory: collect cycles, and hand cached CUDA blocks back to the driver."""
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
