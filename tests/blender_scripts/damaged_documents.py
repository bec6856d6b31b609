"""In a fresh Blender (BLENDER_USER_RESOURCES empty): install the extension zip and check that a
damaged document, stored on an object or in a file, is one sentence from every operator that
reads it (Export, Animate, Bake; Import) and that nothing is lost: the object keeps its strokes
and its stored text, no file is written, no object is added. Each check asserts with a message;
the script prints ``CASES <n>`` and then ``OK`` once all have passed.

argv: zip, work folder
"""

import json
import sys
from pathlib import Path

import bpy
from operator_calls import attempt

zip_path, work = sys.argv[1:3]
work = Path(work)
MODULE = "bl_ext.user_default.doodle4d"


def one_sentence(error: str, *needles: str) -> None:
    text = error.removeprefix("Error: ").strip()
    assert text, "the operator did not refuse"
    assert "Traceback" not in error and "\n" not in text, f"not one line: {error!r}"
    for needle in needles:
        assert needle in text, f"{needle!r} not in {text!r}"


def curve_points(obj) -> list:
    return [
        tuple(p.co) + tuple(p.handle_left) + tuple(p.handle_right)
        for s in obj.data.splines
        for p in s.bezier_points
    ]


bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
assert MODULE in bpy.context.preferences.addons, f"{MODULE} not enabled after install"
bpy.ops.wm.read_homefile(use_empty=True)
scene = bpy.context.scene

# A real sketch with motion, imported through the operator.
strokes = [[[0.1 * i, 0.0, 0.1 * j] for j in range(4)] for i in range(3)]
frames = [[[[x + 0.01 * k, y, z] for x, y, z in stroke] for stroke in strokes] for k in range(3)]
document = {
    "format": "doodle4d.sketch",
    "version": 1,
    "prompt": "a cat",
    "motion_prompt": "a cat jumping",
    "fps": 8.0,
    "control_points": strokes,
    "frames": frames,
}
good = work / "good.json"
good.write_text(json.dumps(document), encoding="utf-8")
bpy.ops.doodle4d.import_sketch(filepath=str(good))
obj = bpy.context.active_object
assert obj is not None and obj.type == "CURVE" and len(obj.data.splines) == 3, (
    "the good sketch did not import"
)
stored_ok = obj["doodle4d_sketch"]
points_ok = curve_points(obj)

damaged = {
    "cut short": stored_ok[: len(stored_ok) // 2],
    "deep nesting": "[" * 100_000,
    "a 5000-digit integer": stored_ok.replace('"version": 1', '"version": ' + "9" * 5000),
    "NaN": stored_ok.replace('"fps": 8.0', '"fps": NaN'),
    "ragged strokes": json.dumps({**document, "control_points": [[[0, 0, 0]] * 4, [[0, 0]] * 4]}),
    "wrong settings": json.dumps({**document, "settings": {"stage1": {"camera": {"width": "wide"}}}}),
    "a JSON list": "[1, 2, 3]",
}
cases = 0
for name, text in damaged.items():
    obj["doodle4d_sketch"] = text
    target = work / f"export-{len(name)}.json"
    for label, run in (
        ("Export", lambda target=target: bpy.ops.doodle4d.export_sketch(filepath=str(target))),
        ("Animate", lambda: bpy.ops.doodle4d.animate(motion_prompt="a cat jumping")),
        ("Bake", lambda: bpy.ops.doodle4d.bake()),
    ):
        objects_before = sorted(o.name for o in bpy.data.objects)
        error = attempt(run)
        try:
            one_sentence(error, "is damaged", obj.name, "doodle4d_sketch")
        except AssertionError as exc:
            raise AssertionError(f"{label} of a stored document with {name}: {exc}") from None
        assert obj["doodle4d_sketch"] == text, f"{label} ({name}) changed the stored document"
        assert curve_points(obj) == points_ok, f"{label} ({name}) changed the strokes"
        assert sorted(o.name for o in bpy.data.objects) == objects_before, f"{label} ({name}) added objects"
        assert not target.exists(), f"{label} ({name}) wrote {target}"
        cases += 1

# A stored property that is not text at all.
obj["doodle4d_sketch"] = 42
one_sentence(attempt(lambda: bpy.ops.doodle4d.bake()), "is damaged", "not text")
cases += 1
obj["doodle4d_sketch"] = stored_ok
bpy.ops.doodle4d.bake()  # the repaired document bakes again
cases += 1

# Import: a hostile or damaged file is one sentence and adds nothing.
files = {
    "deep.json": "[" * 100_000,
    "digits.json": '{"format": "doodle4d.sketch", "version": ' + "1" * 5000 + "}",
    "cut.json": good.read_text()[:40],
    "binary.json": None,
    "far.json": json.dumps({**document, "control_points": [[[1e300, 0, 0]] * 4]}),
    "many-frames.json": json.dumps({**document, "frames": [frames[0]] * 10_001}),
}
for name, text in files.items():
    path = work / name
    if text is None:
        path.write_bytes(b"\xff\xfe\x00PK\x03\x04")
    else:
        path.write_text(text, encoding="utf-8")
    before = sorted(o.name for o in bpy.data.objects)
    error = attempt(lambda path=path: bpy.ops.doodle4d.import_sketch(filepath=str(path)))
    try:
        one_sentence(error)
    except AssertionError as exc:
        raise AssertionError(f"Import of {name}: {exc}") from None
    assert sorted(o.name for o in bpy.data.objects) == before, f"Import of {name} added objects"
    cases += 1

# An animated sketch of more strokes than a Curve's motion is keyed for: imported without its
# motion (a warning, the document kept whole on the object), and Bake says why in one sentence.
many = [[[0.001 * i, 0.0, 0.01 * j] for j in range(4)] for i in range(4097)]
big = work / "big.json"
big.write_text(json.dumps({**document, "control_points": many, "frames": [many, many]}), encoding="utf-8")
bpy.ops.doodle4d.import_sketch(filepath=str(big))
imported = bpy.context.active_object
assert imported is not obj and len(imported.data.splines) == 4097, "the big sketch did not import"
assert imported.data.animation_data is None, "a 4097-stroke Curve was keyed"
assert '"frames": [[[[' in imported["doodle4d_sketch"], "the big sketch's motion was not kept"
one_sentence(attempt(lambda: bpy.ops.doodle4d.bake()), "4,097 strokes", "Grease Pencil")
cases += 2

print(f"CASES {cases}")
print("OK")
