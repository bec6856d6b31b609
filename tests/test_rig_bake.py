"""The rig bake: a sketch's motion as the object's transform plus the points' deformation, with only
the keys a tolerance needs, and edits read back.

Without Blender (``bake.rig``, numpy): the similarity fit recovers a known turn, scale and
move about the centre; Euler angles stay continuous through whole turns; the local points undo the
transform; each channel's keys keep every sample within the tolerance on the curve the replica of
Blender's auto-clamped F-curve draws (0 keys every sample; a channel within the tolerance of its
rest gets none; a loop closes on its first value).

In Blender 5.0 and 4.5 (tests/blender_scripts/rig_bake.py, through the installed extension's
operators), on a 24-frame, 16-stroke motion, every position as Blender evaluates it (world space):

* an exact rig bake (tolerance 0) shows the document's frames within 1e-5 of the sketch's size at
  every keyed frame, as the per-point bake does, and the two agree; the object has the 9 transform
  F-curves, its origin at the strokes' centre at rest, unturned, scale 1, the points relative to it;
* the default bake (the panel's: RIG, 1e-3 of the size) writes under a third of the per-frame keys
  and shows every keyed frame within √3 × the tolerance; the replica agrees with Blender's own
  F-curve evaluation at every scene frame, so Blender's check adds no key;
* a rigid motion keys only the object; a loop gets its closing key and a Cycles modifier on every
  keyed F-curve, and repeats within the tolerance;
* a re-bake replaces only its own F-curves (an animator's extra channels stay), POINTS removes the
  rig, RIG brings it back;
* halving the rig's rotation F-curves: the document read back (``document_of``, Export, Bake) holds
  the half-turn positions (1e-5 of the size) and half the fitted rotation angle per frame; Bake
  re-keys it at the panel's frames, reading it at the frames it was baked at;
* Import bakes in the panel's mode; everything survives save and reload.

And ``bench/bake_keys.py`` runs and reports fewer keys within the bound.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from tests.helpers import BLENDER_PYTHONS, BPY45, ROOT, run_blender_script

SCRIPT = ROOT / "tests" / "blender_scripts" / "rig_bake.py"


def load(name: str) -> ModuleType:
    """A ``bake`` module from its file, not through the package, so any ``import bpy`` in it
    fails: it must run in a plain Python."""
    spec = importlib.util.spec_from_file_location(
        f"doodle4d_{name}", ROOT / "doodle4d_addon" / "bake" / f"{name}.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


rig, strokes = load("rig"), load("strokes")


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_fit_similarities_recovers_a_known_turn_scale_and_move() -> None:
    rng = np.random.default_rng(0)
    static = rng.uniform(-1, 1, size=(7, 4, 3)) + 3.0
    centre = static.reshape(-1, 3).mean(axis=0)
    rotations = np.stack([random_rotation(rng) for _ in range(5)])
    scales = rng.uniform(0.5, 2.0, size=5)
    moves = rng.normal(size=(5, 3))
    frames = np.stack(
        [centre + t + s * (static - centre) @ r.T for r, s, t in zip(rotations, scales, moves, strict=True)]
    )
    found_centre, found_rotations, found_scales, locations = rig.fit_similarities(static, frames)
    assert np.allclose(found_centre, centre, atol=1e-12)
    assert np.allclose(found_rotations, rotations, atol=1e-10)
    assert np.allclose(found_scales, scales, atol=1e-10)
    assert np.allclose(locations, centre + moves, atol=1e-10)
    fitted = rig.fit_rig(static, frames)
    assert np.allclose(rig.euler_xyz_matrices(fitted.euler), rotations, atol=1e-10)
    assert fitted.channels().shape == (9, 5)
    local = rig.local_points(frames, fitted.channels())
    assert np.allclose(local, np.broadcast_to(static - centre, local.shape), atol=1e-10)
    assert np.allclose(rig.world_points(local, fitted.channels()), frames, atol=1e-10)


def test_a_mirror_is_never_fitted_as_a_turn() -> None:
    """A reflected frame still fits a proper rotation (det +1), the residual keeps the reflection."""
    static = np.random.default_rng(1).uniform(-1, 1, size=(5, 4, 3))
    _, rotations, _, _ = rig.fit_similarities(static, static[None] * np.array([-1.0, 1.0, 1.0]))
    assert np.isclose(np.linalg.det(rotations[0]), 1.0)


def test_euler_angles_follow_the_frames_through_whole_turns() -> None:
    """Two and a half turns about Z, tilted: the Z angle keeps growing past π and 2π, never jumps."""
    angles = np.linspace(0.0, 5 * math.pi, 61)
    eulers = np.stack([np.full_like(angles, 0.3), np.full_like(angles, -0.2), angles], axis=1)
    found = rig.continuous_euler(rig.euler_xyz_matrices(eulers))
    assert np.allclose(found, eulers, atol=1e-9)
    assert np.abs(np.diff(found, axis=0)).max() < 0.3


def test_euler_matrices_are_blenders_xyz() -> None:
    x, y, z = 0.3, -0.5, 1.1

    def about(axis: int, angle: float) -> np.ndarray:
        c, s = math.cos(angle), math.sin(angle)
        i, j = [k for k in range(3) if k != axis]
        m = np.eye(3)
        m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
        return m if axis != 1 else m.T  # Y's sine sits the other way round

    expected = about(2, z) @ about(1, y) @ about(0, x)
    assert np.allclose(rig.euler_xyz_matrices([x, y, z]), expected, atol=1e-12)


def test_spline_channels_are_the_spline_point_values() -> None:
    stroke = np.random.default_rng(2).normal(size=(4, 3))
    values = rig.spline_channels(stroke[None])[0]
    expected = []
    for point in strokes.spline_point_values(stroke.tolist()):
        for prop in rig.SPLINE_PROPS:
            expected += point[prop]
    assert np.allclose(values, expected)
    assert np.allclose(rig.strokes_of_channels(values[None])[0], stroke)
    paths = rig.spline_channel_paths(2)
    assert len(paths) == 36 and paths[0] == ("splines[0].bezier_points[0].co", 0)
    assert paths[17] == ("splines[0].bezier_points[1].handle_right", 2)


def smooth_signals(count: int, samples: int, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, samples)
    amplitude, frequency, phase = rng.uniform(0.1, 1.0, (3, count, 1))
    return amplitude * np.sin(2 * math.pi * frequency * t + 6 * phase) + rng.normal(size=(count, 1))


def test_reduced_keys_keep_every_sample_within_the_tolerance() -> None:
    values = smooth_signals(40, 24)
    times = rig.sample_times(24, 1, 3, loop=False)
    plan = rig.reduce_keys(times, values, 1e-2)
    error = np.abs(plan.curve() - plan.values).max(axis=1)
    assert (error <= 1e-2).all(), error.max()
    assert plan.key_count < values.size / 2, plan.key_count
    assert plan.mask[:, 0].all() and plan.mask[:, -1].all(), "the first and last samples are keyed"
    for c in range(len(values)):  # the one-channel evaluation is the same curve
        key_times, key_values = plan.keys(c)
        assert np.allclose(rig.evaluate_keys(key_times, key_values, times), plan.curve()[c], atol=1e-12)


def test_a_zero_tolerance_keys_every_sample_and_a_flat_channel_none() -> None:
    values = smooth_signals(5, 12)
    times = rig.sample_times(12, 1, 1, loop=False)
    exact = rig.reduce_keys(times, values, 0.0)
    assert exact.mask.all() and not exact.constant.any()
    near_rest = 2.0 + 1e-4 * np.sin(np.arange(12.0))[None]
    plan = rig.reduce_keys(times, near_rest, 1e-3, rest=np.array([2.0]))
    assert plan.constant[0] and plan.key_count == 0 and plan.constant_value[0] == 2.0
    offset = rig.reduce_keys(times, near_rest + 1.0, 1e-3, rest=np.array([2.0]))
    assert offset.constant[0] and abs(offset.constant_value[0] - 3.0) < 2e-4


def test_a_loop_closes_on_its_first_value() -> None:
    count = 24
    phase = 2 * math.pi * np.arange(count + 1) / count
    values = np.sin(phase)[None] * np.array([[1.0], [0.3]])
    times = rig.sample_times(count, 1, 3, loop=True)
    assert len(times) == count + 1 and times[-1] == 1 + 3 * count
    plan = rig.reduce_keys(times, values, 1e-3, cyclic=True)
    assert plan.cyclic and plan.mask[:, -1].all()
    assert np.abs(plan.curve() - plan.values).max() <= 1e-3
    key_times, key_values = plan.keys(0)
    assert key_values[-1] == key_values[0]
    later = rig.evaluate_keys(key_times, key_values, times + 3 * count, cyclic=True)
    assert np.allclose(later, plan.curve()[0], atol=1e-9), "a second time round differs"


def test_transform_tolerances_share_the_point_tolerance() -> None:
    static = np.zeros((1, 4, 3))
    static[0, :, 0] = [-1.0, 0.0, 0.0, 1.0]  # radius 1 from the centre
    tolerances = rig.transform_tolerances(0.01, static)
    assert np.allclose(tolerances[:3], rig.LOCATION_SHARE * 0.01)
    assert np.allclose(tolerances[3:6], rig.ROTATION_SHARE * 0.01)
    assert np.allclose(tolerances[6:], rig.SCALE_SHARE * 0.01)


def test_motion_loops_reads_the_documents_stage2_setting() -> None:
    assert rig.motion_loops({"motion": {"stage2": {"loop": True}}})
    assert not rig.motion_loops({"motion": {"stage2": {"loop": False}}})
    assert not rig.motion_loops({}) and not rig.motion_loops(None)
    assert not rig.motion_loops({"motion": "loop"}) and not rig.motion_loops({"motion": {"stage2": 1}})


@pytest.mark.blender
@pytest.mark.parametrize("python", BLENDER_PYTHONS)
def test_rig_bake_in_blender(python: Path, tmp_path: Path, extension_zip) -> None:
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), OMP_NUM_THREADS="1")
    version = "4.5" if python == BPY45 else "5.0"
    run_blender_script(python, SCRIPT, extension_zip, tmp_path, version, env=env, timeout=600)


@pytest.mark.blender
def test_bench_bake_keys_reports_fewer_keys_within_the_bound() -> None:
    result = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "bake_keys.py")],
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    assert result.returncode == 0, result.stderr[-2000:]
    lines = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    by = {(d["motion"], d["mode"], d["key_tolerance"]): d for d in lines}
    before, after = by[("turn", "POINTS", 0.0)], by[("turn", "RIG", rig.DEFAULT_KEY_TOLERANCE)]
    assert before["keys"] == before["per_frame_keys"] == 16 * 18 * 24
    assert after["keys"] < before["keys"] / 5, (after["keys"], before["keys"])
    for d in lines:
        assert d["max_error_of_size"] <= d["bound_of_size"] * 1.0001 + 1e-6, d
    assert by[("rigid", "RIG", rig.DEFAULT_KEY_TOLERANCE)]["point_keys"] == 0
