"""Sketch Selected Mesh end to end in Blender 5.0 and 4.5 (the bpy module), through the real worker.

tests/blender_scripts/sketch_mesh.py installs the built zip in a fresh process, with .venv's Python
as the worker backend (no model: the mesh guides alone), and checks each step with a message: the
errors, the panel's rows, the world-space evaluated mesh sent to the worker, the request, and that
the sketch of a moved, rotated, non-uniformly scaled object with a modifier lies on its surface.
"""

from __future__ import annotations

import os
import sys

import pytest

from tests.helpers import ROOT, run_blender_script

SCRIPT = ROOT / "tests" / "blender_scripts" / "sketch_mesh.py"

pytestmark = pytest.mark.blender


def test_sketch_selected_mesh_lies_on_the_object(tmp_path, blender_python, extension_zip):
    """No active mesh or no faces: one sentence, nothing changed. Otherwise the sketch, named after
    the object, lies on its evaluated world-space surface (mean distance under 2 % of the
    bounding-box diagonal) and spans it; Generate with the panel's Mesh File (a Y-up OBJ) lies on
    the mesh Blender's OBJ importer makes of it."""
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), OMP_NUM_THREADS="1")
    result = run_blender_script(
        blender_python, SCRIPT, extension_zip, sys.executable, tmp_path, env=env, timeout=300
    )
    shown = ("PRECISION", "FIRST PREVIEW")  # the measured numbers, for the log
    print(*(line for line in result.stdout.splitlines() if any(word in line for word in shown)), sep="\n")


@pytest.mark.blender
def test_blender_quits_after_the_mesh_panel_asked_for_its_worker(tmp_path, blender_python, extension_zip):
    """The Mesh panel's prestart timer, never run in the background, does not keep Blender from
    exiting (it hung the Blender 4.5 module at exit)."""
    env = {"BLENDER_USER_RESOURCES": str(tmp_path / "user"), "PATH": "/usr/bin:/bin"}
    script = ROOT / "tests" / "blender_scripts" / "panel_exit.py"
    run_blender_script(blender_python, script, extension_zip, env=env, timeout=60)
