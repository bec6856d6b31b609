"""4-Doodle for Blender: text to 3D sketches that move.

In the built extension this file is the package's ``__init__.py``; ``core``, ``operators`` and
``ui`` sit beside it as subpackages (see ``build.py``).
"""

import bpy

from . import operators, preferences, ui


def register() -> None:
    for cls in preferences.classes:
        bpy.utils.register_class(cls)
    ui.register()
    operators.register()


def unregister() -> None:
    operators.unregister()
    ui.unregister()
    for cls in reversed(preferences.classes):
        bpy.utils.unregister_class(cls)
