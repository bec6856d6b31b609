"""Assemble the installable Blender extension and a static extension repository for it.

The zip's root is the extension package: ``blender_manifest.toml`` and the files of
``doodle4d_addon/`` (its ``__init__.py`` holds ``register()``), with ``core/``, ``operators/``
and ``ui/`` beside them as subpackages, so the code's relative imports (``from ..core import ...``)
resolve inside Blender. Two builds of the same tree:

- self-hosted (the default): ``dist/repo/doodle4d-<version>.zip`` and, beside it, Blender's own
  repository listing (``index.json``, ``index.html``, from ``extension server-generate``): add the
  folder's URL (``https://...`` or ``file://...``) as a repository in Blender and it lists, installs
  and updates the extension. A new version built into the same folder replaces the old zip there,
  and Blender offers it as an update.
- listing (``--listing``): ``dist/doodle4d-<version>-listing.zip`` for extensions.blender.org, whose
  rules forbid an add-on that installs packages or downloads components: the files that do
  (:data:`LISTING_LEAVES_OUT`) are left out, and its network permission names only the batch's
  Ray runner.

The version is the manifest's (``pyproject.toml`` reads it through ``setup.py``). Both builds are
pure Python with no wheels, so one zip serves every platform. ``--validate`` runs Blender's own
extension validator on each zip.

    python build.py                       # dist/repo/: the zip, index.json, index.html
    python build.py --listing --validate  # dist/doodle4d-<version>-listing.zip, validated
    python build.py --validate --blender-ext /path/to/bl_pkg/cli/blender_ext.py
    python build.py --lint-imports        # the import contracts (pyproject.toml) on the zip's tree

The import contracts (import-linter's, ``[tool.importlinter]`` in ``pyproject.toml``: the rooms'
layers of docs/architecture.md and what Blender's side may never import) are checked on the tree
the zip holds, staged under its one package name (:func:`stage`): in the repository setuptools
maps ``core/``, ``operators/`` and ``ui/`` into the package by a finder that import-linter does
not follow, so a plain ``lint-imports`` would see ``doodle4d_addon/`` alone.
    python build.py --tree dist/typecheck  # dist/typecheck/doodle4d/: the zip's files, unzipped

``--tree`` writes the same files as a folder named after the extension's id, the package Blender
imports and the type checker reads (``.ci/gate``): relative imports resolve there as they do in
Blender.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent
PACKAGES = ("core", "operators", "ui")
SKIP_DIRS = {"__pycache__", ".pytest_cache", ".ruff_cache"}
SKIP_SUFFIXES = {".pyc", ".pyo", ".blend1"}
# What installs the backend or downloads models (names in the zip): not in the listing build.
LISTING_LEAVES_OUT = frozenset({"operators/online.py", "backend/install.py", "core/models/download.py"})
# The listing build's only network use: the batch's Ray runner, at an address the user gives.
LISTING_NETWORK = "Reach a Ray cluster when the batch runs with --ray"


def manifest() -> dict:
    with open(ROOT / "blender_manifest.toml", "rb") as handle:
        return tomllib.load(handle)


def manifest_text(listing: bool = False, version: str | None = None) -> str:
    """The manifest a build ships: the repository's, with the listing build's network permission
    (:data:`LISTING_NETWORK`), and ``version`` in place of its own when given (a test's newer release)."""
    text = (ROOT / "blender_manifest.toml").read_text(encoding="utf-8")
    if listing:
        text = re.sub(r'(?m)^network = ".*"$', f'network = "{LISTING_NETWORK}"', text)
    if version is not None:
        text = re.sub(r'(?m)^version = ".*"$', f'version = "{version}"', text)
    return text


def package_files(listing: bool = False) -> list[tuple[Path, str]]:
    """(source, name in the zip) for every file of the extension but its manifest, in a stable order."""
    files = []
    for path in sorted((ROOT / "doodle4d_addon").rglob("*")):
        if _wanted(path):
            files.append((path, path.relative_to(ROOT / "doodle4d_addon").as_posix()))
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*")):
            if _wanted(path):
                files.append((path, path.relative_to(ROOT).as_posix()))
    return [(path, name) for path, name in files if not (listing and name in LISTING_LEAVES_OUT)]


def _wanted(path: Path) -> bool:
    return path.is_file() and not (SKIP_DIRS & set(path.parts)) and path.suffix not in SKIP_SUFFIXES


def build(out_dir: Path, listing: bool = False, version: str | None = None) -> Path:
    """Write the zip into ``out_dir`` (atomically) and return its path."""
    text = manifest_text(listing, version)
    info = tomllib.loads(text)
    out_dir.mkdir(parents=True, exist_ok=True)
    suffix = "-listing" if listing else ""
    target = out_dir / f"{info['id']}-{info['version']}{suffix}.zip"
    partial = target.with_suffix(".zip.partial")
    with zipfile.ZipFile(partial, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("blender_manifest.toml", text)
        for source, name in package_files(listing):
            archive.write(source, name)
    partial.replace(target)
    return target


def tree(out_dir: Path, listing: bool = False) -> Path:
    """Write the extension's files, as the zip holds them, into ``out_dir/<id>/`` (emptied first;
    modification times kept, so a type checker's cache stays valid) and return that folder."""
    target = out_dir / manifest()["id"]
    if target.exists():
        shutil.rmtree(target)
    target.mkdir(parents=True)
    (target / "blender_manifest.toml").write_text(manifest_text(listing), encoding="utf-8")
    for source, name in package_files(listing):
        (target / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source, target / name)
    return target


def repository(repo_dir: Path, validator: Path | None = None, version: str | None = None) -> Path:
    """Build the self-hosted zip into ``repo_dir`` in place of any earlier version's (a listing
    holds one version of an extension: Blender offers it as an update to an older one) and
    (re)write Blender's listing there, ``index.json`` and ``index.html``; returns the zip."""
    archive = build(repo_dir, version=version)
    for older in repo_dir.glob(f"{manifest()['id']}-*.zip"):
        if older != archive:
            older.unlink()
    blender_ext(validator, "server-generate", "--repo-dir", str(repo_dir), "--html")
    return archive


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


def blender_ext(validator: Path | None, *args: str) -> None:
    """Run Blender's extension tool (``blender_ext.py``) with ``args``."""
    validator = validator or find_validator()
    if validator is None:
        raise SystemExit(
            "build.py: Blender's extension tool was not found; install the bpy module "
            "(pip install bpy==5.0.1) or pass --blender-ext PATH/TO/blender_ext.py."
        )
    subprocess.run([sys.executable, str(validator), *args], check=True, stdout=subprocess.DEVNULL)


def validate(archive: Path, validator: Path | None) -> None:
    blender_ext(validator, "validate", str(archive))


def stage(out_dir: Path, listing: bool = False) -> Path:
    """Copy the extension's files into ``out_dir/<id>/`` as the zip lays them out (the package
    under its one name, ``doodle4d``); returns that folder."""
    package = out_dir / manifest()["id"]
    for source, name in package_files(listing):
        target = package / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source, target)
    return package


def lint_imports(tree: Path | None = None) -> subprocess.CompletedProcess:
    """Run import-linter's ``lint-imports`` with this repository's contracts on ``tree`` (a folder
    holding the package, as :func:`stage` writes it; default: the zip's tree, staged in a
    temporary folder); its output is captured, its return code 0 when every contract holds."""
    with tempfile.TemporaryDirectory() as scratch:
        if tree is None:
            tree = stage(Path(scratch)).parent
        command = [sys.executable, "-c", "from importlinter.cli import lint_imports_command as c; c()"]
        return subprocess.run(
            [*command, str(ROOT / "pyproject.toml"), "--no-cache"],
            cwd=tree,  # first on sys.path (lint-imports puts it there): the staged package, not ours
            env={**os.environ, "PYTHONPATH": str(tree)},
            capture_output=True,
            text=True,
        )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Build the 4-Doodle Blender extension and its repository.")
    parser.add_argument("--out", type=Path, default=ROOT / "dist", help="output folder (default: dist/)")
    parser.add_argument(
        "--listing",
        action="store_true",
        help="the extensions.blender.org build: no backend install, no downloads, no repository",
    )
    parser.add_argument("--validate", action="store_true", help="run Blender's extension validator")
    parser.add_argument(
        "--tree", type=Path, default=None, metavar="DIR", help="write the package as a folder, DIR/doodle4d/"
    )
    parser.add_argument("--blender-ext", type=Path, default=None, help="path to blender_ext.py")
    parser.add_argument(
        "--lint-imports",
        action="store_true",
        help="check the import contracts (pyproject.toml), build nothing",
    )
    args = parser.parse_args(argv)
    if args.lint_imports:
        result = lint_imports()
        print(result.stdout + result.stderr, end="")
        raise SystemExit(result.returncode)
    if args.tree is not None:
        print(tree(args.tree, listing=args.listing))
        return
    if args.listing:
        archive = build(args.out, listing=True)
    else:
        archive = repository(args.out / "repo", args.blender_ext)
    print(archive)
    if args.validate:
        validate(archive, args.blender_ext)


if __name__ == "__main__":
    main()
