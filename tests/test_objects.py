"""operators.objects on every Blender module at hand: Curve and Grease Pencil v3 sketches, built,
baked, saved and reopened in a fresh subprocess (tests/blender_scripts/objects_check.py).

The extension claims Blender 4.5 LTS and 5.0, whose animation and Grease Pencil APIs differ, so the
same checks run under each interpreter: the project's own (bpy 5.0.1 from the dev extras) and a
Blender 4.5 module when one is installed (``DOODLE4D_BPY45_PYTHON``, default /work/venv45). The
subprocess runs once per interpreter (a module-scoped fixture); the tests assert on what it read back
from the saved file.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import BLENDER_PYTHONS, BPY45

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tests" / "blender_scripts" / "objects_check.py"
ENV = dict(os.environ, OMP_NUM_THREADS="1")

N, K, START, STEP, SAMPLES = 5, 6, 1, 3, 16
GP_BUILD_FRAME = 50  # the animated Grease Pencil object is built here, outside the baked span
NEAR, FAR = np.array([0.05, 0.1, 0.45]), np.array([0.95, 0.55, 0.2])
BAKED = [START + k * STEP for k in range(K)]
DOCUMENT = {"prompt": "a cat", "strokes": N, "note": "üñíçødé survives"}


def make_sketch() -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 3) strokes at distinct depths (y) and K frames: the sketch turning about Z and rising."""
    rng = np.random.default_rng(7)
    control = rng.uniform(-0.3, 0.3, size=(N, 4, 3))
    control[:, :, 1] += np.array([0.4, -0.2, 0.8, 0.0, 0.2])[:, None]  # stroke depths, not sorted
    frames = []
    for k in range(K):
        angle = 0.15 * (k + 1)
        c, s = np.cos(angle), np.sin(angle)
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        frames.append(control @ rotation.T + np.array([0.0, 0.0, 0.02 * (k + 1)]))
    return control, np.stack(frames)


CONTROL, FRAMES = make_sketch()


def bezier(stroke: np.ndarray, samples: int) -> np.ndarray:
    """The cubic Bézier at uniform t, (samples, 3): what a sampled Grease Pencil stroke must hold."""
    t = np.linspace(0.0, 1.0, samples)[:, None]
    p0, p1, p2, p3 = stroke
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def point_values(stroke: np.ndarray) -> dict[str, np.ndarray]:
    """co / handle_left / handle_right of a stroke's two spline points, shape (2, 3) each."""
    p0, p1, p2, p3 = stroke
    return {
        "co": np.stack([p0, p3]),
        "handle_left": np.stack([2 * p0 - p1, p2]),
        "handle_right": np.stack([p1, 2 * p3 - p2]),
    }


@pytest.fixture(scope="module", params=BLENDER_PYTHONS)
def readback(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Run objects_check.py once under one interpreter; its RESULT, read from the reopened .blend."""
    folder = tmp_path_factory.mktemp("objects")
    spec = {
        "control_points": CONTROL.tolist(),
        "frames": FRAMES.tolist(),
        "start": START,
        "step": STEP,
        "samples": SAMPLES,
        "gp_build_frame": GP_BUILD_FRAME,
        "document": DOCUMENT,
    }
    (folder / "spec.json").write_text(json.dumps(spec))
    result = subprocess.run(
        [str(request.param), str(SCRIPT), str(folder / "spec.json"), str(folder)],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    line = next(x for x in result.stdout.splitlines() if x.startswith("RESULT "))
    data = json.loads(line[len("RESULT ") :])
    if request.param == BPY45:
        assert data["version"].startswith("4.5"), data["version"]
    return data


def test_module_imports_only_bpy_and_stdlib() -> None:
    """objects.py runs inside a stock Blender: no numpy, torch or ``core`` at import."""
    tree = ast.parse((ROOT / "operators" / "objects.py").read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            names.add((node.module or "").split(".")[0])
    assert names <= {"__future__", "json", "collections", "bpy", "bpy_extras"}, names


def test_static_curve_holds_the_control_points(readback: dict) -> None:
    curve = readback["static_curve"]
    assert curve["type"] == "CURVE" and curve["handle_types"] == ["FREE"]
    assert curve["counts"] is None and curve["keys"] == {}
    (shown,) = curve["at_frames"].values()
    for i, spline in enumerate(shown):
        for prop, expected in point_values(CONTROL[i]).items():
            np.testing.assert_allclose(spline[prop], expected, atol=1e-5)
    assert np.allclose(curve["stroke_colours"], 0.0)  # black ink by default


def test_curve_keyframes_hold_the_frames(readback: dict) -> None:
    curve = readback["curve"]
    assert readback["frame_range"] == [START, BAKED[-1]]
    assert len(curve["keys"]) == N * 2 * 3 * 3
    for i in range(N):
        expected = [point_values(FRAMES[k, i]) for k in range(K)]
        for b in range(2):
            for prop in ("co", "handle_left", "handle_right"):
                for axis in range(3):
                    keys = np.array(curve["keys"][f"splines[{i}].bezier_points[{b}].{prop}[{axis}]"])
                    np.testing.assert_allclose(keys[:, 0], BAKED)
                    np.testing.assert_allclose(keys[:, 1], [e[prop][b, axis] for e in expected], atol=1e-5)
    # Evaluated: at each keyed frame the scene shows that frame (frame 1 is the first frame).
    for k, number in enumerate(BAKED):
        for i, spline in enumerate(curve["at_frames"][str(number)]):
            for prop, expected in point_values(FRAMES[k, i]).items():
                np.testing.assert_allclose(spline[prop], expected, atol=1e-5)


def test_curve_rebake_does_not_duplicate_keys(readback: dict) -> None:
    expected = [N * 2 * 3 * 3, N * 2 * 3 * 3 * K]
    assert readback["curve_counts_first_bake"] == expected
    assert readback["curve"]["counts"] == expected  # baked twice, saved, reopened


def test_documents_survive_save_and_reload(readback: dict) -> None:
    for key in ("curve", "static_curve", "grease_pencil", "static_grease_pencil"):
        assert json.loads(readback[key]["document"]) == DOCUMENT


def check_drawing(frame: dict, strokes: np.ndarray) -> None:
    """A drawing holds one SAMPLES-point stroke per Bézier, on the curve, ends at P0 and P3."""
    assert len(frame["strokes"]) == len(strokes)
    for stroke, control in zip(frame["strokes"], strokes, strict=True):
        positions = np.array(stroke["positions"])
        assert positions.shape == (SAMPLES, 3)
        np.testing.assert_allclose(positions[0], control[0], atol=1e-5)
        np.testing.assert_allclose(positions[-1], control[3], atol=1e-5)
        np.testing.assert_allclose(positions, bezier(control, SAMPLES), atol=1e-5)
        np.testing.assert_allclose(stroke["radius"], 0.005, rtol=1e-5)


def test_static_grease_pencil(readback: dict) -> None:
    pencil = readback["static_grease_pencil"]
    assert pencil["type"] == "GREASEPENCIL"
    (layer,) = pencil["layers"]
    assert layer["name"] == "Strokes" and [f["number"] for f in layer["frames"]] == [1]
    check_drawing(layer["frames"][0], CONTROL)
    assert all(s["colours"] is None for s in layer["frames"][0]["strokes"])
    assert pencil["materials"] == [[0.0, 0.0, 0.0, 1.0]]  # a GP material, black


def test_grease_pencil_frames(readback: dict) -> None:
    (layer,) = readback["grease_pencil"]["layers"]
    frames = {f["number"]: f for f in layer["frames"]}
    # One drawing per baked frame; the build's own frame, outside the baked span, is kept.
    assert sorted(frames) == sorted([*BAKED, GP_BUILD_FRAME])
    for k, number in enumerate(BAKED):
        check_drawing(frames[number], FRAMES[k])
    check_drawing(frames[GP_BUILD_FRAME], CONTROL)


def test_grease_pencil_rebake_does_not_duplicate_frames(readback: dict) -> None:
    assert readback["gp_frames_first_bake"] == sorted([*BAKED, GP_BUILD_FRAME])
    (layer,) = readback["grease_pencil"]["layers"]
    assert [f["number"] for f in layer["frames"]] == readback["gp_frames_first_bake"]


def test_sample_bezier(readback: dict) -> None:
    np.testing.assert_allclose(readback["samples"], bezier(CONTROL[0], SAMPLES), atol=1e-12)


def test_depth_colours_ramp_near_to_far(readback: dict) -> None:
    colours = np.array(readback["depth_colours"])
    depth = CONTROL[:, :, 1].mean(axis=1)  # front view looks along +Y
    t = (depth - depth.min()) / (depth.max() - depth.min())
    np.testing.assert_allclose(colours, NEAR + t[:, None] * (FAR - NEAR), atol=1e-12)
    order = np.argsort(depth)
    np.testing.assert_allclose(colours[order[0]], NEAR)
    np.testing.assert_allclose(colours[order[-1]], FAR)
    steps = np.diff(colours[order], axis=0)
    assert np.all(steps * np.sign(FAR - NEAR) >= 0)  # each channel moves monotonically near → far
    # Used on the objects: GP vertex colours (alpha 1 = fully over the ink), curve materials.
    (layer,) = readback["grease_pencil"]["layers"]
    kept = next(f for f in layer["frames"] if f["number"] == GP_BUILD_FRAME)
    for stroke, colour in zip(kept["strokes"], colours, strict=True):
        np.testing.assert_allclose(stroke["colours"], [[*colour, 1.0]] * SAMPLES, atol=1e-6)
    np.testing.assert_allclose(readback["curve"]["stroke_colours"], colours, atol=1e-6)
