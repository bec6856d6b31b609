"""The sidebar panel and the scene settings it shows."""

import bpy

from . import panel, properties


def register() -> None:
    properties.register()
    for cls in panel.classes:
        bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(panel.classes):
        bpy.utils.unregister_class(cls)
    properties.unregister()
