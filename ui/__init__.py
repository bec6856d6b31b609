"""The sidebar panel, its presets and the scene settings it shows."""

import bpy

from . import panel, presets, properties


def register() -> None:
    properties.register()
    for cls in (*presets.classes, *panel.classes):
        bpy.utils.register_class(cls)
    presets.write_builtin()


def unregister() -> None:
    for cls in reversed((*presets.classes, *panel.classes)):
        bpy.utils.unregister_class(cls)
    properties.unregister()
