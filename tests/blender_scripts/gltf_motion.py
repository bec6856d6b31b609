"""Blender's own glTF importer reads 4-Doodle's animated GLB: one mesh with a shape key per frame
after the first and their action, and at each frame the evaluated mesh is the sketch's frame.

argv: the .glb, the expected vertices of every frame (.npy, (K, V, 3), Blender axes), the
document's fps. Prints ``OK`` once every check has passed.
"""

import sys

import bpy
import numpy as np

glb, expected_path, fps = sys.argv[1], sys.argv[2], float(sys.argv[3])
expected = np.load(expected_path)
bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.import_scene.gltf(filepath=glb)
meshes = [o for o in bpy.data.objects if o.type == "MESH"]
assert len(meshes) == 1, f"one mesh expected, got {[o.name for o in bpy.data.objects]}"
obj = meshes[0]
keys = obj.data.shape_keys
assert keys is not None and len(keys.key_blocks) == len(expected), (
    f"{len(expected) - 1} shape keys and the basis expected, got {keys and len(keys.key_blocks)}"
)
assert keys.animation_data and keys.animation_data.action, "the shape keys have no action"
scene_fps = bpy.context.scene.render.fps / bpy.context.scene.render.fps_base
worst = 0.0
for k, frame in enumerate(expected):
    bpy.context.scene.frame_set(round(k * scene_fps / fps))
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh = evaluated.to_mesh()
    points = np.empty(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", points)
    evaluated.to_mesh_clear()
    points = (
        points.reshape(-1, 3) @ np.asarray(obj.matrix_world)[:3, :3].T + np.asarray(obj.matrix_world)[:3, 3]
    )
    assert points.shape == frame.shape, f"frame {k}: {points.shape} vertices, expected {frame.shape}"
    worst = max(worst, float(np.abs(points - frame).max()))
assert worst < 1e-4, f"the imported animation is {worst} from the sketch's frames"
print(f"WORST {worst:.3g}")
print("OK")
