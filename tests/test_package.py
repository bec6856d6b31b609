"""The extension zip: built, accepted by Blender's validator, installed and enabled in Blender;
and the layout's promise that core/ never imports bpy and imports itself only relatively."""

import ast
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import build
from tests.conftest import run_blender_script

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.blender
def test_zip_layout_and_validator(tmp_path):
    archive = build.build(tmp_path)
    assert archive.name == f"doodle4d-{build.manifest()['version']}.zip"
    names = set(zipfile.ZipFile(archive).namelist())
    assert {"blender_manifest.toml", "__init__.py", "core/raster.py", "operators/__init__.py"} <= names
    assert not any("__pycache__" in name for name in names)
    validator = build.find_validator()
    assert validator is not None, "the bpy module ships Blender's validator; is bpy installed?"
    result = subprocess.run(
        [sys.executable, str(validator), "validate", str(archive)], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.blender
def test_install_enable_disable_in_blender(tmp_path, blender_python):
    archive = build.build(tmp_path / "dist")
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    script = ROOT / "tests" / "blender_scripts" / "install_extension.py"
    result = run_blender_script(blender_python, script, archive, env=env)
    assert "Traceback" not in result.stderr
    assert (tmp_path / "user" / "extensions" / "user_default" / "doodle4d" / "core" / "raster.py").exists()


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
