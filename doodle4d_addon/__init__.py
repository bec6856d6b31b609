"""4-Doodle for Blender: text to 3D sketches that move.

In the built extension this file is the package's ``__init__.py``; ``core``, ``operators`` and
``ui`` sit beside it as subpackages (see ``build.py``).
"""

from . import operators, ui


def register() -> None:
    operators.register()
    ui.register()


def unregister() -> None:
    ui.unregister()
    operators.unregister()
