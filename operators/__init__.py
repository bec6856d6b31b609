"""Blender operators, and nothing else: generate, sketch a mesh, animate, cancel (``jobs``), bake,
export and import a sketch (``sketch_files``), export its motion (``motion_export``).

What they write into Blender is ``blender_data``'s, the bake maths ``bake``'s, the processes they
start ``backend``'s and the settings they read ``properties``'; the operator modules are imported
inside ``register``, so the package imports without them.
"""

import bpy


def _modules():
    from . import jobs, motion_export, sketch_files

    return sketch_files, jobs, motion_export


def register() -> None:
    sketch_files, jobs, motion_export = _modules()
    for cls in (*jobs.classes, *sketch_files.classes, *motion_export.classes):
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_export.append(sketch_files.menu_export)
    bpy.types.TOPBAR_MT_file_export.append(motion_export.menu_export)
    bpy.types.TOPBAR_MT_file_import.append(sketch_files.menu_import)
    jobs.register_handlers()


def unregister() -> None:
    sketch_files, jobs, motion_export = _modules()
    jobs.unregister_handlers()
    bpy.types.TOPBAR_MT_file_import.remove(sketch_files.menu_import)
    bpy.types.TOPBAR_MT_file_export.remove(motion_export.menu_export)
    bpy.types.TOPBAR_MT_file_export.remove(sketch_files.menu_export)
    for cls in reversed((*jobs.classes, *sketch_files.classes, *motion_export.classes)):
        bpy.utils.unregister_class(cls)
