"""Memory and time of the mesh path as a function of a mesh's part count: a GLB of N separate
boxes (12 triangles each, on a grid), sketched as ``python -m doodle4d.batch --mesh FILE
--no-motion`` sketches it (``core.optim.pipeline.generate``, two iterations: the cost is in
reading the mesh, its lines and its targets). Each N runs in a process of its own; it prints one
JSON line per N: ``parts``, ``triangles``, ``seconds`` and ``peak_rss_mb`` (the child's
``ru_maxrss``), or the one-sentence refusal when the mesh is refused before work:

    nice -n 19 .venv/bin/python -m bench.mesh_parts --parts 10,100,1000,3000
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def boxes_glb(parts: int, path: Path) -> int:
    """A GLB of ``parts`` unit-spaced separate boxes on a square grid; returns its triangles."""
    import numpy as np
    import trimesh

    side = int(np.ceil(np.sqrt(parts)))
    boxes = []
    for k in range(parts):
        box = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
        box.apply_translation((k % side, 0.0, k // side))
        boxes.append(box)
    mesh = trimesh.util.concatenate(boxes)
    mesh.export(path)
    return len(mesh.faces)


def run_one(path: str) -> None:
    """In the child: the mesh path on ``path``; prints the refusal, if any."""
    from doodle4d.core.config.requests import build_requests
    from doodle4d.core.errors import Doodle4DError
    from doodle4d.core.optim.pipeline import generate

    request, _ = build_requests({"mesh_iterations": 2, "device": "cpu"}, mesh=path)
    try:
        generate(request)
    except Doodle4DError as exc:
        print(json.dumps({"refused": str(exc)}))


def measure(parts: int, folder: Path) -> dict:
    path = folder / f"boxes_{parts}.glb"
    triangles = boxes_glb(parts, path)
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "bench.mesh_parts", "--child", str(path)], capture_output=True, text=True
    )
    seconds = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    row = {"parts": parts, "triangles": triangles, "bytes": path.stat().st_size,
           "seconds": round(seconds, 1), "peak_rss_mb": round(peak), "rc": done.returncode}  # fmt: skip
    for line in done.stdout.splitlines():
        if line.startswith("{"):
            row.update(json.loads(line))
    if done.returncode:
        row["error"] = done.stderr.strip().splitlines()[-1:] or ["killed"]
    return row


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", default="10,100,1000,3000")
    parser.add_argument("--child")
    args = parser.parse_args(argv)
    if args.child:
        run_one(args.child)
        return
    with tempfile.TemporaryDirectory() as folder:
        for parts in [int(p) for p in args.parts.split(",")]:
            # ru_maxrss of the children is the largest child so far: one process per N, in rising N.
            print(json.dumps(measure(parts, Path(folder))), flush=True)


if __name__ == "__main__":
    main()
