"""Keys a bake writes, and how far what Blender then shows strays from the motion.

For each motion, each bake mode (``POINTS``: the spline points carry it all; ``RIG``: the object's
transform carries the global part, the points the rest) and each key tolerance (0: a key on every
frame of every channel, the bake as it was; the default, 1e-3 of the sketch's size), one JSON line:
the keys and F-curves written (object and points), the keys a per-frame bake writes, and the largest
distance of any control point from the document's at any keyed frame (world space, as Blender
evaluates it after ``scene.frame_set``), absolute and as a share of the sketch's size (its
bounding-box diagonal), with the bound the bake promises (√3 × the tolerance). Seconds are the
bake's own, for orientation (never asserted).

The motions: ``turn`` (24 frames, 16 strokes unless ``--strokes``: a similarity that turns, grows
and travels smoothly about the sketch's centre, plus a smooth per-point wobble of 0.2 % of the
size), ``rigid`` (the same without the wobble), ``loop`` (a periodic version, its document marked
as looping), and any sketch documents given with ``--document``
(``bench/results/stage2_tiny_horse.json``: a real Stage II result, 200 iterations guided by the
tests' tiny random text-to-video model, so its motion is smooth but means nothing). Runs in the bpy
of the Python that runs it (``.venv``: Blender 5.0; ``.venv45``: 4.5):

    .venv/bin/python -m bench.bake_keys --document bench/results/stage2_tiny_horse.json
    .venv45/bin/python -m bench.bake_keys --motions turn --strokes 4000 --modes rig
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import bpy
import numpy as np

from doodle4d.bake import rig  # (bpy and numpy only, as the batch imports them)
from doodle4d.blender_data import objects

START, STEP = 1, 3  # 8 fps motion on a 24 fps scene, as the batch bakes it


def smooth_motion(
    static: np.ndarray, frames: int, wobble: float, loop: bool = False, turn_axes=(0.35, 0.2, 1.4)
):
    """(K, N, 4, 3) frames of ``static``: a similarity that turns (Euler angles ``turn_axes`` at the
    peak), grows and travels smoothly about the sketch's centre, plus a smooth per-point wobble of
    amplitude ``wobble``; frame 0 is the static sketch. ``loop``: every term periodic over K
    frames. The bench's motions and the rig bake's Blender test (tests/blender_scripts/rig_bake.py)."""
    centre = static.reshape(-1, 3).mean(axis=0)
    local = static - centre
    out = []
    for k in range(frames):
        if loop:
            phase = 2 * math.pi * k / frames
            ramp, bump = math.sin(phase), math.sin(phase) ** 2
        else:
            u = k / (frames - 1)
            ramp, bump = 0.5 - 0.5 * math.cos(math.pi * u), math.sin(math.pi * u)
        rotation = rig.euler_xyz_matrices(np.array(turn_axes) * ramp)
        scale = 1.0 + 0.15 * bump
        wave = wobble * bump * np.sin(6.0 * local[..., :1] + np.array([0.0, 1.0, 2.0]))
        out.append(centre + np.array([0.4, 0.1, 0.2]) * ramp + scale * (local + wave) @ rotation.T)
    return np.stack(out)


def random_static(strokes: int, seed: int = 5) -> np.ndarray:
    """(N, 4, 3) strokes in a 0.6 m box away from the origin."""
    return np.random.default_rng(seed).uniform(-0.3, 0.3, size=(strokes, 4, 3)) + np.array([0.6, -0.4, 1.1])


def synthetic(kind: str, frames: int = 24, strokes: int = 16, seed: int = 5) -> dict:
    """A motion as a document's numbers: static (N, 4, 3), frames (K, N, 4, 3), loop."""
    static = random_static(strokes, seed)
    wobble = 0.0 if kind == "rigid" else 0.002 * rig.sketch_size(static)
    loop = kind == "loop"
    return {
        "name": kind,
        "static": static,
        "frames": smooth_motion(static, frames, wobble, loop),
        "loop": loop,
    }


def from_document(path: Path) -> dict:
    document = json.loads(path.read_text(encoding="utf-8"))
    if document.get("frames") is None:
        raise SystemExit(f"bake_keys.py: {path} has no motion")
    return {
        "name": str(path),
        "static": np.asarray(document["control_points"], dtype=np.float64),
        "frames": np.asarray(document["frames"], dtype=np.float64),
        "loop": rig.motion_loops(document.get("settings")),
    }


def measure(motion: dict, mode: str, tolerance: float) -> dict:
    """Bake one motion onto a fresh Curve and measure the keys and what the scene shows."""
    bpy.ops.wm.read_homefile(use_empty=True)
    static, frames = motion["static"], motion["frames"]
    obj = objects.build_curve_object("Bench", static.tolist(), "")
    began = time.perf_counter()
    counts = objects.bake_curve_frames(
        obj, frames, START, STEP, mode=mode, rest=static, key_tolerance=tolerance, loop=motion["loop"]
    )
    seconds = time.perf_counter() - began
    scene = bpy.context.scene
    worst = 0.0
    for k, frame in enumerate(frames):
        scene.frame_set(START + k * STEP)
        shown = np.array(objects.curve_control_points(obj))
        worst = max(worst, float(np.linalg.norm(shown - frame, axis=-1).max()))
    size = rig.sketch_size(static)
    count, strokes = frames.shape[:2]
    return {
        "motion": motion["name"],
        "blender": bpy.app.version_string,
        "mode": mode,
        "key_tolerance": tolerance,
        "frames": int(count),
        "strokes": int(strokes),
        "loop": motion["loop"],
        "per_frame_keys": int(strokes * 18 * count),
        "keys": counts["keys"],
        "object_keys": counts["object_keys"],
        "point_keys": counts["point_keys"],
        "fcurves": counts["fcurves"],
        "settled_keys": counts["settled"],
        "size": size,
        "max_error": worst,
        "max_error_of_size": worst / size,
        "bound_of_size": math.sqrt(3) * tolerance,
        "bake_s": round(seconds, 4),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--document", type=Path, action="append", default=[], help="a sketch.json to bake")
    parser.add_argument(
        "--tolerance", type=float, default=rig.DEFAULT_KEY_TOLERANCE, help="the reduced bakes' key tolerance"
    )
    parser.add_argument("--motions", default="turn,rigid,loop", help="synthetic motions, comma-separated")
    parser.add_argument("--strokes", type=int, default=16, help="strokes of the synthetic motions")
    parser.add_argument("--modes", default="POINTS,RIG", help="bake modes, comma-separated")
    args = parser.parse_args()
    motions = [synthetic(kind, strokes=args.strokes) for kind in args.motions.split(",") if kind]
    motions += [from_document(path) for path in args.document]
    for motion in motions:
        for mode in args.modes.upper().split(","):
            for tolerance in (0.0, args.tolerance):
                print(json.dumps(measure(motion, mode, tolerance)), flush=True)


if __name__ == "__main__":
    main()
