"""The motion for other tools, read back: USD BasisCurves with a time sample per frame, and the
animated GLB in pygltflib and in Blender's own glTF importer (5.0 and 4.5)."""

from __future__ import annotations

import numpy as np
import pytest

from doodle4d.core.document.interchange import (
    TUBE_SAMPLES,
    bezier_samples,
    glb_frames,
    tube_rings,
    write_glb,
    write_usd,
)
from doodle4d.core.document.sketch import SketchDocument
from tests.helpers import ROOT, moving_sketch, run_blender_script

RADIUS = 0.005


@pytest.mark.parametrize("suffix", [".usda", ".usd"])
def test_usd_points_at_time_k_are_frame_k(tmp_path, suffix):
    from pxr import Usd, UsdGeom

    document = moving_sketch()
    path = write_usd(document, tmp_path / f"sketch{suffix}")
    stage = Usd.Stage.Open(str(path))
    curves = UsdGeom.BasisCurves(stage.GetPrimAtPath("/Sketch/Strokes"))
    assert (curves.GetTypeAttr().Get(), curves.GetBasisAttr().Get()) == ("cubic", "bezier")
    assert list(curves.GetCurveVertexCountsAttr().Get()) == [4] * document.num_strokes
    assert UsdGeom.GetStageUpAxis(stage) == "Z" and stage.GetTimeCodesPerSecond() == document.fps
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, document.num_frames - 1)
    assert curves.GetWidthsAttr().Get()[0] > 0 and curves.GetWidthsInterpolation() == "constant"
    points = curves.GetPointsAttr()
    assert points.GetNumTimeSamples() == document.num_frames
    for k, frame in enumerate(document.frames):
        got = np.asarray(points.Get(Usd.TimeCode(k)))
        assert np.abs(got - frame.reshape(-1, 3)).max() < 1e-6, k
    default = np.asarray(points.Get(Usd.TimeCode.Default()))
    assert np.abs(default - document.control_points.reshape(-1, 3)).max() < 1e-6


def test_a_static_sketch_is_usd_curves_without_time_samples(tmp_path):
    from pxr import Usd, UsdGeom

    document = SketchDocument(moving_sketch().control_points)
    stage = Usd.Stage.Open(str(write_usd(document, tmp_path / "static.usda")))
    points = UsdGeom.BasisCurves(stage.GetPrimAtPath("/Sketch/Strokes")).GetPointsAttr()
    assert points.GetNumTimeSamples() == 0
    assert np.abs(np.asarray(points.Get()) - document.control_points.reshape(-1, 3)).max() < 1e-6


def test_the_glb_plays_every_frame_by_one_weights_animation(tmp_path):
    import pygltflib

    document = moving_sketch()
    path = write_glb(document, tmp_path / "sketch.glb", radius=RADIUS)
    gltf = pygltflib.GLTF2.load(str(path))
    assert len(gltf.animations) == 1 and len(gltf.animations[0].samplers) == 1
    assert gltf.animations[0].channels[0].target.path == "weights"
    frames, times = glb_frames(path)
    assert np.allclose(times, np.arange(document.num_frames) / document.fps)
    assert len(gltf.meshes[0].primitives[0].targets) == document.num_frames - 1
    expected = tube_rings(bezier_samples(document.frames, TUBE_SAMPLES), RADIUS).reshape(frames.shape)
    assert np.abs(frames - expected).max() < 1e-5
    static = glb_frames(write_glb(SketchDocument(document.control_points), tmp_path / "s.glb"))
    assert static[0].shape[0] == 1 and static[1].size == 0


@pytest.mark.blender
def test_blenders_gltf_importer_plays_the_motion(tmp_path, blender_python):
    document = moving_sketch(strokes=6, frames=10)
    path = write_glb(document, tmp_path / "sketch.glb", radius=RADIUS)
    expected = tube_rings(bezier_samples(document.frames, TUBE_SAMPLES), RADIUS).reshape(10, -1, 3)
    np.save(tmp_path / "expected.npy", expected)
    script = ROOT / "tests" / "blender_scripts" / "gltf_motion.py"
    run_blender_script(blender_python, script, path, tmp_path / "expected.npy", document.fps)
