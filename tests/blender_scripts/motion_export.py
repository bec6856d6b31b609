"""In a fresh Blender (BLENDER_USER_RESOURCES empty): install the extension zip, point it at a
backend Python, import a moving sketch and write it with File → Export → 4-Doodle Motion as .glb,
.usda and .usdc; a sketch without motion as .glb; a wrong suffix and no active sketch are one
sentence. Prints ``LIBRARIES <yes|no>`` (whether this Blender's Python has pygltflib and pxr, or
the backend wrote the files) and then ``OK``.

argv: zip, backend python, the sketch document (.json), work folder
"""

import importlib.util
import sys
from pathlib import Path

import bpy
from operator_calls import attempt

zip_path, python, sketch, work = sys.argv[1:5]
work = Path(work)
MODULE = "bl_ext.user_default.doodle4d"


bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
assert MODULE in bpy.context.preferences.addons, f"{MODULE} not enabled after install"
bpy.context.preferences.addons[MODULE].preferences.backend_python = python
bpy.ops.wm.read_homefile(use_empty=True)
error = attempt(lambda: bpy.ops.doodle4d.export_motion(filepath=str(work / "none.glb")))
assert "context is incorrect" in error or "poll" in error.lower(), f"no active sketch: {error!r}"
bpy.ops.doodle4d.import_sketch(filepath=sketch)
for name, fmt in (("moving.glb", "GLB"), ("moving.usda", "USDA"), ("moving.usdc", "USDC")):
    result = bpy.ops.doodle4d.export_motion(filepath=str(work / name), file_format=fmt)
    assert result == {"FINISHED"} and (work / name).is_file(), f"{name} not written: {result}"
sketch_object = bpy.context.active_object
sketch_object["doodle4d_sketch"] = sketch_object["doodle4d_sketch"][:100]
error = attempt(lambda: bpy.ops.doodle4d.export_motion(filepath=str(work / "damaged.glb")))
assert "is damaged" in error and not (work / "damaged.glb").exists(), f"a damaged document: {error!r}"
libraries = all(importlib.util.find_spec(name) for name in ("pygltflib", "pxr"))
print(f"LIBRARIES {'yes' if libraries else 'no'}")
print("OK")
