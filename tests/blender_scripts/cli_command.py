"""In a fresh Blender: install the extension and run the handler it registers for
``blender -c doodle4d`` with the given arguments. Prints ``RESULT {"code": ...}``.

argv: zip, backend python, then the batch arguments
"""

import json
import sys

import bpy

zip_path, python, *batch_args = sys.argv[1:]
MODULE = "bl_ext.user_default.doodle4d"
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
bpy.context.preferences.addons[MODULE].preferences.backend_python = python
addon = sys.modules[MODULE]
registered = addon._cli_handle is not None
code = addon._cli(batch_args)  # what `blender -c doodle4d ARGS` calls
print("RESULT " + json.dumps({"code": code, "registered": registered}))
