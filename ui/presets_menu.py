"""The presets menu in the panel's header: the built-in presets and the artist's saved ones, the
apply and add operators (``operators.presets``) behind it."""

from __future__ import annotations

import bpy

from ..operators.presets import MENU, SUBDIR, DOODLE4D_OT_preset_add, DOODLE4D_OT_preset_apply, builtin_folder


class DOODLE4D_MT_presets(bpy.types.Menu):
    bl_label = "Presets"
    bl_idname = MENU
    preset_subdir = SUBDIR
    preset_operator = DOODLE4D_OT_preset_apply.bl_idname

    def draw(self, context):
        self.path_menu(
            [str(builtin_folder()), *bpy.utils.preset_paths(SUBDIR)],
            self.preset_operator,
            props_default={"menu_idname": self.bl_idname},
            filter_ext=lambda ext: ext.lower() == ".py",
            add_operator=DOODLE4D_OT_preset_add.bl_idname,
        )


classes = (DOODLE4D_MT_presets,)
