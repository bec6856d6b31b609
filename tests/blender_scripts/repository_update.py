"""Run in a fresh process (BLENDER_USER_RESOURCES points at an empty folder): the extension as a
user gets it from a self-hosted repository, through Blender's own extension machinery. Add the
repository folder build.py wrote as a file:// URL, sync it, install and enable 4-Doodle from it;
set a preference and save a preset; publish a newer version into the same folder with build.py,
sync again, see it offered as an update, install it over the old one, and find the preference and
the preset kept. Where this Python has no torch, Generate with no backend set refuses first.
Each check asserts with a message; prints ``OK`` at the end.

argv: the repository folder, build.py, the newer version
"""

import importlib.util
import runpy
import sys
from pathlib import Path

import bpy

repo_folder, build_py, newer = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
OPERATORS = ["generate", "animate", "cancel", "bake", "export_sketch", "import_sketch", "export_motion",
             "preset_add", "check_backend", "install_backend", "download_models"]  # fmt: skip

# Installing from a repository needs online access in Blender (a file:// sync does not): the user
# allows it once, in Preferences > System > Network or when Blender asks.
bpy.context.preferences.system.use_online_access = True
repos = bpy.context.preferences.extensions.repos
repo = repos.new(name="4-Doodle", module="doodle4d_repo", remote_url=repo_folder.as_uri())
where = {"repo_directory": repo.directory, "repo_index": list(repos).index(repo)}
bpy.context.preferences.extensions.active_repo = where["repo_index"]  # what updates
MODULE = "bl_ext.doodle4d_repo.doodle4d"


def failed(error):
    raise AssertionError(f"the extension machinery failed: {error}")


def listed_version(remote: bool) -> str | None:
    """The version the repository lists (remote) or the one installed from it (local)."""
    import bl_pkg  # Blender's extension machinery, importable once bpy is

    store = bl_pkg.repo_cache_store_ensure()
    ensure = store.pkg_manifest_from_remote_ensure if remote else store.pkg_manifest_from_local_ensure
    packages = next(ensure(error_fn=failed, directory_subset={repo.directory}, check_files=not remote))
    return str(packages["doodle4d"].version) if packages and "doodle4d" in packages else None


def installed_version() -> str:
    manifest = Path(repo.directory) / "doodle4d" / "blender_manifest.toml"
    return next(line for line in manifest.read_text().splitlines() if line.startswith("version ="))


assert bpy.ops.extensions.repo_sync(**where) == {"FINISHED"}, "syncing the repository failed"
first = listed_version(remote=True)
assert first is not None, f"the repository at {repo.remote_url} does not list doodle4d"
assert listed_version(remote=False) is None, "doodle4d is installed before it was installed"
done = bpy.ops.extensions.package_install(**where, pkg_id="doodle4d", enable_on_install=True)
assert done == {"FINISHED"}, f"installing from the repository gave {done}"
assert MODULE in bpy.context.preferences.addons, f"{MODULE} is not enabled after installing"
missing = [name for name in OPERATORS if not hasattr(bpy.types, f"DOODLE4D_OT_{name}")]
assert not missing, f"operators not registered: {missing}"
assert installed_version() == f'version = "{first}"', f"{installed_version()}, listed {first!r}"

if importlib.util.find_spec("torch") is None:  # a stock Blender's Python (here: the 4.5 module)
    try:
        bpy.ops.doodle4d.generate(prompt="a horse")
    except RuntimeError as exc:  # an operator's error report reaches a script as a RuntimeError
        text = str(exc).strip().removeprefix("Error:").strip()
    else:
        raise AssertionError("Generate ran with no backend")
    expected = sys.modules[f"{MODULE}.preferences"].NO_BACKEND[True]
    assert text == expected and "Install Backend" in text, f"Generate with no backend said {text!r}"

bpy.context.preferences.addons[MODULE].preferences.backend_python = "/opt/backend/bin/python"
assert bpy.ops.doodle4d.preset_add(name="My Look") == {"FINISHED"}
preset = Path(bpy.utils.preset_paths("doodle4d")[0]) / "My_Look.py"
assert preset.is_file(), f"the preset was not saved at {preset}"

# The maintainer publishes a newer version into the same folder; Blender offers it as an update.
runpy.run_path(build_py)["repository"](repo_folder, version=newer)
assert bpy.ops.extensions.repo_sync(**where) == {"FINISHED"}, "syncing the repository again failed"
listed = listed_version(remote=True)
assert listed == newer, f"the repository lists {listed}, not {newer}"
assert listed_version(remote=False) == first, "the installed version changed before updating"
assert bpy.ops.extensions.package_upgrade_all(use_active_only=True) == {"FINISHED"}, "updating failed"
assert installed_version() == f'version = "{newer}"', f"after updating: {installed_version()}"
assert listed_version(remote=False) == newer, "Blender does not see the update as installed"
assert MODULE in bpy.context.preferences.addons, f"{MODULE} is not enabled after updating"
prefs = bpy.context.preferences.addons[MODULE].preferences
assert prefs.backend_python == "/opt/backend/bin/python", f"the preference was lost: {prefs.backend_python!r}"
assert preset.is_file(), "the update removed the user's preset"
missing = [name for name in OPERATORS if not hasattr(bpy.types, f"DOODLE4D_OT_{name}")]
assert not missing, f"operators not registered after updating: {missing}"
print("OK")
