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

from tests.helpers import ROOT, run_blender_script

SCRIPTS = ROOT / "tests" / "blender_scripts"

pytestmark = [pytest.mark.blender, pytest.mark.models]


def blender_env(tmp_path: Path) -> dict:
    return dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), OMP_NUM_THREADS="1")


def test_generate_animate_bake_save_reload(
    tmp_path, blender_python, tiny_sd_eps, tiny_t2v_eps, extension_zip
):
    """Errors leave no object behind; Generate makes a Curve and a Grease Pencil object holding the
    document; Animate + Bake key the document's frames at the panel's start and step, re-baking
    replaces the keys; save/reload and export/import keep the document and the motion."""
    args = [extension_zip, sys.executable, tiny_sd_eps, tiny_t2v_eps, tmp_path]
    run_blender_script(
        blender_python, SCRIPTS / "extension_e2e.py", *args, env=blender_env(tmp_path), timeout=600
    )


def test_cancel_and_killed_worker_leave_a_consistent_scene(
    tmp_path, blender_python, tiny_sd_eps, extension_zip
):
    """Cancel keeps the sketch so far (matching its document); a killed worker is reported, its
    half-made preview removed, and Blender carries on."""
    run_blender_script(
        blender_python, SCRIPTS / "extension_cancel.py", extension_zip, sys.executable, tiny_sd_eps,
        env=blender_env(tmp_path), timeout=600,
    )  # fmt: skip


def test_artist_workflow_refine_complete_run_state_presets_drop(
    tmp_path, blender_python, tiny_sd_eps, extension_zip
):
    """Complete keeps 4 locked strokes bit-identical and adds 8; Refine of a Grease Pencil drawing
    keeps its count; a file saved during a run reopens ready; loading a file stops the worker
    within 2 s; Draft/Paper and a saved preset; sub-panels; drag and drop (artist_workflow.py)."""
    import json

    import numpy as np

    from doodle4d.core.config.settings import InitSettings
    from doodle4d.core.document.sketch import SketchDocument
    from doodle4d.core.geometry.initialization import random_strokes
    from doodle4d.core.geometry.unit_frame import MeshFrame
    from doodle4d.core.optim.pipeline import STROKE_FRAME_RADIUS

    rng = np.random.default_rng(5)
    given = (rng.uniform(-1, 1, (4, 1, 3)) + rng.uniform(-0.4, 0.4, (4, 4, 3)).cumsum(1)) * 2 + [1, -0.5, 0.8]
    given = given.astype(np.float32)
    frame = MeshFrame.fit(given.reshape(-1, 3).astype(np.float64), STROKE_FRAME_RADIUS)
    new_init = frame.from_unit(random_strokes(InitSettings(num_strokes=8), 0).numpy())
    point = lambda k, i: [0.3 * k + 0.05 * i, 0.1 * i * (k % 2), 0.2 * k - 0.03 * i**2]  # noqa: E731
    drawn = [[point(k, i) for i in range(6)] for k in range(5)]
    expected = tmp_path / "expected.json"
    expected.write_text(json.dumps({"given": given.tolist(), "new_init": new_init.tolist(), "drawn": drawn}))
    for name, prompt in (("dropped", "a dropped horse"), ("second", "a second horse")):
        SketchDocument(control_points=given, prompt=prompt).save(tmp_path / f"{name}.json")
    run_blender_script(
        blender_python, SCRIPTS / "artist_workflow.py", extension_zip, sys.executable, tiny_sd_eps, tmp_path,
        expected, env=blender_env(tmp_path), timeout=600,
    )  # fmt: skip
