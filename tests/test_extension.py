"""The installed extension end to end in Blender (the bpy module), through the real worker.

The scripts in tests/blender_scripts check each step in the Blender process, with a message; here
each runs in a fresh process under Blender 5.0 and 4.5 (no torch needed in it), with .venv's Python
as the worker backend.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

import build
from tests.conftest import run_blender_script

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "tests" / "blender_scripts"

pytestmark = [pytest.mark.blender, pytest.mark.models]


def blender_env(tmp_path: Path) -> dict:
    return dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), OMP_NUM_THREADS="1")


def test_generate_animate_bake_save_reload(tmp_path, blender_python, tiny_sd_eps, tiny_t2v_eps):
    """Errors leave no object behind; Generate makes a Curve and a Grease Pencil object holding the
    document; Animate + Bake key the document's frames at the panel's start and step, re-baking
    replaces the keys; save/reload and export/import keep the document and the motion."""
    archive = build.build(tmp_path / "dist")
    args = [archive, sys.executable, tiny_sd_eps, tiny_t2v_eps, tmp_path]
    run_blender_script(
        blender_python, SCRIPTS / "extension_e2e.py", *args, env=blender_env(tmp_path), timeout=600
    )


def test_cancel_and_killed_worker_leave_a_consistent_scene(tmp_path, blender_python, tiny_sd_eps):
    """Cancel keeps the sketch so far (matching its document); a killed worker is reported, its
    half-made preview removed, and Blender carries on."""
    archive = build.build(tmp_path / "dist")
    run_blender_script(
        blender_python, SCRIPTS / "extension_cancel.py", archive, sys.executable, tiny_sd_eps,
        env=blender_env(tmp_path), timeout=600,
    )  # fmt: skip
