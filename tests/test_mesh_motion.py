"""A mesh of the artist's own, sketched and animated offline in Blender 5.0 and 4.5 (the bpy module),
through the panel's operators and the real worker: tests/blender_scripts/mesh_motion.py installs
the built zip in a fresh process, sketches a chair made of cubes (a shape the toy priors never
saw) with Sketch Selected Mesh and animates it with Animate on the toy video prior. Each Blender
runs one motion here (a jump in 5.0, a left turn in 4.5: the suite's time); how far it moves is
printed (bench/motion_fit.py) and reported in docs/models.md with all four motions in both."""

from __future__ import annotations

import os
import sys

import pytest

from tests.helpers import BPY45, ROOT, run_blender_script

SCRIPT = ROOT / "tests" / "blender_scripts" / "mesh_motion.py"

pytestmark = [pytest.mark.blender, pytest.mark.models, pytest.mark.slow]


def test_a_mesh_of_ones_own_is_sketched_and_animated_offline(tmp_path, blender_python, extension_zip):
    """Sketch Selected Mesh, then Animate with only a motion prompt and the toy video prior: the
    Mesh panel shows both, nothing is downloaded, the sketch moves (its eight frames finite,
    moved, in the sketch's neighbourhood) and the document records the motion search's choice."""
    motion = "turning left" if blender_python == BPY45 else "jumping"
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), OMP_NUM_THREADS="1")
    result = run_blender_script(
        blender_python, SCRIPT, extension_zip, sys.executable, tmp_path, motion, env=env, timeout=420
    )
    print(*(line for line in result.stdout.splitlines() if line.startswith("MOTION")), sep="\n")
