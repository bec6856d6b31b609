"""Add-on preferences: which Python runs the core (the "backend"), installing one, and the models.

A stock Blender has no torch, so the core runs in a worker process with a Python that has torch
and diffusers: either one the user points at, or one installed into this extension's user folder
(``bpy.utils.extension_path_user``) with *Install Backend*. The models folder is the Hugging Face
cache the worker downloads hub models into and loads them from; *Download Models* fills it
ahead of a job. Going online (pip, the hub) is refused while Blender's *Allow Online Access* is off.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import bpy
from bpy.props import EnumProperty, StringProperty

from .core.worker.protocol import Download, Downloaded, Progress, Stage
from .operators import worker_client
from .operators.backend_install import LOG_NAME, BackendInstall, install_steps, venv_python
from .operators.worker_client import (
    WorkerFailed,
    WorkerJob,
    download_status_text,
    downloaded_text,
    probe_backend,
)

PACKAGE = __package__
GPU_NAME = "GPU (Metal)" if sys.platform == "darwin" else "GPU (CUDA)"
GPU_DESCRIPTION = (
    "torch with Metal (MPS), PyPI's default macOS wheel"
    if sys.platform == "darwin"
    else "torch for NVIDIA GPUs (CUDA 12.8 wheels)"
)
TICK_S = 0.5
INSTALL_OFFLINE = (
    "Online access is off: allow it in Preferences > System > Network to install the backend, or point "
    "4-Doodle at a Python that has torch and diffusers."
)
DOWNLOAD_OFFLINE = (
    "Online access is off: allow it in Preferences > System > Network to download models, or set the "
    "models to local folders."
)
# The install or download this Blender runs now: one of each at a time.
_RUNNING: dict[str, bpy.types.Operator | None] = {"install": None, "download": None}


def _prefs(context=None):
    return (context or bpy.context).preferences.addons[PACKAGE].preferences


def backend_folder(create: bool = False) -> Path:
    """Where *Install Backend* makes the environment: the extension's user folder."""
    return Path(bpy.utils.extension_path_user(PACKAGE, path="backend", create=create))


def installed_backend_python() -> Path:
    return venv_python(backend_folder(), sys.platform)


def backend_python() -> str:
    """The configured backend, else the installed one, else this Python (works when it has torch)."""
    prefs = _prefs()
    if prefs.backend_python:
        return bpy.path.abspath(prefs.backend_python)
    installed = installed_backend_python()
    return str(installed) if installed.exists() else sys.executable


def worker_environment() -> dict[str, str]:
    """What every worker adds to Blender's environment: the models folder as ``HF_HUB_CACHE``,
    and ``HF_HUB_OFFLINE=1`` while online access is off."""
    addon = bpy.context.preferences.addons.get(PACKAGE)
    folder = addon.preferences.models_folder if addon is not None else ""
    return worker_client.worker_environment(bpy.path.abspath(folder) if folder else "", bpy.app.online_access)


worker_client.set_environment(worker_environment)


def download_status() -> str:
    """The models download's status line ("downloading owner/name (model 1 of 2): 1.2 GB of
    4.9 GB", then how it ended); empty before any download. For the panel to show."""
    addon = bpy.context.preferences.addons.get(PACKAGE)
    return addon.preferences.models_status if addon is not None else ""


def download_running() -> bool:
    return _RUNNING["download"] is not None


def _redraw_preferences() -> None:
    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas if window.screen else ():
            if area.type in {"PREFERENCES", "VIEW_3D"}:
                area.tag_redraw()


class _SteppedOperator:
    """A job done in ticks: from a timer while Blender has a UI, so it stays responsive for the
    minutes pip or a download take, and at once, blocking, in background mode
    (``bpy.app.background``), where timers never fire. Subclasses say how to begin, tick, end."""

    slot = ""

    def begin(self, context) -> bool:
        """Set the job up; False (after reporting why) refuses it."""
        raise NotImplementedError

    def tick(self, context) -> bool:
        """Move the job on without waiting; True once it is over."""
        raise NotImplementedError

    def end(self, context) -> tuple[str, str]:
        """The report once it is over: (level, one sentence)."""
        raise NotImplementedError

    def stop(self) -> None:
        """End the job's subprocess now."""
        raise NotImplementedError

    def _tick(self, context) -> bool:
        try:
            return self.tick(context)
        except BaseException:  # a bug must not leave the slot taken and a subprocess running on
            self.cancel(context)
            raise

    def cancel(self, context) -> None:
        """Blender ends the modal run (a file loads, the window closes): stop the job with it."""
        self.stop()
        _RUNNING[self.slot] = None

    def execute(self, context):
        if _RUNNING[self.slot] is not None:
            self.report({"ERROR"}, f"4-Doodle is already running a {self.slot}; wait for it to end.")
            return {"CANCELLED"}
        if not self.begin(context):
            return {"CANCELLED"}
        _RUNNING[self.slot] = self
        if bpy.app.background or context.window is None:
            while not self._tick(context):
                time.sleep(0.2)
            return self._finish(context)
        self._timer = context.window_manager.event_timer_add(TICK_S, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        over = self._tick(context)
        _redraw_preferences()
        if not over:
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        return self._finish(context)

    def _finish(self, context):
        _RUNNING[self.slot] = None
        level, text = self.end(context)
        self.report({level}, text)
        return {"FINISHED"} if level == "INFO" else {"CANCELLED"}


class DOODLE4D_OT_check_backend(bpy.types.Operator):
    """Ask the backend Python what it has: torch version, devices and the models folder"""

    bl_idname = "doodle4d.check_backend"
    bl_label = "Check Backend"

    def execute(self, context):
        prefs = _prefs(context)
        try:
            info = probe_backend(backend_python())
        except RuntimeError as exc:
            prefs.backend_status = str(exc)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        prefs.backend_status = (
            f"torch {info.torch}, diffusers {info.diffusers or 'missing'}, "
            f"devices: {', '.join(info.devices)}, models in {info.models or 'no hub client'}"
        )
        self.report({"INFO"}, prefs.backend_status)
        return {"FINISHED"}


class DOODLE4D_OT_install_backend(_SteppedOperator, bpy.types.Operator):
    """Create a Python environment with torch and diffusers in this extension's user folder"""

    bl_idname = "doodle4d.install_backend"
    bl_label = "Install Backend"
    slot = "install"

    flavour: EnumProperty(
        name="Torch",
        items=[("GPU", GPU_NAME, GPU_DESCRIPTION), ("CPU", "CPU", "torch for the processor only")],
        default="GPU",
    )
    # For scripts and tests, not the UI: where to install and what, instead of the defaults.
    target: StringProperty(
        name="Folder",
        description="The folder to make the environment in; empty: the extension's user folder",
        subtype="DIR_PATH",
        options={"HIDDEN", "SKIP_SAVE"},
    )
    packages: StringProperty(
        name="Packages",
        description="Requirements to install, separated by spaces, instead of torch and the core's packages",
        options={"HIDDEN", "SKIP_SAVE"},
    )

    def begin(self, context) -> bool:
        if not bpy.app.online_access:
            self.report({"ERROR"}, INSTALL_OFFLINE)
            return False
        self._target = Path(bpy.path.abspath(self.target)) if self.target else backend_folder(create=True)
        steps = install_steps(sys.executable, self._target, sys.platform, self.flavour, self.packages.split())
        try:
            self._install = BackendInstall(steps, self._target / LOG_NAME)
        except OSError as exc:
            self.report(
                {"ERROR"},
                f"Cannot write to {self._target} ({exc.strerror}): choose a folder you can write to.",
            )
            return False
        self._shown = ""
        return True

    def tick(self, context) -> bool:
        over = self._install.advance()
        if not over and self._install.status != self._shown:
            self._shown = _prefs(context).backend_status = self._install.status
            if bpy.app.background:  # a headless install says what it is doing
                print(f"4-Doodle: installing the backend, {self._shown}", flush=True)
        return over

    def stop(self) -> None:
        self._install.stop()

    def end(self, context) -> tuple[str, str]:
        error = self._install.error
        text = error or f"Backend installed in {self._target}; press Check Backend to see what it has."
        _prefs(context).backend_status = text
        return ("ERROR", text) if error else ("INFO", text)


class DOODLE4D_OT_download_models(_SteppedOperator, bpy.types.Operator):
    """Download the panel's image and video models into the models folder, with progress
    (Esc stops it; it resumes where it stopped)"""

    bl_idname = "doodle4d.download_models"
    bl_label = "Download Models"
    slot = "download"

    def begin(self, context) -> bool:
        if not bpy.app.online_access:
            self.report({"ERROR"}, DOWNLOAD_OFFLINE)
            return False
        s = context.scene.doodle4d
        models = [
            bpy.path.abspath(ref) if ref.startswith("//") else ref for ref in (s.image_model, s.video_model)
        ]
        models = list(dict.fromkeys(ref.strip() for ref in models if ref.strip()))
        if not models:
            self.report(
                {"ERROR"}, "No models are set: enter the image and video models in the 4-Doodle panel."
            )
            return False
        try:
            self._job = WorkerJob(backend_python(), Download(models=models))
        except RuntimeError as exc:
            self.report({"ERROR"}, str(exc))
            return False
        self._outcome: tuple[str, str] | None = None
        _prefs(context).models_status = "starting the download"
        return True

    def tick(self, context) -> bool:
        prefs = _prefs(context)

        def progress(message: Progress) -> None:
            if message.stage == Stage.DOWNLOAD:
                prefs.models_status = download_status_text(message)
                if bpy.app.background:
                    print(f"4-Doodle: {prefs.models_status}", flush=True)

        try:
            answer = self._job.step(progress, answers=(Downloaded.kind,))
        except WorkerFailed as exc:  # its error, or its exit (after Esc: the outcome is said)
            self._outcome = self._outcome or ("ERROR", str(exc))
            return True
        if answer is not None:
            self._outcome = ("INFO", downloaded_text(answer))
        return answer is not None

    def modal(self, context, event):
        if event.type == "ESC" and _RUNNING["download"] is self:
            self.stop()  # the hub client keeps the partial files: the next download resumes
            self._outcome = ("WARNING", "Download stopped; press Download Models again to resume it.")
        return super().modal(context, event)

    def stop(self) -> None:
        self._job.kill()

    def end(self, context) -> tuple[str, str]:
        level, text = self._outcome
        _prefs(context).models_status = text
        return level, text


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

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "backend_python")
        row = layout.row()
        row.operator(DOODLE4D_OT_check_backend.bl_idname, icon="CHECKMARK")
        row.operator_menu_enum(
            DOODLE4D_OT_install_backend.bl_idname, "flavour", text="Install Backend", icon="IMPORT"
        )
        layout.label(text=f"Using: {backend_python()}")
        layout.label(text=self.backend_status)
        layout.separator()
        layout.prop(self, "models_folder")
        layout.operator(DOODLE4D_OT_download_models.bl_idname, icon="IMPORT")
        if self.models_status:
            layout.label(text=self.models_status)
        if not bpy.app.online_access:
            layout.label(
                text="Online access is off: installing and model downloads are disabled.", icon="ERROR"
            )


classes = (
    DOODLE4D_OT_check_backend,
    DOODLE4D_OT_install_backend,
    DOODLE4D_OT_download_models,
    Doodle4DPreferences,
)
