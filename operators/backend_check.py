"""The preferences' backend buttons: *Check Backend* (ask the backend Python what it has) and, in the
listing build, *Copy Setup Command* (the one command that makes a backend and fetches the models)."""

from __future__ import annotations

import bpy
from bpy.props import EnumProperty

from ..backend.worker_client import probe_backend
from ..core.errors import Doodle4DError
from ..preferences import (
    FLAVOUR_ITEMS,
    _prefs,
    backend_python,
    backend_setup_command,
    installed_backend_python,
)


class DOODLE4D_OT_check_backend(bpy.types.Operator):
    """Ask the backend Python what it has: torch version, devices and the models folder"""

    bl_idname = "doodle4d.check_backend"
    bl_label = "Check Backend"

    def execute(self, context):
        prefs = _prefs(context)
        try:
            info = probe_backend(backend_python())
        except (Doodle4DError, RuntimeError) as exc:
            prefs.backend_status = str(exc)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        prefs.backend_status = (
            f"torch {info.torch}, diffusers {info.diffusers or 'missing'}, "
            f"devices: {', '.join(info.devices)}, models in {info.models or 'no hub client'}"
        )
        self.report({"INFO"}, prefs.backend_status)
        return {"FINISHED"}


class DOODLE4D_OT_copy_setup_command(bpy.types.Operator):
    """Copy to the clipboard the one command that makes a backend Python with torch and diffusers
    and fetches the panel's models; run it in a terminal, then set Backend Python"""

    bl_idname = "doodle4d.copy_setup_command"
    bl_label = "Copy Setup Command"

    flavour: EnumProperty(name="Torch", items=FLAVOUR_ITEMS, default="GPU")

    def execute(self, context):
        command = _prefs(context).setup_command = backend_setup_command(context, self.flavour)
        context.window_manager.clipboard = command
        self.report(
            {"INFO"},
            f"Copied: run it in a terminal, then set Backend Python to {installed_backend_python()}.",
        )
        return {"FINISHED"}


classes = (DOODLE4D_OT_check_backend, DOODLE4D_OT_copy_setup_command)
