"""How another Python runs one of this package's modules (the worker, the Ray relay): the standard
library and ``core.errors`` only, so Blender's own Python uses it too.

The package is imported under one name everywhere (``doodle4d``): in the shipped extension it is the
extension's own folder (``.../extensions/user_default/doodle4d/``, with ``core/`` inside), which the
other Python finds through ``PYTHONPATH`` = the folder above it; in the repository it is the
installed project (``pip install -e .``, setuptools' ``package-dir``), which needs no path at all.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Mapping
from pathlib import Path

from ..errors import Doodle4DError

# doodle4d/core/worker/launch.py -> doodle4d/ in the shipped tree; the repository root in a checkout
PACKAGE_DIR = Path(__file__).resolve().parents[2]
PACKAGE_NAME = "doodle4d"  # the project's name in pyproject.toml; the extension's id


def shipped() -> bool:
    """True in the extension's own tree (the package's ``__init__.py`` sits above ``core/``)."""
    return (PACKAGE_DIR / "__init__.py").is_file() and (PACKAGE_DIR / "core").is_dir()


def package_name() -> str:
    return PACKAGE_DIR.name if shipped() else PACKAGE_NAME


def module_command(python: str, module: str) -> tuple[list[str], dict[str, str]]:
    """``[python, "-m", "<package>.<module>"]`` and the environment that lets ``python`` import the
    package: this process's, Blender's ``PYTHONHOME`` removed (the other Python has its own home)."""
    env = {key: value for key, value in os.environ.items() if key != "PYTHONHOME"}
    if shipped():
        env["PYTHONPATH"] = str(PACKAGE_DIR.parent)
    env["PYTHONUNBUFFERED"] = "1"
    return [python, "-m", f"{package_name()}.{module}"], env


def start_module(
    python: str, module: str, env: Mapping[str, str] | None = None, remedy: str = ""
) -> subprocess.Popen:
    """``python -m <package>.<module>`` (:func:`module_command`, its environment updated with
    ``env``) with text pipes on its stdin, stdout and stderr: the worker's and the relay's start.
    A Python that cannot be started is a :class:`Doodle4DError` that ends with ``remedy``."""
    command, base = module_command(python, module)
    try:
        return subprocess.Popen(
            command,
            env={**base, **(env or {})},
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            encoding="utf-8",
        )
    except OSError as exc:
        raise Doodle4DError(
            f"The backend Python {python!r} cannot be started ({exc.strerror}); {remedy}"
        ) from exc


def package_folder(staging: Path) -> Path:
    """A folder named after the package that holds all of it, for a Ray ``runtime_env``'s
    ``py_modules`` (workers on other machines get the code this way): the extension's own folder,
    or, in a checkout, a copy under ``staging`` laid out as the extension zip lays it out."""
    if shipped():
        return PACKAGE_DIR
    import shutil

    target = staging / PACKAGE_NAME
    skip = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(PACKAGE_DIR / "doodle4d_addon", target, ignore=skip, dirs_exist_ok=True)
    for room in ("core", "operators", "ui"):
        shutil.copytree(PACKAGE_DIR / room, target / room, ignore=skip, dirs_exist_ok=True)
    return target
