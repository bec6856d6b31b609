"""Add-on preferences: which Python runs the core (the "backend"), and installing one.

A stock Blender has no torch, so the core runs in a worker process with a Python that has torch
and diffusers: either one the user points at, or one installed into this extension's user folder
(``bpy.utils.extension_path_user``) with the Install button.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import bpy
from bpy.props import EnumProperty, StringProperty

PACKAGE = __package__
BACKEND_REQUIREMENTS = [
    "numpy",
    "trimesh",
    "pillow",
    "tqdm",
    "matplotlib",
    "usd-core",
    "pygltflib",
    "diffusers",
    "transformers",
    "accelerate",
    "safetensors",
]
TORCH_INDEX = {
    "CPU": "https://download.pytorch.org/whl/cpu",
    "CUDA": "https://download.pytorch.org/whl/cu128",
}


def package_root() -> Path:
    """The folder that holds ``core/`` (the extension's own folder)."""
    return Path(__file__).resolve().parent


def installed_backend_python() -> Path:
    folder = Path(bpy.utils.extension_path_user(PACKAGE, path="backend", create=False))
    return folder / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def backend_python() -> str:
    """The configured backend, else the installed one, else this Python (works when it has torch)."""
    prefs = bpy.context.preferences.addons[PACKAGE].preferences
    if prefs.backend_python:
        return bpy.path.abspath(prefs.backend_python)
    installed = installed_backend_python()
    return str(installed) if installed.exists() else sys.executable


class DOODLE4D_OT_check_backend(bpy.types.Operator):
    """Ask the backend Python what it has: torch version and devices"""

    bl_idname = "doodle4d.check_backend"
    bl_label = "Check Backend"

    def execute(self, context):
        from .operators.worker_client import probe_backend

        prefs = context.preferences.addons[PACKAGE].preferences
        try:
            info = probe_backend(backend_python(), package_root())
        except RuntimeError as exc:
            prefs.backend_status = str(exc)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        prefs.backend_status = (
            f"torch {info['torch']}, diffusers {info.get('diffusers') or 'missing'}, "
            f"devices: {', '.join(info['devices'])}"
        )
        self.report({"INFO"}, prefs.backend_status)
        return {"FINISHED"}


class DOODLE4D_OT_install_backend(bpy.types.Operator):
    """Create a Python environment with torch and diffusers in this extension's user folder"""

    bl_idname = "doodle4d.install_backend"
    bl_label = "Install Backend"

    flavour: EnumProperty(
        name="Torch",
        items=[("CPU", "CPU", "torch for the processor"), ("CUDA", "CUDA", "torch for NVIDIA GPUs")],
        default="CUDA",
    )

    def execute(self, context):
        if not bpy.app.online_access:
            self.report(
                {"ERROR"},
                "Online access is off: allow it in Preferences > System > Network to install the backend, "
                "or point 4-Doodle at a Python that has torch and diffusers.",
            )
            return {"CANCELLED"}
        target = installed_backend_python().parents[1]
        target.mkdir(parents=True, exist_ok=True)
        python = str(installed_backend_python())
        self._steps = [
            [sys.executable, "-m", "venv", str(target)],
            [python, "-m", "pip", "install", "--upgrade", "pip"],
            [python, "-m", "pip", "install", "torch", "--index-url", TORCH_INDEX[self.flavour]],
            [python, "-m", "pip", "install", *BACKEND_REQUIREMENTS],
        ]
        self._process = None
        self._target = target
        self._log = target / "install.log"
        # pip runs for minutes: step through it from a timer so Blender stays responsive.
        self._timer = context.window_manager.event_timer_add(0.5, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        if self._process is not None:
            if self._process.poll() is None:
                return {"PASS_THROUGH"}
            if self._process.returncode != 0:
                last = self._log.read_text(errors="replace").strip().splitlines()[-1:] or ["no output"]
                return self._finish(context, {"ERROR"}, f"Installing the backend failed: {last[0]}")
        if not self._steps:
            return self._finish(context, {"INFO"}, f"Backend installed in {self._target}")
        step = self._steps.pop(0)
        context.preferences.addons[PACKAGE].preferences.backend_status = f"installing: {' '.join(step[2:5])}"
        with open(self._log, "a", encoding="utf-8") as log:  # a file, so a chatty pip never blocks
            self._process = subprocess.Popen(step, stdout=log, stderr=subprocess.STDOUT)
        return {"PASS_THROUGH"}

    def _finish(self, context, level, message):
        context.window_manager.event_timer_remove(self._timer)
        context.preferences.addons[PACKAGE].preferences.backend_status = message
        self.report(level, message)
        return {"FINISHED"} if "INFO" in level else {"CANCELLED"}


class Doodle4DPreferences(bpy.types.AddonPreferences):
    bl_idname = PACKAGE

    backend_python: StringProperty(
        name="Backend Python",
        description="A Python with torch and diffusers that runs the core; empty: the installed backend",
        subtype="FILE_PATH",
        default="",
    )
    backend_status: StringProperty(name="Status", default="not checked")

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "backend_python")
        row = layout.row()
        row.operator(DOODLE4D_OT_check_backend.bl_idname, icon="CHECKMARK")
        row.operator(DOODLE4D_OT_install_backend.bl_idname, icon="IMPORT")
        layout.label(text=f"Using: {backend_python()}")
        layout.label(text=self.backend_status)
        if not bpy.app.online_access:
            layout.label(
                text="Online access is off: installing and model downloads are disabled.", icon="ERROR"
            )


classes = (DOODLE4D_OT_check_backend, DOODLE4D_OT_install_backend, Doodle4DPreferences)
