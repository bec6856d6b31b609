"""Seconds to import a sketch into Blender, by stroke count: ``blender_data.objects.build_sketch_objects``.

    .venv/bin/python -m bench.blender_import       # 2000, 8000, 20000 strokes; curve, then both
    .venv45/bin/python -m bench.blender_import     # the same in Blender 4.5
    .venv/bin/python -m bench.blender_import --strokes 200000 --output curve
    .venv/bin/python -m bench.blender_import --strokes 2000 --frames 24 --output curve,gpencil

What is timed is what ``doodle4d.import_sketch`` (``operators/sketch_files.py``) and the batch's
``save_blend`` (``doodle4d_addon/batch/blend.py``) run for a document: ``build_sketch_objects`` with the
document's control points, its JSON (stored on each object), its frames when it has any (baked as
keyframes / one drawing per frame) and its stroke radius, from a fresh empty scene
(``bpy.ops.wm.read_homefile(use_empty=True)``, not timed). ``--output``: ``curve`` (what Import
makes), ``gpencil`` or ``both`` (what the batch makes by default); the Grease Pencil strokes get depth
colours as in the batch unless ``--no-depth-colours``.

The documents are random (``--seed``): N short cubic strokes in a unit cube, as a
:class:`core.document.sketch.SketchDocument`, so the control points arrive as a numpy array and the JSON
holds what a real one does; with ``--frames K`` each frame moves every stroke a little. The
``bpy`` is the one of the Python that runs this (``.venv``: 5.0.1, ``.venv45``: 4.5). One JSON line
per case (bpy version, strokes, frames, output, seconds: the best of ``--repeat`` runs, and every
run), printed and appended to ``--results`` (default ``bench/results/blender_import_cpu.jsonl``;
``--results ''`` writes nothing). ``load1`` is the machine's 1-minute load average when the case
began: the timings mean little on a busy machine.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import bpy
import numpy as np

from doodle4d.blender_data import objects
from doodle4d.core.config.recorded import stroke_radius
from doodle4d.core.document.sketch import SketchDocument

ROOT = Path(__file__).resolve().parents[1]

DEFAULT_STROKES = (2000, 8000, 20000)
DEFAULT_RESULTS = ROOT / "bench" / "results" / "blender_import_cpu.jsonl"
OUTPUTS = {"curve": "CURVE", "gpencil": "GPENCIL", "both": "BOTH"}


def random_document(strokes: int, frames: int, seed: int) -> SketchDocument:
    """``strokes`` cubic strokes, each starting anywhere in [-1, 1]³ and wandering ~0.1 per control
    point; ``frames`` > 0 adds that many frames, every stroke drifting and wobbling over them."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(-1.0, 1.0, size=(strokes, 1, 3))
    control = start + np.cumsum(rng.normal(0.0, 0.1, size=(strokes, 4, 3)), axis=1)
    motion = None
    if frames > 0:
        drift = rng.normal(0.0, 0.01, size=(1, strokes, 1, 3))
        wobble = rng.normal(0.0, 0.005, size=(frames, strokes, 4, 3))
        motion = control[None] + np.arange(frames)[:, None, None, None] * drift + wobble
    return SketchDocument(
        control_points=control,
        frames=motion,
        prompt=f"random {strokes} strokes",
        seed=seed,
        settings={},  # the default stroke width and camera: stroke_radius as for a fresh sketch
    )


def time_import(document: SketchDocument, output: str, depth_colours: bool) -> float:
    """Seconds ``build_sketch_objects`` takes for ``document`` in a fresh empty scene."""
    bpy.ops.wm.read_homefile(use_empty=True)
    text = document.to_json()
    radius = stroke_radius(document.settings)
    start = time.perf_counter()
    made = objects.build_sketch_objects(
        "Sketch",
        document.control_points,
        text,
        output=output,
        frames=document.frames,
        start_frame=1,
        frame_step=1,
        depth_colours=depth_colours,
        pencil_name="Sketch (pencil)",
        radius=radius,
    )
    seconds = time.perf_counter() - start
    if output in ("CURVE", "BOTH"):
        assert len(made[0].data.splines) == document.num_strokes, "the curve lost strokes"
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--strokes", default=",".join(map(str, DEFAULT_STROKES)),
                        help="stroke counts, comma-separated")  # fmt: skip
    parser.add_argument("--frames", type=int, default=0, help="frames per document (0: a static sketch)")
    parser.add_argument("--output", default="curve,both", help="curve, gpencil, both: comma-separated")
    parser.add_argument("--depth-colours", action=argparse.BooleanOptionalAction, default=True,
                        help="depth-coloured Grease Pencil strokes, as the batch makes them")  # fmt: skip
    parser.add_argument("--repeat", type=int, default=1, help="runs per case (seconds: the best)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--results", default=str(DEFAULT_RESULTS), help="JSON lines appended here ('': none)")
    parser.add_argument("--label", default="", help="a note kept in each line, e.g. which code was timed")
    args = parser.parse_args()
    counts = [int(n) for n in args.strokes.split(",") if n.strip()]
    outputs = [o.strip().lower() for o in args.output.split(",") if o.strip()]
    unknown = [o for o in outputs if o not in OUTPUTS]
    if unknown:
        parser.error(f"--output takes {', '.join(OUTPUTS)}, not {', '.join(unknown)}")
    results = Path(args.results) if args.results else None
    for count in counts:
        document = random_document(count, args.frames, args.seed)
        for output in outputs:
            load = os.getloadavg()[0]
            runs = [time_import(document, OUTPUTS[output], args.depth_colours) for _ in range(args.repeat)]
            row = {
                "bench": "blender_import",
                "bpy": bpy.app.version_string,
                "strokes": count,
                "frames": args.frames,
                "output": output,
                "depth_colours": args.depth_colours,
                "seconds": round(min(runs), 3),
                "runs": [round(s, 3) for s in runs],
                "load1": round(load, 2),
                **({"label": args.label} if args.label else {}),
            }
            line = json.dumps(row)
            print(line, flush=True)
            if results is not None:
                results.parent.mkdir(parents=True, exist_ok=True)
                with results.open("a") as f:
                    f.write(line + "\n")


if __name__ == "__main__":
    main()
