"""The presets' operators (apply one, save or remove one) and what they write: Blender's own presets
(``AddPresetBase``), with *Draft*, *Paper* and *Toy Priors* built in and the artist's saved beside
them; the menu that lists them is ``ui.presets_menu``.

A preset is a Python file that sets ``scene.doodle4d`` values, as Blender's presets are. The
built-in ones are written from :data:`BUILTIN` (so their values are declared here once; *Paper*
is every setting's default, the paper's numbers) into the extension's user folder when the
extension registers; the artist's go where Blender puts every preset
(``scripts/presets/doodle4d``).
"""

from __future__ import annotations

from pathlib import Path

import bpy
from bl_operators.presets import AddPresetBase
from bpy.props import StringProperty

from ..core.config import toy_settings
from ..core.config.requests import OPTION, build_requests
from ..core.errors import Doodle4DError

SUBDIR = "doodle4d"
MENU = "DOODLE4D_MT_presets"
# What a preset sets: how much and how long, never what (the prompts, the mesh, the models) nor
# where it runs (device, precision).
PRESET_OPTIONS = (
    "strokes",
    "stroke_width",
    "iterations",
    "guidance_scale",
    "new_strokes",
    "motion_iterations",
    "frames",
    "motion_guidance_scale",
    "augment",
    "size",
    "sds_resolution",
    "motion_size",
)
PAPER = {name: OPTION[name].default for name in PRESET_OPTIONS}
# A first look in minutes rather than hours: a fifth of Stage I's iterations, a fifth of Stage II's
# with two thirds of the frames, Stage I rendered at half size (the model still sees its own
# resolution); everything else as the paper.
DRAFT = {**PAPER, "iterations": 800, "motion_iterations": 200, "frames": 16, "size": 256}
# The offline demo: the one preset that sets the models too, the toy priors shipped with the
# extension (core.models.toy), with the settings they were trained for (core.config.toy_settings).
TOY = {
    **PAPER,
    **toy_settings.IMAGE_DEFAULTS,
    **toy_settings.VIDEO_DEFAULTS,
    "image_model": toy_settings.TOY,
    "video_model": toy_settings.TOY,
}
BUILTIN = {"Draft": DRAFT, "Paper": PAPER, "Toy Priors": TOY}


def preset_text(values: dict) -> str:
    """A preset file as ``AddPresetBase`` writes one."""
    lines = ["import bpy", "doodle4d = bpy.context.scene.doodle4d", ""]
    lines += [f"doodle4d.{name} = {value!r}" for name, value in values.items()]
    return "\n".join(lines) + "\n"


def builtin_folder(create: bool = False) -> Path:
    package = __package__.rpartition(".")[0]
    return Path(bpy.utils.extension_path_user(package, path=f"presets/{SUBDIR}", create=create))


def builtin_path(name: str) -> Path:
    return builtin_folder() / f"{name}.py"


def write_builtin() -> None:
    """The built-in presets' files, written again at every start so they follow this version."""
    folder = builtin_folder(create=True)
    for name, values in BUILTIN.items():
        (folder / f"{name}.py").write_text(preset_text(values), encoding="utf-8")


def panel_problem(settings) -> str | None:
    """Why the panel's values cannot run (the settings' own one-sentence refusal), or None."""
    try:
        build_requests({name: getattr(settings, name) for name in OPTION})
    except Doodle4DError as exc:
        return str(exc)
    return None


class DOODLE4D_OT_preset_apply(bpy.types.Operator):
    """Apply a 4-Doodle preset; one that sets a value a run would refuse changes nothing"""

    bl_idname = "doodle4d.preset_apply"
    bl_label = "Apply 4-Doodle Preset"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH", options={"SKIP_SAVE"})
    menu_idname: StringProperty(default=MENU, options={"SKIP_SAVE"})

    def execute(self, context):
        settings = context.scene.doodle4d
        before, already = {name: getattr(settings, name) for name in OPTION}, panel_problem(settings)
        menu = getattr(bpy.types, self.menu_idname, None)
        label = getattr(menu, "bl_label", None)  # Blender's operator names the preset chosen there
        try:  # Blender's own preset operator runs the file (and names it in the menu)
            bpy.ops.script.execute_preset(filepath=self.filepath, menu_idname=self.menu_idname)
            problem = panel_problem(settings)
        except RuntimeError as exc:  # the file raised: the last line of its traceback says why
            problem = str(exc).strip().splitlines()[-1]
        if problem is None or problem == already:  # nothing the preset set is refused
            return {"FINISHED"}
        for name, value in before.items():
            setattr(settings, name, value)
        if menu is not None and label is not None:
            menu.bl_label = label
        name = bpy.path.display_name_from_filepath(self.filepath)
        self.report({"ERROR"}, f"The preset {name!r} was not applied: {problem.rstrip('.')}.")
        return {"CANCELLED"}


MAX_PRESET_NAME = 64


def preset_name_problem(name: str) -> str | None:
    """Why ``name`` cannot be a new preset's name (one sentence), or None when it can."""
    if not name.strip():
        return "Give the preset a name."
    if any(not character.isprintable() for character in name):
        return "A preset's name cannot hold a line break, a tab or another control character."
    if len(name) > MAX_PRESET_NAME:
        return f"A preset's name is at most {MAX_PRESET_NAME} characters ({len(name)} given)."
    if name.strip().casefold() in {builtin.casefold() for builtin in BUILTIN}:
        return f"'{name.strip()}' is a built-in preset; choose another name."
    return None


class DOODLE4D_OT_preset_add(AddPresetBase, bpy.types.Operator):
    """Save the panel's settings as a preset (or, with the minus, remove the chosen one)"""

    bl_idname = "doodle4d.preset_add"
    bl_label = "Add 4-Doodle Preset"
    preset_menu = MENU
    preset_subdir = SUBDIR
    preset_defines = ["doodle4d = bpy.context.scene.doodle4d"]
    preset_values = [f"doodle4d.{name}" for name in PRESET_OPTIONS]

    def execute(self, context):
        if not self.remove_active:
            problem = preset_name_problem(self.name)
            if problem:
                self.report({"ERROR"}, problem)
                return {"CANCELLED"}
            self.name = self.name.strip()
        return super().execute(context)


classes = (DOODLE4D_OT_preset_apply, DOODLE4D_OT_preset_add)
