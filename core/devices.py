"""Where the models run and in which precision.

The UI offers ``auto`` plus explicit choices; an explicit choice the machine cannot honour is a
user error (wrong GPU index, CUDA build missing), reported with what *is* available.
"""

from __future__ import annotations

import torch

from .errors import Doodle4DError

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

    fp16 on CUDA halves memory and is what SD checkpoints are usually run in; fp32 on CPU (whose
    half-precision kernels are slow or missing) and on MPS (where fp16 SD attention is fragile).
    """
    return torch.float16 if device.type == "cuda" else torch.float32


def resolve_dtype(name: str, device: torch.device) -> torch.dtype:
    """Turn a dtype setting (``auto``, ``fp32``, ``fp16``, ``bf16``) into a ``torch.dtype``."""
    name = name.strip().lower()
    if name == "auto":
        return default_dtype(device)
    if name not in DTYPES:
        raise Doodle4DError(f"Unknown precision '{name}': choose auto, {', '.join(DTYPES)}.")
    return DTYPES[name]
