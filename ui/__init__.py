"""The sidebar panel, its presets and the scene settings it shows."""

import bpy

from ..properties import groups
from . import panel, presets


def register() -> None:
    groups.register()
    for cls in (*presets.classes, *panel.classes):
        bpy.utils.register_class(cls)
    presets.write_builtin()


def unregister() -> None:
    for cls in reversed((*presets.classes, *panel.classes)):
        bpy.utils.unregister_class(cls)
    groups.unregister()
