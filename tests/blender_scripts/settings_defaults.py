"""In a fresh Blender with the extension installed: every option's panel property (and the
Generate / Animate / Sketch Selected Mesh operators' keyword arguments for it) has the default,
description and bounds that the settings dataclasses declare. Each check asserts with a message;
prints ``OK`` at the end.

argv: zip, JSON of {option name: {"default", "doc", "min", "soft_max", "keywords": {operator: property}}}
"""

import json
import math
import sys

import bpy

zip_path, expected = sys.argv[1], json.loads(sys.argv[2])
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
panel = bpy.context.scene.doodle4d.bl_rna.properties
operators = {
    "generate": bpy.ops.doodle4d.generate,
    "animate": bpy.ops.doodle4d.animate,
    "sketch_mesh": bpy.ops.doodle4d.sketch_mesh,
}

for name, want in expected.items():
    targets = [("panel", panel[name])]
    targets += [
        (f"{op}({prop}=)", operators[op].get_rna_type().properties[prop])
        for op, prop in want["keywords"].items()
    ]
    for where, prop in targets:
        default = prop.default
        if prop.type == "FLOAT":
            assert abs(default - want["default"]) < 1e-6, (
                f"{where} {name}: default {default} != {want['default']}"
            )
        else:
            assert default == want["default"], f"{where} {name}: default {default!r} != {want['default']!r}"
        assert prop.description == want["doc"], f"{where} {name}: description {prop.description!r}"
        if "min" in want:
            # Blender stores float bounds in single precision.
            close = math.isclose(prop.hard_min, want["min"], rel_tol=1e-6)
            assert close, f"{where} {name}: min {prop.hard_min}"
        if "soft_max" in want:
            assert math.isclose(prop.soft_max, want["soft_max"], rel_tol=1e-6), f"{where} {name}: soft max"
print("OK")
