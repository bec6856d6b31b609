"""In a fresh Blender: start a long Generate, then cancel it (and, in a second run, kill its
worker) from another thread, as Esc or a crash would. Also times every message pump, the work
the modal operator's timer does on the UI thread per tick. Prints one RESULT JSON line.

argv: zip, backend python, tiny SD folder
"""

import json
import sys
import threading
import time

import bpy

zip_path, python, sd_model = sys.argv[1:4]
MODULE = "bl_ext.user_default.doodle4d"
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
bpy.context.preferences.addons[MODULE].preferences.backend_python = python
jobs = sys.modules[MODULE + ".operators.jobs"]
ticks: list[float] = []
original_pump = jobs._WorkerOperator.pump


def timed_pump(self, context):
    start = time.perf_counter()
    try:
        return original_pump(self, context)
    finally:
        ticks.append(time.perf_counter() - start)


jobs._WorkerOperator.pump = timed_pump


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
    started = time.perf_counter()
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
    out = {"seconds": time.perf_counter() - started, "error": error, "curves": len(curves)}
    out["message"] = bpy.context.scene.doodle4d.message
    out["running"] = bpy.context.scene.doodle4d.running
    if curves:
        document = json.loads(curves[0]["doodle4d_sketch"])
        points = [
            [list(s.bezier_points[0].co), list(s.bezier_points[0].handle_right),
             list(s.bezier_points[1].handle_left), list(s.bezier_points[1].co)]
            for s in curves[0].data.splines
        ]  # fmt: skip
        out["points"], out["document_points"] = points, document["control_points"]
    return out


seen = {"cancel": run("cancel"), "kill": run("kill")}
seen["max_tick_ms"] = 1000 * max(ticks)
seen["median_tick_ms"] = 1000 * sorted(ticks)[len(ticks) // 2]
seen["ticks"] = len(ticks)
print("RESULT " + json.dumps(seen))
