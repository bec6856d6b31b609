"""In a fresh Blender (BLENDER_USER_RESOURCES points at an empty folder): the preferences' Install
Backend and Download Models operators, for real. Install Backend runs its steps (venv, pip,
packages) against the package index this machine reaches, into a temporary folder, with a small
requirement set instead of torch; Download Models runs the worker's download request. Online
access is turned on the way a user does (Preferences > System > Network, which the bpy module's
``bpy.app.online_access`` follows). Each check asserts with a message; prints ``OK`` at the end.

argv: zip, backend python (for the worker), a scratch folder
"""

import subprocess
import sys
from pathlib import Path

import bpy

zip_path, python, scratch = sys.argv[1], sys.argv[2], Path(sys.argv[3])
MODULE = "bl_ext.user_default.doodle4d"
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
prefs = bpy.context.preferences.addons[MODULE].preferences
prefs.backend_python = python
target = scratch / "backend"


def refused(call, **kwargs) -> str:
    """The one sentence an operator reports when it fails (bpy.ops raises it as RuntimeError)."""
    try:
        call(**kwargs)
    except RuntimeError as exc:
        text = str(exc).strip()
        return text.removeprefix("Error:").strip()
    raise AssertionError(f"{call} did not fail with {kwargs}")


# --- Online access off (the default): both refuse, in one sentence, and nothing is made ----------
assert not bpy.app.online_access, "online access is on in a factory-fresh Blender"
text = refused(bpy.ops.doodle4d.install_backend, target=str(target), packages="six")
assert text.startswith("Online access is off") and "\n" not in text, text
assert not target.exists(), "a refused install made its folder"
text = refused(bpy.ops.doodle4d.download_models)
assert text.startswith("Online access is off") and "\n" not in text, text

bpy.context.preferences.system.use_online_access = True
assert bpy.app.online_access, "bpy.app.online_access does not follow Preferences > System > Network"

# --- Install Backend: every step for real, with `six` in place of torch and the core's packages --
done = bpy.ops.doodle4d.install_backend(target=str(target), packages="six")
assert done == {"FINISHED"}, f"installing gave {done}: {prefs.backend_status}"
assert prefs.backend_status.startswith(f"Backend installed in {target}"), prefs.backend_status
log = (target / "install.log").read_text()
for step in (
    "step 1 of 3: creating the environment",
    "step 2 of 3: updating pip",
    "step 3 of 3: installing six",
):
    assert f"=== {step}" in log, f"the log has no {step!r}:\n{log[-2000:]}"
venv_python = target / ("Scripts/python.exe" if sys.platform == "win32" else "bin/python")
check = subprocess.run(
    [str(venv_python), "-c", "import six, sys; print(sys.prefix)"], capture_output=True, text=True
)
assert check.returncode == 0, f"six does not import in the new environment: {check.stderr}"
assert Path(check.stdout.strip()).resolve() == target.resolve(), f"{venv_python} is not a venv in {target}"

# --- A package that does not exist: one sentence with the step and the log's path ------------------
text = refused(bpy.ops.doodle4d.install_backend, target=str(target), packages="doodle4d-no-such-package-xyz")
log_path = target / "install.log"
assert "\n" not in text, f"not one line: {text!r}"
assert "failed at step 3 of 3: installing doodle4d-no-such-package-xyz" in text, text
assert "No matching distribution found for doodle4d-no-such-package-xyz" in text, text
assert text.endswith(f"the full output is in {log_path}."), text
assert prefs.backend_status == text, f"the preferences show {prefs.backend_status!r}, not the failure"

# --- Download Models: local references are already there -----------------------------------------
models = scratch / "models"
prefs.models_folder = str(models)
local_folder = scratch / "my-sd"
local_folder.mkdir()
local_file = scratch / "my-video.safetensors"
local_file.write_bytes(b"")
settings = bpy.context.scene.doodle4d
settings.image_model, settings.video_model = str(local_folder), str(local_file)
done = bpy.ops.doodle4d.download_models()
assert done == {"FINISHED"}, f"downloading local models gave {done}: {prefs.models_status}"
expected = f"Models ready: {local_folder} (already local), {local_file} (already local)."
assert prefs.models_status == expected, prefs.models_status
download_status = sys.modules[MODULE + ".preferences"].download_status
assert download_status() == expected, f"download_status() says {download_status()!r}"

# --- A hub id that is not cached, with the hub client offline (HF_HUB_OFFLINE=1 from the test) ----
settings.image_model = "nobody/doodle4d-not-cached"
text = refused(bpy.ops.doodle4d.download_models)
assert "\n" not in text, f"not one line: {text!r}"
assert text.startswith("The model 'nobody/doodle4d-not-cached' is not in the models folder"), text
assert prefs.models_status == text, prefs.models_status

# --- The models folder reaches the worker as HF_HUB_CACHE (Check Backend asks the worker) ---------
done = bpy.ops.doodle4d.check_backend()
assert done == {"FINISHED"}, f"Check Backend gave {done}: {prefs.backend_status}"
assert prefs.backend_status.endswith(f"models in {models}"), prefs.backend_status
print("OK")
