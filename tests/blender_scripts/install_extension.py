"""Run in a fresh process (BLENDER_USER_RESOURCES points at an empty folder): install the
extension zip given as argv[1] the way Install from Disk does, then disable and enable it,
checking each step; prints ``OK`` once all have passed."""

import sys

import bpy

MODULE = "bl_ext.user_default.doodle4d"
addons = bpy.context.preferences.addons
done = bpy.ops.extensions.package_install_files(
    filepath=sys.argv[1], repo="user_default", enable_on_install=True
)
assert done == {"FINISHED"}, f"installing gave {done}"
assert MODULE in addons, f"{MODULE} is not enabled after installing"
bpy.ops.preferences.addon_disable(module=MODULE)
assert MODULE not in addons, f"{MODULE} is still enabled after disabling"
bpy.ops.preferences.addon_enable(module=MODULE)
assert MODULE in addons, f"{MODULE} is not enabled after enabling again"
print("OK")
