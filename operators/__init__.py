"""Blender operators, and nothing else: generate, sketch a mesh, animate, cancel (``jobs``), bake,
export and import a sketch (``sketch_files``), export its motion (``motion_export``), apply and save
presets (``presets``), the preferences' Check Backend and Copy Setup Command (``backend_check``) and, in
the self-hosted build only, Install Backend and Download Models (``online``, which the listing build
leaves out).

What they write into Blender is ``blender_data``'s, the bake maths ``bake``'s, the processes they
start ``backend``'s and the settings they read ``properties``'; the operator modules are imported
inside ``register``, so the package imports without them.
"""

import importlib.util

import bpy


def _modules():
    from . import backend_check, jobs, motion_export, presets, sketch_files

    return sketch_files, jobs, motion_export, presets, backend_check


def _classes() -> tuple:
    sketch_files, jobs, motion_export, presets, backend_check = _modules()
    classes = (
        *jobs.classes,
        *sketch_files.classes,
        *motion_export.classes,
        *presets.classes,
        *backend_check.classes,
    )
    if importlib.util.find_spec(f"{__name__}.online") is None:  # the listing build
        return classes
    from . import online

    return (*classes, *online.classes)


def register() -> None:
    sketch_files, jobs, motion_export, presets, _ = _modules()
    for cls in _classes():
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_export.append(sketch_files.menu_export)
    bpy.types.TOPBAR_MT_file_export.append(motion_export.menu_export)
    bpy.types.TOPBAR_MT_file_import.append(sketch_files.menu_import)
    jobs.register_handlers()
    presets.write_builtin()


def unregister() -> None:
    sketch_files, jobs, motion_export, _, _ = _modules()
    jobs.unregister_handlers()
    bpy.types.TOPBAR_MT_file_import.remove(sketch_files.menu_import)
    bpy.types.TOPBAR_MT_file_export.remove(motion_export.menu_export)
    bpy.types.TOPBAR_MT_file_export.remove(sketch_files.menu_export)
    for cls in reversed(_classes()):
        bpy.utils.unregister_class(cls)
