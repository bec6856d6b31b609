"""Run in a fresh process (BLENDER_USER_RESOURCES points at an empty folder): install the
extension zip given as argv[1] the way Install from Disk does, then disable and enable it.
Prints one JSON line with what it saw."""

import json
import sys

import bpy

MODULE = "bl_ext.user_default.doodle4d"
seen = {"version": bpy.app.version_string}
seen["install"] = sorted(
    bpy.ops.extensions.package_install_files(
        filepath=sys.argv[1], repo="user_default", enable_on_install=True
    )
)
seen["enabled_after_install"] = MODULE in bpy.context.preferences.addons
bpy.ops.preferences.addon_disable(module=MODULE)
seen["enabled_after_disable"] = MODULE in bpy.context.preferences.addons
bpy.ops.preferences.addon_enable(module=MODULE)
seen["enabled_after_enable"] = MODULE in bpy.context.preferences.addons
print("RESULT " + json.dumps(seen))
