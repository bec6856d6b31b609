"""In a fresh Blender with the extension installed: draw the Mesh panel (which asks, once, for
Sketch Selected Mesh's worker to be started from a timer) and quit. Blender in the background runs
no timers, so the timer is still registered at exit; the extension drops it first (a Python timer
left to Blender's own exit hangs the Blender 4.5 module there). The test times the exit.

argv: zip
"""

import importlib
import sys

import bpy
from panel_recorder import draw_recorded

MODULE = "bl_ext.user_default.doodle4d"
bpy.ops.extensions.package_install_files(filepath=sys.argv[1], repo="user_default", enable_on_install=True)
panel = importlib.import_module(MODULE + ".ui.panel")
log = {"props": [], "operators": []}
cls = panel.VIEW3D_PT_doodle4d_mesh
draw_recorded(cls, bpy.context, log)
assert "doodle4d.sketch_mesh" in log["operators"], f"the Mesh panel drew {log}"
assert panel._PRESTART["asked"] and bpy.app.timers.is_registered(panel._PRESTART["timer"]), "no prestart"
print("OK")
