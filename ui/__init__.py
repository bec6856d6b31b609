"""The sidebar panel and its presets menu; the scene settings it shows are ``properties``'."""

import bpy

from ..properties import groups
from . import panel, presets_menu


def register() -> None:
    groups.register()
    for cls in (*presets_menu.classes, *panel.classes):
        bpy.utils.register_class(cls)


def unregister() -> None:
    panel.cancel_prestart()
    for cls in reversed((*presets_menu.classes, *panel.classes)):
        bpy.utils.unregister_class(cls)
    groups.unregister()
