"""Blender operators: generate, animate, cancel, bake, export and import.

The operator modules import the extension's ``core`` relatively, so they load inside the
extension package only; ``objects`` (bpy only) is also importable from the source tree by the
headless batch, hence the imports inside ``register``.
"""

import bpy


def _modules():
    from . import files, jobs, motion_export

    return files, jobs, motion_export


def register() -> None:
    files, jobs, motion_export = _modules()
    for cls in (*jobs.classes, *files.classes, *motion_export.classes):
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_export.append(files.menu_export)
    bpy.types.TOPBAR_MT_file_export.append(motion_export.menu_export)
    bpy.types.TOPBAR_MT_file_import.append(files.menu_import)
    jobs.register_handlers()


def unregister() -> None:
    files, jobs, motion_export = _modules()
    jobs.unregister_handlers()
    bpy.types.TOPBAR_MT_file_import.remove(files.menu_import)
    bpy.types.TOPBAR_MT_file_export.remove(motion_export.menu_export)
    bpy.types.TOPBAR_MT_file_export.remove(files.menu_export)
    for cls in reversed((*jobs.classes, *files.classes, *motion_export.classes)):
        bpy.utils.unregister_class(cls)
