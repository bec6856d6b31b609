"""What ``pyproject.toml`` cannot say statically: the version, which is written in one place,
``blender_manifest.toml`` (Blender's listing, its updates and build.py read it there)."""

import tomllib
from pathlib import Path

from setuptools import setup


def manifest_version() -> str:
    with open(Path(__file__).resolve().parent / "blender_manifest.toml", "rb") as handle:
        return tomllib.load(handle)["version"]


if __name__ == "__main__":  # setuptools runs this file as __main__
    setup(version=manifest_version())
