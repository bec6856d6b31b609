"""What a backend Python needs, for both ways of getting one: *Install Backend* (the self-hosted
build, ``backend_install.py``) and the setup command a user copies and runs himself (the listing
build, which installs nothing). The one place that picks the torch build for a platform.

Stdlib only (no bpy).
"""

from __future__ import annotations

import shlex
import subprocess
from collections.abc import Sequence
from pathlib import PurePath, PurePosixPath, PureWindowsPath

# What the core imports besides torch (pyproject.toml's dependencies and its "models" extra).
BACKEND_REQUIREMENTS = [
    "numpy",
    "trimesh",
    "pillow",
    "tqdm",
    "matplotlib",
    "usd-core",
    "pygltflib",
    "diffusers",
    "transformers",
    "accelerate",
    "safetensors",
]
# PyTorch's own wheel indexes; PyPI's Linux wheel is a CUDA build too, but of whichever CUDA that
# release picked, and Windows gets only CPU wheels from PyPI.
TORCH_INDEX = {
    "GPU": "https://download.pytorch.org/whl/cu128",
    "CPU": "https://download.pytorch.org/whl/cpu",
}
FLAVOURS = tuple(TORCH_INDEX)


def torch_pip_args(platform: str, flavour: str) -> list[str]:
    """``pip install`` arguments for torch on ``platform`` (``sys.platform``: ``linux``, ``win32``,
    ``darwin``) in ``flavour`` (``GPU`` or ``CPU``).

    Linux and Windows: CUDA 12.8 wheels from PyTorch's cu128 index for the GPU, its CPU index for
    the CPU (no CUDA libraries to download). macOS: the default PyPI wheel either way, which has
    the Metal (MPS) backend; there is no CUDA build for macOS.
    """
    if flavour not in TORCH_INDEX:
        raise ValueError(f"unknown torch flavour {flavour!r}; expected one of {', '.join(FLAVOURS)}")
    if platform == "darwin":
        return ["torch"]
    return ["torch", "--index-url", TORCH_INDEX[flavour]]


def torch_label(platform: str, flavour: str) -> str:
    """What the torch step installs, in words: "torch (CUDA 12.8)", "torch (Metal)", "torch (CPU)"."""
    if flavour == "CPU":
        return "torch (CPU)"
    return "torch (Metal)" if platform == "darwin" else "torch (CUDA 12.8)"


def venv_python(target: PurePath, platform: str) -> PurePath:
    """The Python of the virtual environment in ``target``."""
    return target / ("Scripts/python.exe" if platform == "win32" else "bin/python")


def setup_command(
    platform: str, flavour: str, folder: str, models: Sequence[str] = (), cache_dir: str = ""
) -> str:
    """One shell line (``sh`` on Linux and macOS, ``cmd`` on Windows) that makes a backend in
    ``folder``: a virtual environment of Python 3.11, torch for ``platform`` and ``flavour``, the
    core's packages, then each hub id of ``models`` fetched with ``hf download`` into the hub cache
    (``cache_dir``, else the default one)."""
    windows = platform == "win32"
    where: PurePath = PureWindowsPath(folder) if windows else PurePosixPath(folder)
    python = str(venv_python(where, platform))
    hf = str(where / ("Scripts/hf.exe" if windows else "bin/hf"))
    quote = subprocess.list2cmdline if windows else shlex.join
    base = ["py", "-3.11"] if windows else ["python3.11"]
    install = [python, "-m", "pip", "install"]
    parts = [
        [*base, "-m", "venv", str(where)],
        [*install, *torch_pip_args(platform, flavour)],
        [*install, *BACKEND_REQUIREMENTS],
        *([hf, "download", model, *(["--cache-dir", cache_dir] if cache_dir else [])] for model in models),
    ]
    return " && ".join(quote(part) for part in parts)
