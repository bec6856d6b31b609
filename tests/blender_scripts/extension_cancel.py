"""In a fresh Blender: start a long Generate, then cancel it (and, in a second run, kill its
worker) from another thread, as Esc or a crash would, and check that the scene is consistent
after each. Also counts the message pumps (the work the modal operator's timer does on the UI
thread per tick). Each check asserts with a message; the script prints ``OK`` once all have passed.

argv: zip, backend python, tiny SD folder
"""

import json
import sys
import threading
import time

import bpy
import numpy as np

zip_path, python, sd_model = sys.argv[1:4]
MODULE = "bl_ext.user_default.doodle4d"
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
bpy.context.preferences.addons[MODULE].preferences.backend_python = python
jobs = sys.modules[MODULE + ".operators.jobs"]
pumps = [0]
original_pump = jobs._WorkerOperator.pump


def counted_pump(self, context):
    pumps[0] += 1
    return original_pump(self, context)


jobs._WorkerOperator.pump = counted_pump


def interfere(action: str) -> None:
    """From another thread: once the worker has sent a few previews, cancel or kill it."""
    while jobs._ACTIVE["operator"] is None:
        time.sleep(0.01)
    operator = jobs._ACTIVE["operator"]
    while operator._preview_obj is None:
        time.sleep(0.01)
    time.sleep(0.5)
    if action == "cancel":
        operator.request_cancel()
    else:
        operator._job.kill()


def run(action: str) -> dict:
    bpy.ops.wm.read_homefile(use_empty=True)
    thread = threading.Thread(target=interfere, args=(action,))
    thread.start()
    error = ""
    try:
        bpy.ops.doodle4d.generate(
            prompt="a horse", strokes=5, iterations=100000, image_model=sd_model, device="cpu",
            size=64, sds_resolution=64, output="CURVE",
        )  # fmt: skip
    except RuntimeError as exc:
        error = str(exc)
    thread.join()
    curves = [o for o in bpy.data.objects if o.type == "CURVE"]
    out = {"error": error, "curves": len(curves)}
    out["message"] = bpy.context.window_manager.doodle4d_run.message
    out["running"] = bpy.context.window_manager.doodle4d_run.running
    if curves:
        document = json.loads(curves[0]["doodle4d_sketch"])
        points = [
            [list(s.bezier_points[0].co), list(s.bezier_points[0].handle_right),
             list(s.bezier_points[1].handle_left), list(s.bezier_points[1].co)]
            for s in curves[0].data.splines
        ]  # fmt: skip
        out["points"], out["document_points"] = points, document["control_points"]
    return out


# Cancel: the operator finishes, keeps the sketch so far, and the curve matches its document.
cancel = run("cancel")
assert cancel["error"] == "", f"cancelling reported {cancel['error']!r}"
assert not cancel["running"] and "Cancelled" in cancel["message"], f"after cancel: {cancel['message']!r}"
assert cancel["curves"] == 1, f"{cancel['curves']} curves after cancel"
assert np.allclose(cancel["points"], cancel["document_points"], atol=1e-5), "cancelled curve != document"
# Killed worker: Blender carries on, the operator reports it, the half-made preview is removed.
kill = run("kill")
assert "stopped unexpectedly" in kill["error"], f"after the kill: {kill['error']!r}"
assert not kill["running"] and kill["curves"] == 0, f"after the kill: {kill['curves']} curves"
assert pumps[0] > 10, f"only {pumps[0]} message pumps"
print("OK")
