"""The extension zip: built, accepted by Blender's validator, installed and enabled in Blender;
and the layout's promises (docs/architecture.md): core/ never imports bpy and imports itself only
relatively; the rooms that Blender's own Python imports need no torch; no import cycle between
modules; no module over 600 lines; at most 12 modules directly in core/; nothing edits sys.path."""

import ast
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import build
from tests.helpers import ROOT, run_blender_script


@pytest.mark.blender
def test_zip_layout_and_validator(extension_zip):
    assert extension_zip.name == f"doodle4d-{build.manifest()['version']}.zip"
    names = set(zipfile.ZipFile(extension_zip).namelist())
    assert {"blender_manifest.toml", "__init__.py", "core/render/raster.py", "operators/__init__.py"} <= names
    assert not any("__pycache__" in name for name in names)
    validator = build.find_validator()
    assert validator is not None, "the bpy module ships Blender's validator; is bpy installed?"
    result = subprocess.run(
        [sys.executable, str(validator), "validate", str(extension_zip)], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.blender
def test_install_enable_disable_in_blender(tmp_path, blender_python, extension_zip):
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    script = ROOT / "tests" / "blender_scripts" / "install_extension.py"
    result = run_blender_script(blender_python, script, extension_zip, env=env)
    assert "Traceback" not in result.stderr
    installed = tmp_path / "user" / "extensions" / "user_default" / "doodle4d"
    assert (installed / "core" / "render" / "raster.py").exists()


def test_core_never_imports_bpy_and_imports_itself_relatively():
    offenders = []
    for path in sorted((ROOT / "core").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top in {"bpy", "bmesh", "mathutils", "core", "operators", "ui", "doodle4d_addon"}:
                    offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {name}")
    assert not offenders, offenders


PACKAGE_FOLDERS = {"doodle4d_addon": "doodle4d", "core": "doodle4d.core", "operators": "doodle4d.operators",
                   "ui": "doodle4d.ui"}  # fmt: skip
# What Blender's own Python (no torch, no numpy) imports of core/, and the torch-free modules the
# batch reads before any model loads.
TORCH_FREE = (
    "doodle4d.core.config", "doodle4d.core.errors", "doodle4d.core.files", "doodle4d.core.models.loading",
    "doodle4d.core.models.hub", "doodle4d.core.worker.launch", "doodle4d.batch",
)  # fmt: skip


def package_modules() -> dict[str, Path]:
    """Every module of the package, by its one name (``doodle4d.core.render.raster``)."""
    modules = {}
    for folder, name in PACKAGE_FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            parts = parts[:-1] if parts[-1] == "__init__" else parts
            modules[".".join([name, *parts])] = path
    return modules


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package's modules that ``name`` imports at module level (not inside functions)."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package.split(".")[: len(package.split(".")) - node.level + 1]
            target = ".".join(base + ([node.module] if node.module else []))
            for alias in node.names:
                found.add(f"{target}.{alias.name}" if f"{target}.{alias.name}" in modules else target)
    return found & set(modules)


def test_the_package_has_no_import_cycle():
    modules = package_modules()
    graph = {name: imports_of(name, path, modules) for name, path in modules.items()}
    done: set[str] = set()

    def visit(name: str, trail: list[str]) -> None:
        if name in trail:
            cycle = trail[trail.index(name) :] + [name]
            # a package importing its own parts is not a cycle
            if not all(n.startswith(c) for n, c in zip(cycle[1:], cycle, strict=False)):
                pytest.fail("import cycle: " + " -> ".join(cycle))
            return
        if name in done:
            return
        for target in sorted(graph[name]):
            visit(target, [*trail, name])
        done.add(name)

    for name in sorted(graph):
        visit(name, [])


def test_the_rooms_blender_imports_need_no_torch():
    names = [n for n in package_modules() if n.startswith(TORCH_FREE)]
    code = (
        "import importlib, sys, json\n"
        f"for name in {names!r}: importlib.import_module(name)\n"
        "bad = {'torch', 'numpy', 'diffusers', 'transformers', 'bpy'} & set(sys.modules)\n"
        "sys.exit(f'imported {sorted(bad)}' if bad else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd="/", capture_output=True, text=True)
    assert result.returncode == 0, result.stderr or result.stdout


def test_the_house_rules_on_size_and_paths():
    modules = package_modules()
    long = {n: len(p.read_text().splitlines()) for n, p in modules.items()}
    assert not {n: k for n, k in long.items() if k > 600}, "a module over 600 lines: split it into its room"
    direct = [p for p in (ROOT / "core").glob("*.py")]
    assert len(direct) <= 12, [p.name for p in direct]
    files = [p for folder in (*PACKAGE_FOLDERS, "bench") for p in (ROOT / folder).rglob("*.py")]
    edits = [f"{p.relative_to(ROOT)}" for p in files if "sys.path" in p.read_text()]
    assert not edits, edits


def test_pyproject_lists_every_package_folder():
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {n for n, p in package_modules().items() if p.name == "__init__.py"}
    assert listed == folders
    assert json.loads((ROOT / "core" / "config" / "estimate_table.json").read_text())
