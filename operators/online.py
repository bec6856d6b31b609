"""What the self-hosted build does online when the user presses it: *Install Backend* (a virtual
environment with torch and diffusers, made with pip in this extension's user folder) and *Download
Models* (the panel's models into the models folder). Both are refused while Blender's *Allow Online
Access* is off. The listing build for extensions.blender.org leaves this module out (build.py
``--listing``): its users run the setup command the preferences show instead.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import bpy
from bpy.props import EnumProperty, StringProperty

from ..backend.install import LOG_NAME, BackendInstall, install_steps
from ..backend.worker_client import WorkerFailed, WorkerJob, download_status_text, downloaded_text
from ..core.config.stages import Stage
from ..core.errors import Doodle4DError
from ..core.worker.protocol import Download, Downloaded, Progress
from ..preferences import FLAVOUR_ITEMS, _prefs, _redraw_preferences, backend_folder, backend_python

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


class DOODLE4D_OT_install_backend(_SteppedOperator, bpy.types.Operator):
    """Create a Python environment with torch and diffusers in this extension's user folder"""

    bl_idname = "doodle4d.install_backend"
    bl_label = "Install Backend"
    slot = "install"

    flavour: EnumProperty(name="Torch", items=FLAVOUR_ITEMS, default="GPU")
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
        except (Doodle4DError, RuntimeError) as exc:  # no backend set, or it cannot start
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
            assert isinstance(answer, Downloaded)  # the one answer it waits for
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


classes = (DOODLE4D_OT_install_backend, DOODLE4D_OT_download_models)
