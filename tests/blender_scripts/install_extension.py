"""Run in a fresh process (BLENDER_USER_RESOURCES points at an empty folder): install the
extension zip given as argv[1] the way Install from Disk does, then disable and enable it,
checking each step; then that a greyed-out Bake or Export says why in the product's words and that
a bad preset name writes nothing; prints ``OK`` once all have passed."""

import sys

import bpy

MODULE = "bl_ext.user_default.doodle4d"
addons = bpy.context.preferences.addons
done = bpy.ops.extensions.package_install_files(
    filepath=sys.argv[1], repo="user_default", enable_on_install=True
)
assert done == {"FINISHED"}, f"installing gave {done}"
assert MODULE in addons, f"{MODULE} is not enabled after installing"
bpy.ops.preferences.addon_disable(module=MODULE)
assert MODULE not in addons, f"{MODULE} is still enabled after disabling"
bpy.ops.preferences.addon_enable(module=MODULE)
assert MODULE in addons, f"{MODULE} is not enabled after enabling again"

# A greyed-out button says why, in the product's words (not Blender's "context is incorrect"): the
# startup scene's active object is a mesh, not a sketch.
for operator, sentence in [
    ("bake", "Select a 4-Doodle sketch (made by Generate or Import) to bake its motion"),
    ("export_sketch", "Select a sketch: a Curve or Grease Pencil object"),
    ("export_motion", "Select a sketch: a Curve or Grease Pencil object"),
]:
    try:
        getattr(bpy.ops.doodle4d, operator)()
    except RuntimeError as exc:
        assert sentence in str(exc) and "context is incorrect" not in str(exc), f"{operator}: {exc}"
    else:
        raise AssertionError(f"{operator} ran with nothing selected")


# A bad preset name writes nothing; a good one is saved.
def preset_files():
    from pathlib import Path

    return {p for folder in bpy.utils.preset_paths("doodle4d") for p in Path(folder).glob("*.py")}


before = preset_files()
for name, words in [
    ("", "Give the preset a name."),
    ("two\nlines", "line break"),
    ("Draft", "'Draft' is a built-in preset"),
]:  # (a longer name: Blender cuts it at 64)
    try:  # an operator's error report reaches a script as a RuntimeError with its sentence
        bpy.ops.doodle4d.preset_add(name=name)
    except RuntimeError as exc:
        assert words in str(exc), f"preset {name!r}: {exc}"
    else:
        raise AssertionError(f"preset {name!r} was not refused")
    assert preset_files() == before, f"preset {name!r} wrote a file"
assert bpy.ops.doodle4d.preset_add(name="My Look") == {"FINISHED"}
made = preset_files() - before
assert [p.stem for p in made] == ["My_Look"], made
print("OK")
