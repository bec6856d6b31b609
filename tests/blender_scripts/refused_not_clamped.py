"""In a fresh Blender (BLENDER_USER_RESOURCES empty): install the extension zip and check that a
value the batch refuses is refused by the panel too, in one sentence, never clamped or truncated:
every bounded option set past either bound, as an operator's keyword argument and as the panel's
property (the value kept as typed, Generate or Animate refusing it before any worker starts), text
past its limit, an unknown enum item, presets that set such values (nothing applied), Bake's and
Import's Frame Step and Key Tolerance; and that an export with no file name (or a folder's) is one
sentence that writes nothing, and a "//" path lands beside the .blend. Every case is checked and
named when it fails (``FAILED <case>: <why>``); prints ``CASES <n>`` and ``OK`` once all pass.

argv: zip, work folder
"""

import json
import os
import sys
from pathlib import Path

import bpy
from operator_calls import attempt

zip_path, work = sys.argv[1:3]
work = Path(work)
MODULE = "bl_ext.user_default.doodle4d"

bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
assert MODULE in bpy.context.preferences.addons, f"{MODULE} not enabled after install"
# No backend: a request that is not refused fails to start a worker (it never runs for minutes).
bpy.context.preferences.addons[MODULE].preferences.backend_python = str(work / "no-such-python")
requests = __import__(f"{MODULE}.core.config.requests", fromlist=["OPTIONS"])
job_requests = __import__(f"{MODULE}.properties.job_requests", fromlist=["GENERATE_KEYWORDS"])

bpy.ops.wm.read_homefile(use_empty=True)
scene = bpy.context.scene
s = scene.doodle4d
strokes = [[[0.1 * i, 0.0, 0.1 * j] for j in range(4)] for i in range(3)]
frames = [[[[x + 0.01 * k, y, z] for x, y, z in stroke] for stroke in strokes] for k in range(3)]
document = {"format": "doodle4d.sketch", "version": 1, "prompt": "a cat", "motion_prompt": "a cat jumping",
            "fps": 8.0, "control_points": strokes, "frames": frames}  # fmt: skip
sketch_file = work / "cat.json"
sketch_file.write_text(json.dumps(document), encoding="utf-8")
bpy.ops.doodle4d.import_sketch(filepath=str(sketch_file))
sketch = bpy.context.active_object
assert sketch is not None and sketch.type == "CURVE", "the sketch did not import"

cases, failed = 0, []


def check(name: str, run, *needles: str, after=None) -> None:
    """``run`` must be refused in one sentence holding ``needles``; ``after()`` checks what stays."""
    global cases
    cases += 1
    objects_before = sorted(o.name for o in bpy.data.objects)
    try:
        error = attempt(run)
        text = error.removeprefix("Error: ").strip()
        assert text, "not refused: it ran"
        assert "Traceback" not in error and "\n" not in text, f"not one line: {error[-300:]!r}"
        for needle in needles:
            assert needle in text, f"{needle!r} not in {text!r}"
        assert sorted(o.name for o in bpy.data.objects) == objects_before, "objects were added"
        if after is not None:
            after()
    except Exception as exc:  # noqa: BLE001  (every case is reported, not only the first)
        failed.append(f"FAILED {name}: {type(exc).__name__}: {exc}")


INT32 = (-(2**31), 2**31 - 1)  # past these Blender's integer properties refuse a value themselves


def beyond(meta: dict) -> list:
    """A value past each bound of a setting (that a Blender property can hold)."""
    found = []
    if "min" in meta:
        found.append(meta["min"] - (1 if isinstance(meta["min"], int) else 0.5))
    if "max" in meta:
        found.append(meta["max"] + (1 if isinstance(meta["max"], int) else 0.5))
    return [v for v in found if not isinstance(v, int) or INT32[0] <= v <= INT32[1]]


def message(value) -> str:
    """The settings' refusal names the value (a size as ``W×H``)."""
    return f"not {value:g}" if isinstance(value, float) else f"not {value}"


# 1. Every bounded number, past either bound: as the operators' keywords and as the panel's value.
keywords = {"generate": job_requests.GENERATE_KEYWORDS, "animate": job_requests.ANIMATE_KEYWORDS}
runs = {
    "generate": lambda **kw: bpy.ops.doodle4d.generate(prompt="a cat", **kw),
    "animate": lambda **kw: bpy.ops.doodle4d.animate(motion_prompt="a cat jumping", **kw),
}
for option in requests.OPTIONS:
    meta = option.meta
    if isinstance(option.default, bool) or not isinstance(option.default, (int, float)):
        continue
    stage = option.paths[0].split(".")[0]
    for value in beyond(meta):
        for op, names in keywords.items():
            for prop, name in names.items():
                if name == option.name:
                    call = lambda op=op, prop=prop, value=value: runs[op](**{prop: value})  # noqa: E731
                    check(f"{op}({prop}={value})", call, "must be", message(value))

        def typed(option=option, value=value, stage=stage):
            setattr(s, option.name, value)
            kept = getattr(s, option.name)
            assert abs(kept - value) < 1e-6, f"the panel's {option.name} holds {kept}, not the {value} set"
            return runs[stage]()

        def reset(option=option):
            setattr(s, option.name, option.default)

        check(f"panel {option.name} = {value}", typed, "must be", message(value), after=reset)
        reset()

# 2. Text past its limit, and an enum item that does not exist.
for name in ("prompt", "negative_prompt", "image_model", "motion_negative_prompt", "video_model"):
    path = {"prompt": "generate.prompt"}.get(name) or requests.OPTION[name].paths[0]
    limit = requests.field_of(path).metadata["max_chars"]

    def long_text(name=name, limit=limit):
        setattr(s, name, "x" * (limit + 1))
        assert len(getattr(s, name)) == limit + 1, f"the panel's {name} was cut"
        if name == "prompt":  # the panel's prompt: Generate without its own
            return bpy.ops.doodle4d.generate()
        return runs["animate" if "video" in name or "motion" in name else "generate"]()

    def reset_text(name=name):
        setattr(s, name, requests.default_of(requests.OPTION[name].paths[0]) if name != "prompt" else "")

    check(f"panel {name} of {limit + 1} characters", long_text, f"must be at most {limit} characters",
          after=reset_text)  # fmt: skip
    reset_text()
check("generate(prompt=1001 characters)", lambda: bpy.ops.doodle4d.generate(prompt="x" * 1001),
      "must be at most 1000 characters")  # fmt: skip
cases += 1  # an enum item that does not exist: Blender refuses it itself, and the panel keeps its value
try:
    s.device = "gpu"
    failed.append("FAILED panel device = 'gpu': it was taken")
except TypeError:
    assert s.device == "auto"

# 3. Presets that set what a run refuses: not applied, the panel as it was.
presets = {
    "frames -3": "doodle4d.frames = -3",
    "size 10**9": "doodle4d.size = 10**9",
    "strokes 5000": "doodle4d.strokes = 5000",
    "guidance -1": "doodle4d.guidance_scale = -1.0",
    "device gpu": "doodle4d.device = 'gpu'",
    "strokes 8 then frames 1000": "doodle4d.strokes = 8\ndoodle4d.frames = 1000",
}
for label, body in presets.items():
    path = work / f"{label}.py"
    path.write_text(f"import bpy\ndoodle4d = bpy.context.scene.doodle4d\n{body}\n", encoding="utf-8")
    before = {o.name: getattr(s, o.name) for o in requests.OPTIONS}

    def unchanged(before=before):
        now = {o.name: getattr(s, o.name) for o in requests.OPTIONS}
        assert now == before, f"the panel changed: {sorted(k for k in now if now[k] != before[k])}"
        assert bpy.types.DOODLE4D_MT_presets.bl_label == "Presets", "the menu names the refused preset"

    check(f"preset {label}", lambda path=path: bpy.ops.doodle4d.preset_apply(filepath=str(path)),
          f"The preset '{label}' was not applied", after=unchanged)  # fmt: skip
good = work / "good.py"
good.write_text("import bpy\ndoodle4d = bpy.context.scene.doodle4d\ndoodle4d.frames = 16\n", encoding="utf-8")
cases += 1
try:
    error = attempt(lambda: bpy.ops.doodle4d.preset_apply(filepath=str(good)))
except AttributeError as exc:  # no such operator
    error = str(exc)
if error or s.frames != 16:
    failed.append(f"FAILED preset good: {error!r}, frames {s.frames}")
s.frames = requests.OPTION["frames"].default

# 4. Bake's and Import's Frame Step and Key Tolerance, and Animate's when it bakes.
check(
    "bake(frame_step=0)", lambda: bpy.ops.doodle4d.bake(frame_step=0), "Frame Step must be at least 1, not 0"
)
check("bake(key_tolerance=0.5)", lambda: bpy.ops.doodle4d.bake(key_tolerance=0.5),
      "Key Tolerance must be from 0 to 0.1, not 0.5")  # fmt: skip
for name, value, needle in (("frame_step", -2, "Frame Step"), ("key_tolerance", 0.25, "Key Tolerance")):
    setattr(s, name, value)
    check(f"import with the panel's {name} = {value}",
          lambda: bpy.ops.doodle4d.import_sketch(filepath=str(sketch_file)), needle)  # fmt: skip
    check(f"animate with the panel's {name} = {value}",
          lambda: bpy.ops.doodle4d.animate(motion_prompt="a cat jumping"), needle)  # fmt: skip
    setattr(s, name, {"frame_step": 3, "key_tolerance": 0.001}[name])
    bpy.context.view_layer.objects.active = sketch

# 5. Exports that name no file: one sentence, nothing written anywhere.
os.chdir(work)
(work / "a-folder").mkdir()
listing = sorted(os.listdir(work))


def nothing_written():
    assert sorted(os.listdir(work)) == listing, f"written: {set(os.listdir(work)) - set(listing)}"


for label, path in (("empty", ""), ("spaces", "  "), ("a folder", str(work / "a-folder")),
                    ("a folder's path", str(work / "new") + "/"), ("the working folder", ".")):  # fmt: skip
    needle = "No file name was given" if not path.strip() else "is a folder, not a file"
    for op in (bpy.ops.doodle4d.export_sketch, bpy.ops.doodle4d.export_motion):
        call = lambda op=op, path=path: op(filepath=path)  # noqa: E731
        check(f"{op.idname_py()} to {label}", call, needle, after=nothing_written)
bpy.ops.wm.save_as_mainfile(filepath=str(work / "scene.blend"), copy=False)
root_file = Path("/beside-the-blend.json")
cases += 1
error = attempt(lambda: bpy.ops.doodle4d.export_sketch(filepath="//beside-the-blend.json"))
if error or not (work / "beside-the-blend.json").is_file() or root_file.exists():
    failed.append(f"FAILED export_sketch to //: {error!r}, at the root: {root_file.exists()}")
    root_file.unlink(missing_ok=True)

print(f"CASES {cases}")
print("\n".join(failed))
assert not failed, f"{len(failed)} of {cases} cases failed"
print("OK")
