"""Blender's Alembic importer reads the batch's scene.abc back: one curves object whose points at
each keyed frame are the document's control points of that frame (P0 and P3 of every stroke as
the points, P1 and P2 as their handles).

argv: scene.abc, sketch.json, the first frame, the frame step, the largest distance allowed (the
bake's key tolerance). Prints ``OK`` once every check passed.
"""

import json
import sys

import bpy
import numpy as np

abc, sketch = sys.argv[1], sys.argv[2]
start, step, bound = int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5])
document = json.loads(open(sketch, encoding="utf-8").read())
frames = np.asarray(document["frames"] or [document["control_points"]])  # (K, N, 4, 3)
bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.wm.alembic_import(filepath=abc)
curves = [o for o in bpy.data.objects if o.type == "CURVES"]
assert curves, f"no curves object in the Alembic file: {[(o.name, o.type) for o in bpy.data.objects]}"
worst = 0.0
for obj, (k, frame) in ((o, f) for o in curves for f in enumerate(frames)):
    bpy.context.scene.frame_set(start + k * step)
    data = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
    n = len(data.points)
    assert n == 2 * frame.shape[0], f"frame {k}: {n} points for {frame.shape[0]} strokes"
    got = {}
    for name in ("position", "handle_right", "handle_left"):
        values = np.empty(3 * n)
        data.attributes[name].data.foreach_get("vector", values)
        got[name] = (
            values.reshape(-1, 2, 3) @ np.asarray(obj.matrix_world)[:3, :3].T
            + np.asarray(obj.matrix_world)[:3, 3]
        )
    rebuilt = np.stack(
        [got["position"][:, 0], got["handle_right"][:, 0], got["handle_left"][:, 1], got["position"][:, 1]], 1
    )
    worst = max(worst, float(np.linalg.norm(rebuilt - frame, axis=-1).max()))
assert worst <= bound, f"the Alembic file is {worst} from the document's frames (bound {bound})"
print(f"WORST {worst:.3g}")
print("OK")
