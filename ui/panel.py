"""The sidebar panel: View3D > Sidebar (N) > 4-Doodle.

The parent panel holds the presets and what runs now (stage, iteration, loss, time left from the
measured rate, Cancel); its sub-panels hold the settings, those an artist rarely changes closed
by default (Blender's ``bl_parent_id`` / ``DEFAULT_CLOSED``)."""

from __future__ import annotations

import atexit
import functools

import bpy

from ..core.config.estimate import format_duration
from ..core.config.stages import Stage, stage_label
from ..operators import presets
from ..operators.presets import MENU, DOODLE4D_OT_preset_add


def progress_text(state) -> str:
    """``Stage I 120/4000 · loss 0.412 · 31 min left``."""
    text = f"{stage_label(state.stage)} {state.iteration}/{state.total} · loss {state.loss:.3g}"
    if state.seconds_left < 0:
        return text
    return f"{text} · {format_duration(state.seconds_left)} left"


def estimate_lines(s) -> list[tuple[str, bool]]:
    """The expected time and peak memory of Generate and Animate with the panel's settings, and
    a warning when the device has less memory (``core.config.estimate``, from the benchmarks' table):
    (text, is a warning) lines."""
    from ..core.config.requests import OPTIONS

    return _estimate_lines(tuple((option.name, getattr(s, option.name)) for option in OPTIONS))


@functools.lru_cache(maxsize=8)
def _estimate_lines(values: tuple) -> list[tuple[str, bool]]:
    # Cached by the settings: a draw happens on every redraw, the memory probe reads /proc or
    # asks nvidia-smi.
    from ..core.config.estimate import available_memory, device_name, estimate
    from ..core.config.requests import build_requests
    from ..core.errors import Doodle4DError

    try:
        generate, animate = build_requests(dict(values), prompt="estimate", motion_prompt="estimate")
    except Doodle4DError as exc:
        return [(str(exc), True)]
    memory = available_memory(device_name(generate.device))
    lines = []
    for request in (generate, animate):
        found = estimate(request, device_memory=memory)
        if found is not None:
            lines.append((found.summary(), False))
            if found.warning:
                lines.append((found.warning, True))
    return lines


class _Doodle4DPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "4-Doodle"


class VIEW3D_PT_doodle4d(_Doodle4DPanel, bpy.types.Panel):
    bl_label = "4-Doodle"
    bl_idname = "VIEW3D_PT_doodle4d"

    def draw(self, context):
        from ..operators.jobs import job_running

        state = context.window_manager.doodle4d_run
        layout = self.layout
        row = layout.row(align=True)
        row.menu(MENU, text=getattr(bpy.types, MENU).bl_label)
        row.operator(DOODLE4D_OT_preset_add.bl_idname, text="", icon="ADD")
        row.operator(DOODLE4D_OT_preset_add.bl_idname, text="", icon="REMOVE").remove_active = True
        if job_running() and state.stage == Stage.DOWNLOAD:
            layout.label(text=state.message, icon="IMPORT")
        elif job_running() and state.total:
            text = progress_text(state)
            if hasattr(layout, "progress"):  # Blender 4.0+
                layout.progress(factor=state.iteration / state.total, type="BAR", text=text)
            else:
                layout.label(text=text)
        elif job_running():
            layout.label(text=state.message or "starting", icon="SORTTIME")
        if job_running():
            layout.operator("doodle4d.cancel", icon="CANCEL")
        elif state.message:
            layout.label(text=state.message, icon="INFO")


class _SubPanel(_Doodle4DPanel):
    bl_parent_id = "VIEW3D_PT_doodle4d"

    shown: tuple[str, ...] = ()  # the scene settings the panel draws first, in this order

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        s, col = context.scene.doodle4d, layout.column()
        for name in self.shown:
            col.prop(s, name)
        self.draw_settings(context, s, col)

    def draw_settings(self, context, s, col) -> None:
        """What the panel draws after :attr:`shown` (buttons, labels, more settings)."""


class VIEW3D_PT_doodle4d_prompt(_SubPanel, bpy.types.Panel):
    bl_label = "Prompt"
    bl_idname = "VIEW3D_PT_doodle4d_prompt"

    shown = ("prompt", "motion_prompt")

    def draw_settings(self, context, s, col) -> None:
        from ..properties.job_requests import selected_sketches

        row = col.row(align=True)
        row.operator("doodle4d.generate", icon="GREASEPENCIL").start_from = "RANDOM"
        row.operator("doodle4d.animate", icon="PLAY")
        row = col.row(align=True)
        row.enabled = bool(selected_sketches(context))  # the strokes to start from
        row.operator("doodle4d.generate", text="Refine", icon="BRUSH_DATA").start_from = "REFINE"
        row.operator("doodle4d.generate", text="Complete", icon="ADD").start_from = "COMPLETE"


class VIEW3D_PT_doodle4d_sketch(_SubPanel, bpy.types.Panel):
    bl_label = "Sketch"
    bl_idname = "VIEW3D_PT_doodle4d_sketch"

    shown = tuple("strokes stroke_width iterations seed guidance_scale negative_prompt new_strokes".split())

    def draw_settings(self, context, s, col) -> None:
        col.separator()
        col.prop(s, "output")
        col.prop(s, "depth_colours")


class VIEW3D_PT_doodle4d_motion(_SubPanel, bpy.types.Panel):
    bl_label = "Motion"
    bl_idname = "VIEW3D_PT_doodle4d_motion"

    shown = tuple(
        "motion_iterations frames motion_guidance_scale motion_negative_prompt augment motion_size".split()
    )


class VIEW3D_PT_doodle4d_mesh(_SubPanel, bpy.types.Panel):
    bl_label = "Mesh"
    bl_idname = "VIEW3D_PT_doodle4d_mesh"
    bl_options = {"DEFAULT_CLOSED"}

    # A mesh to sketch: a file (Generate reads it, with its up axis) or the active object (Sketch
    # Selected Mesh); no prompt needed, and a prompt guides it too.
    shown = ("mesh_file", "mesh_up", "mesh_strokes", "mesh_iterations")

    def draw_settings(self, context, s, col) -> None:
        col.operator("doodle4d.sketch_mesh", icon="OUTLINER_OB_MESH")
        # Then animate that sketch: the offline workflow needs no prompt and, on the toy video
        # prior, nothing downloaded (docs/artist.md, "Animate a mesh of your own").
        col.separator()
        col.label(text="Then animate the sketch:")
        col.prop(s, "motion_prompt")
        col.prop(s, "video_model")
        col.operator("doodle4d.animate", icon="PLAY")
        _prestart_once()


def _prestart_once() -> None:
    """The Mesh panel is open: start Sketch Selected Mesh's worker now (once, from a timer: a
    panel's draw must not start processes), so its first run shows strokes within a second."""
    if _PRESTART["asked"]:
        return
    _PRESTART["asked"] = True

    def start():
        from ..operators.jobs import prestart_worker

        try:
            prestart_worker()
        except Exception:  # noqa: BLE001  (no backend yet: Sketch Selected Mesh says so when pressed)
            pass  # never an error from a panel's draw
        return None

    _PRESTART["timer"] = start
    bpy.app.timers.register(start, first_interval=0.0)
    atexit.register(cancel_prestart)  # before Blender's own exit frees the timer


def cancel_prestart() -> None:
    """Drop the prestart timer if it has not run (Blender in the background runs no timers): a
    Python timer left to Blender's exit hangs the Blender 4.5 module there; unregister calls it too."""
    timer = _PRESTART.pop("timer", None)
    if timer is not None and bpy.app.timers.is_registered(timer):
        bpy.app.timers.unregister(timer)


_PRESTART: dict = {"asked": False}


class VIEW3D_PT_doodle4d_models(_SubPanel, bpy.types.Panel):
    bl_label = "Models & Performance"
    bl_idname = "VIEW3D_PT_doodle4d_models"
    bl_options = {"DEFAULT_CLOSED"}

    shown = tuple("image_model video_model device precision low_memory threads size sds_resolution".split())

    def draw_settings(self, context, s, col) -> None:
        from ..preferences import ONLINE, download_status

        # The toy priors, where the models are chosen: nothing to download, minutes on a CPU.
        toy_preset = col.operator("doodle4d.preset_apply", text="Use Toy Priors (offline demo)", icon="PLAY")
        toy_preset.filepath = str(presets.builtin_path("Toy Priors"))
        toy_preset.menu_idname = presets.MENU
        col.prop(s, "encoder")
        if s.encoder == "tiny":
            col.prop(s, "tiny_encoder_model")
        for line, warn in estimate_lines(s):
            col.label(text=line, icon="ERROR" if warn else "TIME")
        if ONLINE:  # the listing build downloads nothing
            col.operator("doodle4d.download_models", icon="IMPORT")
        status = download_status()
        if status:
            col.label(text=status)


class VIEW3D_PT_doodle4d_bake(_SubPanel, bpy.types.Panel):
    bl_label = "Bake"
    bl_idname = "VIEW3D_PT_doodle4d_bake"
    bl_options = {"DEFAULT_CLOSED"}

    shown = ("keep_keys", "bake_mode", "key_tolerance", "start_frame", "frame_step")

    def draw_settings(self, context, s, col) -> None:
        col.operator("doodle4d.bake", icon="KEYFRAME")


classes = (
    VIEW3D_PT_doodle4d,
    VIEW3D_PT_doodle4d_prompt,
    VIEW3D_PT_doodle4d_sketch,
    VIEW3D_PT_doodle4d_motion,
    VIEW3D_PT_doodle4d_mesh,
    VIEW3D_PT_doodle4d_models,
    VIEW3D_PT_doodle4d_bake,
)
