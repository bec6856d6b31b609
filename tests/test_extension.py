"""The installed extension end to end in Blender (the bpy module), through the real worker."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

import build

ROOT = Path(__file__).resolve().parents[1]


def test_generate_animate_bake_save_reload(tmp_path, blender_python, tiny_sd_eps, tiny_t2v_eps):
    """Blender (5.0 or 4.5, no torch needed in it) with .venv's Python as the worker backend."""
    archive = build.build(tmp_path / "dist")
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), OMP_NUM_THREADS="1")
    script = ROOT / "tests" / "blender_scripts" / "extension_e2e.py"
    args = [str(archive), sys.executable, str(tiny_sd_eps), str(tiny_t2v_eps), str(tmp_path)]
    result = subprocess.run(
        [str(blender_python), str(script), *args], env=env, capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    seen = json.loads(next(x for x in result.stdout.splitlines() if x.startswith("RESULT "))[7:])
    assert seen["enabled"]
    # Errors are one sentence each, and leave no object behind.
    assert "cannot be started" in seen["missing_backend"]
    assert "prompt is empty" in seen["empty_prompt"]
    assert "does not exist" in seen["bad_model"]
    assert seen["objects_after_errors"] == []
    # Generate: a Curve and a Grease Pencil object; the curve's points are the document's.
    generated = seen["generate"]
    assert len([t for t in generated["types"] if t == "CURVE"]) == 1 and len(generated["types"]) == 2
    assert np.allclose(generated["points"], generated["document_points"], atol=1e-5)
    # Animate + Bake: keys at 10, 12, 14, 16 whose values are the document's frames.
    frames = np.asarray(seen["animate"]["frames"])  # (K, N, 4, 3)
    keys = seen["animate"]["keys"]
    assert frames.shape == (4, 5, 4, 3) and seen["animate"]["motion_prompt"] == "a horse galloping"
    co = keys["splines[2].bezier_points[1].co[1]"]
    assert [t for t, _ in co] == [10, 12, 14, 16]
    assert np.allclose([v for _, v in co], frames[:, 2, 3, 1], atol=1e-5)
    assert np.allclose([v for _, v in keys["splines[0].bezier_points[1].handle_left[0]"]], frames[:, 0, 2, 0])
    # Re-baking replaced the keys: same F-curves, same number of keys.
    assert keys.keys() == seen["animate"]["keys_before_rebake"].keys()
    assert all(len(v) == 4 for v in keys.values()) and len(keys) == 5 * 2 * 3 * 3
    # Save and reload: the document and the keyframes are intact.
    assert np.allclose(seen["reloaded"]["document"]["frames"], frames)
    assert seen["reloaded"]["keys"] == keys
    # Export then import gives the same strokes back, with the motion baked.
    assert seen["imported"]["keys"] == len(keys)
    assert len(seen["imported"]["points"]) == 5


def test_cancel_and_killed_worker_leave_a_consistent_scene(tmp_path, blender_python, tiny_sd_eps):
    archive = build.build(tmp_path / "dist")
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), OMP_NUM_THREADS="1")
    script = ROOT / "tests" / "blender_scripts" / "extension_cancel.py"
    result = subprocess.run(
        [str(blender_python), str(script), str(archive), sys.executable, str(tiny_sd_eps)],
        env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    seen = json.loads(next(x for x in result.stdout.splitlines() if x.startswith("RESULT "))[7:])
    cancel, kill = seen["cancel"], seen["kill"]
    # Cancel: the operator finishes, keeps the sketch so far, and the curve matches its document.
    assert cancel["error"] == "" and not cancel["running"] and cancel["curves"] == 1
    assert "Cancelled" in cancel["message"]
    assert np.allclose(cancel["points"], cancel["document_points"], atol=1e-5)
    # Killed worker: Blender carries on, the operator reports it, the half-made preview is removed.
    assert "stopped unexpectedly" in kill["error"] and not kill["running"] and kill["curves"] == 0
    assert seen["ticks"] > 10
