"""4-Doodle for Blender: text to 3D sketches that move.

This folder is the package ``doodle4d``: in the built extension its files are the zip's root, with
``core``, ``operators`` and ``ui`` beside them as subpackages (see ``build.py``); in the repository
setuptools' ``package-dir`` nests the same folders under the same name (``pyproject.toml``). So the
worker (``python -m doodle4d.core.worker``), the batch (``python -m doodle4d.batch``), ``blender -c
doodle4d ARGS`` (the batch, as ``blender -b --python doodle4d_addon/batch/__main__.py -- ARGS``)
and the tests import each module once, under one name.

Importing the package needs no bpy (the worker's Python has none): Blender's parts are imported
when Blender registers the extension.
"""

_cli_handle = None


def _cli(argv: list[str]) -> int:
    import os
    import sys

    from . import batch, preferences
    from .core.errors import Doodle4DError

    if "--backend-python" not in argv and not os.environ.get("DOODLE4D_BACKEND_PYTHON"):
        try:
            configured = preferences.backend_python()
        except Doodle4DError as exc:
            print(f"4-Doodle: {exc}", file=sys.stderr)
            return 1
        argv = [*argv, "--backend-python", configured]
    return batch.main(argv)


def register() -> None:
    import bpy

    from . import operators, ui

    global _cli_handle
    for cls in _preference_classes():
        bpy.utils.register_class(cls)
    ui.register()
    operators.register()
    if hasattr(bpy.utils, "register_cli_command"):  # Blender 4.2+
        _cli_handle = bpy.utils.register_cli_command("doodle4d", _cli)


def unregister() -> None:
    import bpy

    from . import operators, ui

    global _cli_handle
    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None
    operators.unregister()
    ui.unregister()
    for cls in reversed(_preference_classes()):
        bpy.utils.unregister_class(cls)


def _preference_classes() -> tuple:
    """The preferences' class (its buttons' operators register with the other operators)."""
    from . import preferences

    return preferences.classes
