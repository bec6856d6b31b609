"""4-Doodle for Blender: text to 3D sketches that move.

In the built extension this file is the package's ``__init__.py``; ``core``, ``operators`` and
``ui`` sit beside it as subpackages (see ``build.py``). ``blender -c doodle4d ARGS`` runs the
headless batch (``batch.py``, the same arguments as ``blender -b --python batch.py -- ARGS``).
"""

import bpy

from . import operators, preferences, ui

_cli_handle = None


def _cli(argv: list[str]) -> int:
    import os

    from . import batch

    if "--backend-python" not in argv and not os.environ.get("DOODLE4D_BACKEND_PYTHON"):
        configured = preferences.backend_python()
        argv = [*argv, "--backend-python", configured]
    return batch.main(argv)


def register() -> None:
    global _cli_handle
    for cls in preferences.classes:
        bpy.utils.register_class(cls)
    ui.register()
    operators.register()
    if hasattr(bpy.utils, "register_cli_command"):  # Blender 4.2+
        _cli_handle = bpy.utils.register_cli_command("doodle4d", _cli)


def unregister() -> None:
    global _cli_handle
    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None
    operators.unregister()
    ui.unregister()
    for cls in reversed(preferences.classes):
        bpy.utils.unregister_class(cls)
