"""Import mesh files with Blender's own importers at their default settings and print what they
give: per file, the world-space bounding box of the imported objects and the world position of
their vertex farthest along ``direction``. The test compares them with ``core.mesh.load_mesh``.

argv: a JSON list of file paths, then a direction "x,y,z"; prints one JSON line and then ``OK``.
"""

import importlib
import json
import sys

import bpy
from mathutils import Vector

paths = json.loads(sys.argv[1])
direction = Vector([float(v) for v in sys.argv[2].split(",")])
# Bundled, but off in a bare bpy module; addon_utils is importable only once bpy is.
importlib.import_module("addon_utils").enable("io_scene_gltf2", default_set=True)


def import_file(path: str) -> None:
    suffix = path.rsplit(".", 1)[-1].lower()
    if suffix == "obj":
        bpy.ops.wm.obj_import(filepath=path)
    elif suffix in ("glb", "gltf"):
        bpy.ops.import_scene.gltf(filepath=path)
    elif suffix == "ply":
        bpy.ops.wm.ply_import(filepath=path)
    elif suffix == "stl":
        bpy.ops.wm.stl_import(filepath=path)
    else:
        raise AssertionError(f"no importer for {path}")


found = {}
for path in paths:
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj)
    import_file(path)
    meshes = [obj for obj in bpy.context.scene.objects if obj.type == "MESH"]
    assert meshes, f"the importer made no mesh object of {path}"
    points = [obj.matrix_world @ v.co for obj in meshes for v in obj.data.vertices]
    lo = [min(p[i] for p in points) for i in range(3)]
    hi = [max(p[i] for p in points) for i in range(3)]
    tip = max(points, key=lambda p: p.dot(direction))
    found[path] = {"bounds": [lo, hi], "tip": list(tip)}
print(json.dumps(found))
print("OK")
