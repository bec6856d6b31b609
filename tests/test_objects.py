"""blender_data.objects on every Blender module at hand: Curve and Grease Pencil v3 sketches, built,
baked, saved and reopened in a fresh subprocess (tests/blender_scripts/objects_check.py).

The extension claims Blender 4.5 LTS and 5.0, whose animation and Grease Pencil APIs differ, so the
same checks run under each interpreter: the project's own (bpy 5.0.1 from the dev extras) and a
Blender 4.5 module when one is installed (``DOODLE4D_BPY45_PYTHON``, default .venv45). The script
asserts on what it reads back from the saved file, each check with a message:

* a plain Curve holds the control points as FREE handles (outer ones mirrored), in black ink;
* baked Curve keyframes (the per-point bake, a key on every frame) hold every frame at
  ``start + k * step``, evaluate to it, and a re-bake replaces them (same F-curves, same keys);
  depth colours ramp near → far by stroke depth;
* a Grease Pencil drawing holds one sampled stroke per Bézier (ends at P0 and P3, on the curve),
  one drawing per baked frame, the build's own frame kept, re-baking adds none; depth colours are
  the points' vertex colours on every frame;
* the documents survive save and reload;
* ``build_sketch_objects`` (what Generate, Import and the batch use) makes the asked-for objects
  with their names and selection, bakes the frames onto each (the Curve's as a rig: a rigid motion
  keys only the object's 9 transform channels, and shows the frames within the key tolerance),
  reuses or removes a live preview.
* a sketch of 3000 strokes (built in bulk, numpy control points, as Import and the batch pass them)
  holds every stroke: 3000 FREE two-point splines with the control points, 3000 pencil strokes on
  the curve with depth colours. No timing is asserted (``bench/blender_import.py`` times it).
"""

from __future__ import annotations

import ast
import os
from pathlib import Path

import pytest

from tests.helpers import BLENDER_PYTHONS, BPY45, ROOT, run_blender_script

SCRIPT = ROOT / "tests" / "blender_scripts" / "objects_check.py"
ENV = dict(os.environ, OMP_NUM_THREADS="1")


def imported_names(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            names.add("." * node.level + (node.module or "").split(".")[0])
            if node.level and not node.module:
                names |= {"." + alias.name for alias in node.names}
    return names


@pytest.mark.parametrize("module", ["objects.py", "pencil.py", "object_data.py"])
def test_module_imports_only_bpy_numpy_stdlib_strokes_and_rig(module: str) -> None:
    """The object builders run inside a stock Blender (which ships numpy): no torch or ``core`` at
    import."""
    names = imported_names(ROOT / "doodle4d_addon" / "blender_data" / module)
    allowed = {"__future__", "json", "collections", "bpy", "bpy_extras", "numpy", "..bake", ".object_data",
               ".pencil"}  # fmt: skip
    assert names <= allowed, names


def test_rig_imports_no_blender() -> None:
    """rig.py, the numbers of a bake, is numpy and the standard library only (tested without bpy)."""
    assert imported_names(ROOT / "doodle4d_addon" / "bake" / "rig.py") <= {
        "__future__",
        "math",
        "dataclasses",
        "typing",
        "numpy",
    }


@pytest.mark.blender
@pytest.mark.parametrize("python", BLENDER_PYTHONS)
def test_objects_built_baked_saved_and_reopened(python: Path, tmp_path: Path) -> None:
    version = "4.5" if python == BPY45 else ""
    run_blender_script(python, SCRIPT, tmp_path, version, env=ENV)
