"""How a user gets the extension: the self-hosted repository build.py writes and the listing build
for extensions.blender.org (build.py --listing).

Fast: the version is written once (the manifest); what each zip holds, every path the package's;
the listing build's code has no call that installs packages or downloads, and the same check finds
those calls in the self-hosted build; the setup command the listing build shows. In Blender 5.0 and
4.5: both builds pass Blender's validator; the repository added as a file:// URL, synced, the
extension installed from it and updated to a newer version through Blender's own extension
machinery (tests/blender_scripts/repository_update.py); the listing build without a backend
(tests/blender_scripts/listing_build.py).
"""

from __future__ import annotations

import ast
import json
import os
import runpy
import shutil
import tomllib
import zipfile
from importlib.metadata import version as installed_version
from pathlib import Path

import pytest

import build
from doodle4d.backend.requirements import BACKEND_REQUIREMENTS, setup_command
from tests.helpers import ROOT, SCRIPTS, moving_sketch, run_blender_script

# What fetches from the network, by module and by call.
FETCHING_MODULES = {
    "pip",
    "ensurepip",
    "venv",
    "urllib.request",
    "http.client",
    "requests",
    "httpx",
    "urllib3",
}
HUB_DOWNLOADS = {"snapshot_download", "hf_hub_download", "HfApi", "hf_hub_url", "HfFileSystem"}
PROCESS_CALLS = {"Popen", "run", "call", "check_call", "check_output", "system", "execv", "execvp", "spawnv"}
# The processes the extension starts, each reviewed: the backend Python's worker (python -m
# <package>.core.worker or .batch), and nvidia-smi for the memory estimate.
PROCESS_STARTS = {"core/worker/launch.py": 1, "core/config/estimate.py": 1}


def _zip_names(archive: Path) -> list[str]:
    with zipfile.ZipFile(archive) as zipped:
        return zipped.namelist()


def _fetching_calls(source: str) -> list[str]:
    """Imports of a package or network tool, hub download calls (a cache lookup with
    ``local_files_only=True`` is none), and process starts, by line."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [f"{node.lineno}: import {a.name}" for a in node.names if a.name in FETCHING_MODULES]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module in FETCHING_MODULES:
            found.append(f"{node.lineno}: from {node.module} import")
        elif isinstance(node, ast.Call):
            name = getattr(node.func, "attr", getattr(node.func, "id", ""))
            local = any(
                k.arg == "local_files_only" and getattr(k.value, "value", 0) is True for k in node.keywords
            )
            if (name in HUB_DOWNLOADS and not local) or name in PROCESS_CALLS and _is_process(node.func):
                found.append(f"{node.lineno}: {name}(...)")
    return found


def _is_process(func: ast.expr) -> bool:
    owner = getattr(func, "value", None)
    return isinstance(owner, ast.Name) and owner.id in {"subprocess", "os"}


def fetching_code(archive: Path) -> dict[str, list[str]]:
    """Each Python file of the zip with what it fetches or starts, beyond :data:`PROCESS_STARTS`."""
    found = {}
    with zipfile.ZipFile(archive) as zipped:
        for name in zipped.namelist():
            if name.endswith(".py"):
                calls = _fetching_calls(zipped.read(name).decode("utf-8"))
                if len(calls) > PROCESS_STARTS.get(name, 0):
                    found[name] = calls
    return found


def test_the_version_is_written_once_in_the_manifest():
    with open(ROOT / "pyproject.toml", "rb") as handle:
        project = tomllib.load(handle)["project"]
    assert "version" not in project and "version" in project["dynamic"]
    manifest_version = build.manifest()["version"]
    assert runpy.run_path(str(ROOT / "setup.py"))["manifest_version"]() == manifest_version
    assert installed_version("doodle4d") == manifest_version, "reinstall: pip install -e ."


def test_every_path_either_zip_holds_is_the_packages(listing_zip, tmp_path):
    self_hosted = build.build(tmp_path)
    expected = ["blender_manifest.toml", *(name for _, name in build.package_files())]
    assert _zip_names(self_hosted) == expected
    listing = [name for name in expected if name not in build.LISTING_LEAVES_OUT]
    assert _zip_names(listing_zip) == listing
    assert build.LISTING_LEAVES_OUT <= set(expected), "a left-out file is not in the package"
    for name in expected:
        assert not name.startswith(("/", "..")) and "__pycache__" not in name and not name.endswith(".pyc")
        rooms = {*build.PACKAGES, "batch", "backend", "bake", "blender_data", "properties"}
        assert name.split("/")[0] in rooms or "/" not in name, name


def test_the_listing_builds_network_permission_names_only_the_ray_runner():
    listing = tomllib.loads(build.manifest_text(listing=True))["permissions"]
    assert listing["network"] == build.LISTING_NETWORK and "Ray" in listing["network"]
    assert "Download models" in tomllib.loads(build.manifest_text())["permissions"]["network"]


def test_the_listing_build_has_no_code_that_installs_packages_or_downloads(listing_zip, tmp_path):
    assert fetching_code(listing_zip) == {}
    # The same check sees what the self-hosted build does: pip in a subprocess, hub downloads.
    found = fetching_code(build.build(tmp_path))
    assert set(found) == {"backend/install.py", "core/models/download.py"}, found
    assert any("Popen" in call for call in found["backend/install.py"])
    assert any("snapshot_download" in call for call in found["core/models/download.py"])


def test_the_setup_command_makes_a_backend_and_fetches_the_hub_models():
    command = setup_command("linux", "CPU", "/home/me/backend", ["a/b"], "/data/models")
    assert command == (
        "python3.11 -m venv /home/me/backend"
        " && /home/me/backend/bin/python -m pip install torch --index-url https://download.pytorch.org/whl/cpu"
        f" && /home/me/backend/bin/python -m pip install {' '.join(BACKEND_REQUIREMENTS)}"
        " && /home/me/backend/bin/hf download a/b --cache-dir /data/models"
    )
    windows = setup_command("win32", "GPU", r"C:\Users\Me Too\backend")
    assert windows.startswith(
        r'py -3.11 -m venv "C:\Users\Me Too\backend" && "C:\Users\Me Too\backend\Scripts'
    )
    assert "cu128" in windows and "hf" not in windows.split("&&")[-1]


@pytest.mark.blender
@pytest.mark.slow
def test_both_builds_pass_blenders_validator(extension_zip, listing_zip):
    for archive in (extension_zip, listing_zip):
        build.validate(archive, None)


def blender_env(tmp_path: Path) -> dict:
    return dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), OMP_NUM_THREADS="1")


def _newer(version: str) -> str:
    major, minor, patch = version.split(".")
    return f"{major}.{minor}.{int(patch) + 1}"


@pytest.mark.blender
@pytest.mark.slow
def test_the_repository_installs_and_updates_the_extension_keeping_presets_and_preferences(
    tmp_path, blender_python, extension_repository
):
    """build.py's repository as a file:// URL: synced, installed and enabled, its operators
    registered; a newer version built into it is offered and installed over the old one."""
    listing = json.loads((extension_repository / "index.json").read_text())["data"]
    zipped = next(extension_repository.glob("*.zip"))
    assert [(p["id"], p["archive_url"], p["archive_size"]) for p in listing] == [
        ("doodle4d", f"./{zipped.name}", zipped.stat().st_size)
    ]
    assert zipped.name in (extension_repository / "index.html").read_text(), "the HTML page lists no zip"
    repo = shutil.copytree(extension_repository, tmp_path / "repo")
    newer = _newer(build.manifest()["version"])
    args = [repo, ROOT / "build.py", newer]
    run_blender_script(blender_python, SCRIPTS / "repository_update.py", *args, env=blender_env(tmp_path))


@pytest.mark.blender
@pytest.mark.slow
def test_the_listing_build_refuses_generate_without_a_backend_and_imports_bakes_exports(
    tmp_path, blender_python, listing_zip
):
    """No Install Backend or Download Models, a setup command instead, a worker that never goes
    online; Generate refuses in one sentence naming what to run; Import, Bake and Export work."""
    document = tmp_path / "sketch.json"
    moving_sketch().save(document)
    args = [listing_zip, document, tmp_path]
    run_blender_script(blender_python, SCRIPTS / "listing_build.py", *args, env=blender_env(tmp_path))
