"""In a fresh Blender with the extension installed: the panel's and
the operators' properties for the guidance scales have sliders that end where the settings
dataclasses' bounds end, and a value typed past them (1e38) is refused by Generate in one sentence
before any worker starts, not clamped; and Generate refuses a prompt with a control character before any
worker starts, with the sentence the batch and the worker give. Each check asserts with a
message; prints ``OK`` at the end.

argv: zip, JSON of {"max": {option: bound}, "prompt": text, "refusal": the batch's sentence}
"""

import json
import sys

import bpy

zip_path, expected = sys.argv[1], json.loads(sys.argv[2])
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
scene = bpy.context.scene.doodle4d
for name, bound in expected["max"].items():
    props = [scene.bl_rna.properties[name], bpy.ops.doodle4d.generate.get_rna_type().properties.get(name)]
    for prop in [p for p in props if p is not None]:
        assert prop.soft_max <= bound * (1 + 1e-6), (
            f"{name}: the slider ends at {prop.soft_max}, past {bound}"
        )
    default = getattr(scene, name)
    setattr(scene, name, 1e38)  # typed past the slider: kept as typed, refused when run (not clamped)
    try:
        bpy.ops.doodle4d.generate(prompt="a horse")
    except RuntimeError as exc:
        assert "at most" in str(exc), f"{name}: Generate said {exc}"
    else:
        raise AssertionError(f"Generate ran with {name} = 1e38")
    assert not bpy.context.window_manager.doodle4d_run.running, f"{name}: a job started"
    setattr(scene, name, default)

try:
    bpy.ops.doodle4d.generate(prompt=expected["prompt"])
except RuntimeError as exc:
    message = str(exc)
else:
    raise AssertionError("Generate ran with a control character in its prompt")
assert expected["refusal"] in message, f"Generate said {message!r}, not {expected['refusal']!r}"
assert not bpy.context.window_manager.doodle4d_run.running, "a job started"
print("OK")
