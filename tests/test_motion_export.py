"""File → Export → 4-Doodle Motion in Blender 5.0 and 4.5 (the bpy module): an animated .glb and
USD curves of the active sketch, read back here. Blender 4.5 here has neither pygltflib nor pxr,
so its files come from the backend Python (the worker's export request): both ways are tested."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from doodle4d.core.document.interchange import TUBE_SAMPLES, bezier_samples, glb_frames, tube_rings
from doodle4d.core.document.sketch import SketchDocument
from tests.helpers import ROOT, moving_sketch, run_blender_script

SCRIPT = ROOT / "tests" / "blender_scripts" / "motion_export.py"

pytestmark = pytest.mark.blender


def test_export_motion_writes_files_other_tools_read(tmp_path, blender_python, extension_zip):
    from pxr import Usd, UsdGeom

    from doodle4d.core.config.recorded import stroke_radius

    document = moving_sketch(strokes=5, frames=6)
    sketch = document.save(tmp_path / "moving.json")
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), OMP_NUM_THREADS="1")
    result = run_blender_script(
        blender_python, SCRIPT, extension_zip, sys.executable, sketch, tmp_path, env=env
    )
    via = "in Blender" if "LIBRARIES yes" in result.stdout else "by the backend"
    print(f"the files were written {via}")
    frames, times = glb_frames(tmp_path / "moving.glb")
    expected = tube_rings(bezier_samples(document.frames, TUBE_SAMPLES), stroke_radius({}))
    assert np.abs(frames - expected.reshape(frames.shape)).max() < 1e-5, via
    assert np.allclose(times, np.arange(6) / document.fps), via
    for name in ("moving.usda", "moving.usdc"):
        stage = Usd.Stage.Open(str(tmp_path / name))
        points = UsdGeom.BasisCurves(stage.GetPrimAtPath("/Sketch/Strokes")).GetPointsAttr()
        for k, frame in enumerate(document.frames):
            got = np.asarray(points.Get(Usd.TimeCode(k)))
            assert np.abs(got - frame.reshape(-1, 3)).max() < 1e-6, (name, k, via)
    assert SketchDocument.load(sketch).num_frames == 6
