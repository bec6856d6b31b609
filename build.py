"""Assemble the installable Blender extension: ``dist/doodle4d-<version>.zip``.

The zip's root is the extension package: ``blender_manifest.toml`` and the files of
``doodle4d_addon/`` (its ``__init__.py`` holds ``register()``), with ``core/``, ``operators/``
and ``ui/`` beside them as subpackages, so the code's relative imports (``from ..core import ...``)
resolve inside Blender. ``--validate`` runs Blender's own extension validator on the result.

    python build.py                       # writes dist/doodle4d-<version>.zip
    python build.py --validate            # ... and validates it (needs Blender or the bpy module)
    python build.py --validate --blender-ext /path/to/bl_pkg/cli/blender_ext.py
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent
PACKAGES = ("core", "operators", "ui")
SKIP_DIRS = {"__pycache__", ".pytest_cache", ".ruff_cache"}
SKIP_SUFFIXES = {".pyc", ".pyo", ".blend1"}


def manifest() -> dict:
    with open(ROOT / "blender_manifest.toml", "rb") as handle:
        return tomllib.load(handle)


def package_files() -> list[tuple[Path, str]]:
    """(source, name in the zip) for every file of the extension, in a stable order."""
    files = [(ROOT / "blender_manifest.toml", "blender_manifest.toml")]
    for path in sorted((ROOT / "doodle4d_addon").rglob("*")):
        if _wanted(path):
            files.append((path, path.relative_to(ROOT / "doodle4d_addon").as_posix()))
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*")):
            if _wanted(path):
                files.append((path, path.relative_to(ROOT).as_posix()))
    return files


def _wanted(path: Path) -> bool:
    return path.is_file() and not (SKIP_DIRS & set(path.parts)) and path.suffix not in SKIP_SUFFIXES


def build(out_dir: Path) -> Path:
    info = manifest()
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{info['id']}-{info['version']}.zip"
    partial = target.with_suffix(".zip.partial")
    with zipfile.ZipFile(partial, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for source, name in package_files():
            archive.write(source, name)
    partial.replace(target)
    return target


def find_validator() -> Path | None:
    """Blender's ``bl_pkg/cli/blender_ext.py`` from the installed ``bpy`` module, if any."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        return None
    for location in spec.submodule_search_locations:
        found = sorted(Path(location).glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
        if found:
            return found[-1]
    return None


def validate(archive: Path, validator: Path | None) -> None:
    validator = validator or find_validator()
    if validator is None:
        raise SystemExit(
            "build.py: Blender's validator was not found; install the bpy module "
            "(pip install bpy==5.0.1) or pass --blender-ext PATH/TO/blender_ext.py."
        )
    subprocess.run([sys.executable, str(validator), "validate", str(archive)], check=True)


def main() -> None:
    parser = argparse.ArgumentParser(description="Build the 4-Doodle Blender extension zip.")
    parser.add_argument("--out", type=Path, default=ROOT / "dist", help="output folder (default: dist/)")
    parser.add_argument("--validate", action="store_true", help="run Blender's extension validator")
    parser.add_argument("--blender-ext", type=Path, default=None, help="path to blender_ext.py")
    args = parser.parse_args()
    archive = build(args.out)
    print(archive)
    if args.validate:
        validate(archive, args.blender_ext)


if __name__ == "__main__":
    main()
