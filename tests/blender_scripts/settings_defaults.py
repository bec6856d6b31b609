"""In a fresh Blender with the extension installed: every option's panel property (and the
Generate / Animate / Sketch Selected Mesh operators' keyword arguments for it) has the default,
description and bounds that the settings dataclasses declare (as soft bounds: nothing is clamped).
Each check asserts with a message; prints ``OK`` at the end.

argv: zip, JSON of {option name: {"default", "doc", "min", "max", "soft_max", "keywords": {op: property}}}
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
        # The bounds are the slider's (soft): hard ones would clamp a value silently, where the
        # settings refuse it in one sentence. Blender stores float bounds in single precision.
        if "min" in want:
            close = math.isclose(prop.soft_min, want["min"], rel_tol=1e-6)
            assert close, f"{where} {name}: soft min {prop.soft_min}"
        highs = [want[key] for key in ("max", "soft_max") if key in want]
        if highs:
            assert math.isclose(prop.soft_max, min(highs), rel_tol=1e-6), f"{where} {name}: soft max"
        if prop.type in ("INT", "FLOAT"):
            full = (-(2**31), 2**31 - 1) if prop.type == "INT" else (-3.4e38, 3.4e38)
            assert prop.hard_min <= full[0] and prop.hard_max >= full[1] * (1 - 1e-6), (
                f"{where} {name}: hard bounds {prop.hard_min}..{prop.hard_max} would clamp"
            )
print("OK")
