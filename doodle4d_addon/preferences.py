"""Add-on preferences: which Python runs the core (the "backend"), how to get one, and the models.

A stock Blender has no torch, so the core runs in a worker process with a Python that has torch
and diffusers: one the user points at or, in the self-hosted build, one installed into this
extension's user folder (``bpy.utils.extension_path_user``) with *Install Backend* (``operators/online.py``).
The models folder is the Hugging Face cache the worker loads hub models from. The listing build
for extensions.blender.org installs and downloads nothing (build.py ``--listing`` leaves
``operators/online.py`` out): the preferences show the one command that makes a backend and fetches the
panel's models, and the worker never goes online (``HF_HUB_OFFLINE=1``).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import bpy
from bpy.props import StringProperty

from .backend import worker_client
from .backend.requirements import setup_command, venv_python
from .core.errors import Doodle4DError

PACKAGE = __package__
ONLINE = importlib.util.find_spec(f"{PACKAGE}.operators.online") is not None
"""True in the self-hosted build (Install Backend, Download Models); False in the listing build."""
GPU_NAME = "GPU (Metal)" if sys.platform == "darwin" else "GPU (CUDA)"
GPU_DESCRIPTION = (
    "torch with Metal (MPS), PyPI's default macOS wheel"
    if sys.platform == "darwin"
    else "torch for NVIDIA GPUs (CUDA 12.8 wheels)"
)
FLAVOUR_ITEMS = [("GPU", GPU_NAME, GPU_DESCRIPTION), ("CPU", "CPU", "torch for the processor only")]
NO_BACKEND = {
    True: "No backend Python is set: press Install Backend in Preferences > Add-ons > 4-Doodle, or set "
    "Backend Python there to a Python with torch and diffusers.",
    False: "No backend Python is set: run the command that Copy Setup Command (Preferences > Add-ons > "
    "4-Doodle) puts on the clipboard, then set Backend Python there to the Python it makes.",
}


def _prefs(context=None):
    return (context or bpy.context).preferences.addons[PACKAGE].preferences


def backend_folder(create: bool = False) -> Path:
    """Where *Install Backend* makes the environment, and the setup command's default: the
    extension's user folder."""
    return Path(bpy.utils.extension_path_user(PACKAGE, path="backend", create=create))


def installed_backend_python() -> Path:
    return venv_python(backend_folder(), sys.platform)


def backend_python() -> str:
    """The configured backend, else the installed one, else (self-hosted build) this Python when it
    has torch (the bpy module in a torch environment); with none, a :class:`Doodle4DError` saying
    what to do. The listing build runs only the backend the user set."""
    prefs = _prefs()
    if prefs.backend_python:
        return bpy.path.abspath(prefs.backend_python)
    installed = installed_backend_python()
    if installed.exists():
        return str(installed)
    if ONLINE and importlib.util.find_spec("torch") is not None:
        return sys.executable
    raise Doodle4DError(NO_BACKEND[ONLINE])


def backend_shown() -> str:
    """The backend in words for the preferences: its path, or that none is set."""
    try:
        return backend_python()
    except Doodle4DError:
        return "none yet"


def worker_environment() -> dict[str, str]:
    """What every worker adds to Blender's environment: the models folder as ``HF_HUB_CACHE``,
    and ``HF_HUB_OFFLINE=1`` while online access is off, and always in the listing build."""
    addon = bpy.context.preferences.addons.get(PACKAGE)
    folder = addon.preferences.models_folder if addon is not None else ""
    online = ONLINE and bpy.app.online_access
    return worker_client.worker_environment(bpy.path.abspath(folder) if folder else "", online)


worker_client.set_environment(worker_environment)


def download_status() -> str:
    """The models download's status line ("downloading owner/name (model 1 of 2): 1.2 GB of
    4.9 GB", then how it ended); empty before any download. For the panel to show."""
    addon = bpy.context.preferences.addons.get(PACKAGE)
    return addon.preferences.models_status if addon is not None else ""


def _redraw_preferences() -> None:
    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas if window.screen else ():
            if area.type in {"PREFERENCES", "VIEW_3D"}:
                area.tag_redraw()


def backend_setup_command(context, flavour: str) -> str:
    """The setup command for this platform: a backend in the extension's user folder, and the
    panel's hub models (not local folders or files) into the models folder or the default cache."""
    from .core.models.loading import REPO_ID

    s = context.scene.doodle4d
    refs = [ref.strip() for ref in (s.image_model, s.video_model)]
    hub = [ref for ref in dict.fromkeys(refs) if REPO_ID.match(ref) and not Path(ref).expanduser().exists()]
    folder = _prefs(context).models_folder
    cache = bpy.path.abspath(folder) if folder else ""
    return setup_command(sys.platform, flavour, str(backend_folder()), hub, cache)


class Doodle4DPreferences(bpy.types.AddonPreferences):
    bl_idname = PACKAGE

    backend_python: StringProperty(
        name="Backend Python",
        description="A Python with torch and diffusers that runs the core; empty: the installed backend",
        subtype="FILE_PATH",
        default="",
    )
    backend_status: StringProperty(name="Status", default="not checked")
    models_folder: StringProperty(
        name="Models Folder",
        description="The Hugging Face cache the worker downloads hub models into and loads them from "
        "(HF_HUB_CACHE); empty: the default cache (~/.cache/huggingface/hub, or HF_HUB_CACHE / HF_HOME)",
        subtype="DIR_PATH",
        default="",
    )
    models_status: StringProperty(name="Models", default="")
    setup_command: StringProperty(
        name="Setup Command",
        description="What Copy Setup Command copied: run it in a terminal (Ctrl+C over the field copies it)",
        default="",
        options={"SKIP_SAVE"},
    )

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "backend_python")
        row = layout.row()
        row.operator("doodle4d.check_backend", icon="CHECKMARK")
        if ONLINE:
            row.operator_menu_enum(
                "doodle4d.install_backend", "flavour", text="Install Backend", icon="IMPORT"
            )
        else:
            row.operator_menu_enum(
                "doodle4d.copy_setup_command",
                "flavour",
                text="Copy Setup Command",
                icon="COPYDOWN",
            )
        layout.label(text=f"Using: {backend_shown()}")
        layout.label(text=self.backend_status)
        if not ONLINE:
            if self.setup_command:
                layout.prop(self, "setup_command")
            layout.label(text="This build installs and downloads nothing: run the copied command in a")
            layout.label(text=f"terminal, then set Backend Python to {installed_backend_python()}.")
        layout.separator()
        layout.prop(self, "models_folder")
        if ONLINE:
            layout.operator("doodle4d.download_models", icon="IMPORT")
        if self.models_status:
            layout.label(text=self.models_status)
        if ONLINE and not bpy.app.online_access:
            layout.label(
                text="Online access is off: installing and model downloads are disabled.", icon="ERROR"
            )


classes = (Doodle4DPreferences,)
"""The preferences' class; its buttons' operators are ``operators.backend_check``'s (and, in the
self-hosted build, ``operators.online``'s)."""
