"""In a fresh Blender: install the extension and run the handler it registers for
``blender -c doodle4d`` with the given arguments; checks that the handler is registered and that
it exits with 0, and prints ``OK``.

argv: zip, backend python, then the batch arguments
"""

import sys

import bpy

zip_path, python, *batch_args = sys.argv[1:]
MODULE = "bl_ext.user_default.doodle4d"
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
bpy.context.preferences.addons[MODULE].preferences.backend_python = python
addon = sys.modules[MODULE]
assert addon._cli_handle is not None, "the extension registered no command-line handler"
code = addon._cli(batch_args)  # what `blender -c doodle4d ARGS` calls
assert code == 0, f"`blender -c doodle4d` exited with {code}"
print("OK")
