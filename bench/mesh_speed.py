"""The mesh path's speed and fidelity: seconds to a finished sketch, at the defaults, per mesh.

For each mesh (the generated cube, octahedron, tetrahedron and torus, written as OBJ files, and the
real Y-up OBJ meshes in ``../shared/meshes/``) it runs what ``batch.py --mesh FILE --no-motion``
runs (``core.pipeline.generate`` on a request built from the options, defaults unless given) and
measures, in the mesh's own coordinates (Blender's axes, as the sketch lands):

- ``seconds``: wall time from the file to the finished sketch (loading, targets, optimisation);
- ``iterations``: how many ran (the plateau stop ends a run before the upper bound);
- ``precision``: mean distance of the sketch's curve points to the mesh surface, as a share of the
  bounding-box diagonal (:func:`core.mesh.sketch_precision`);
- ``recall``: per view, the share of the mesh's silhouette outline within 2 % of the image height
  of some stroke (:func:`core.mesh.sketch_recall`), and their mean;
- ``chamfer`` (straight-edged shapes only): symmetric mean closest-point distance between the
  sketch's curve points and points along the mesh's feature edges, as a share of the diagonal.

It writes ``OUT/<mesh>/views.png`` (and sketch.json) for a person to look at, ``OUT/mesh_speed.md``,
and prints one JSON line per mesh, then one with the means:

    .venv/bin/python bench/mesh_speed.py --out out/mesh_speed
    .venv/bin/python bench/mesh_speed.py --meshes cube,teapot --mesh-iters 400 --threads 1
    .venv/bin/python bench/mesh_speed.py --set mesh_sketch.reseed.every=0 --set mesh_sketch.feature_lines=8
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from doodle4d.core.config.requests import build_requests, default_of, set_path
from doodle4d.core.document.exports import write_views_png
from doodle4d.core.mesh.lines import feature_edges
from doodle4d.core.mesh.loading import load_mesh
from doodle4d.core.mesh.metrics import bezier_points, sketch_precision, sketch_recall
from doodle4d.core.optim.pipeline import generate

SHARED_MESHES = Path(__file__).resolve().parents[2] / "shared" / "meshes"
PRIMITIVES = ("cube", "octahedron", "tetrahedron", "torus")
STRAIGHT = {"cube", "octahedron", "tetrahedron"}


def write_primitives(folder: Path) -> dict[str, Path]:
    """The generated test shapes as OBJ files (trimesh writes them as they are: read Y-up, they
    turn, which changes nothing for these shapes but the orientation)."""
    import trimesh

    folder.mkdir(parents=True, exist_ok=True)
    corners = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    shapes = {
        "cube": trimesh.creation.box(),
        "octahedron": trimesh.convex.convex_hull(corners),
        "tetrahedron": trimesh.convex.convex_hull(
            np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
        ),
        "torus": trimesh.creation.torus(major_radius=1.0, minor_radius=0.35),
    }
    paths = {}
    for name, mesh in shapes.items():
        paths[name] = folder / f"{name}.obj"
        mesh.export(paths[name])
    return paths


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean closest-point distance between point sets (P, 3) and (Q, 3)."""
    import torch

    d = torch.cdist(torch.as_tensor(a), torch.as_tensor(b))
    return 0.5 * float(d.amin(1).mean() + d.amin(0).mean())


def edge_chamfer(control_points: np.ndarray, mesh) -> float:
    """:func:`chamfer` between the sketch's curve points and the mesh's feature edges (30°), as a
    share of the bounding-box diagonal."""
    edges = feature_edges(mesh)
    t = np.linspace(0, 1, 50)[:, None]
    edge_points = (edges[:, 0][:, None] * (1 - t) + edges[:, 1][:, None] * t).reshape(-1, 3)
    diagonal = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    return chamfer(bezier_points(control_points, 50), edge_points) / diagonal


def measure(name: str, path: Path, values: dict, out: Path, changes: dict | None = None) -> dict:
    generate_request, _ = build_requests(values, mesh=str(path))
    for dotted, value in (changes or {}).items():
        set_path(generate_request, dotted, value)
    start = time.perf_counter()
    document, _ = generate(generate_request)
    seconds = time.perf_counter() - start
    mesh = load_mesh(path, generate_request.mesh_sketch.up)
    recall = sketch_recall(document.control_points, mesh, generate_request.stage1.camera)
    row = {
        "mesh": name,
        "faces": len(mesh.faces),
        "seconds": round(seconds, 2),
        "iterations": len(document.history["stage1"]["loss"]),
        "strokes": document.num_strokes,
        "precision": round(sketch_precision(document.control_points, mesh), 5),
        "recall": round(float(np.mean(list(recall.values()))), 4),
        "recall_views": {view: round(value, 4) for view, value in recall.items()},
    }
    if name in STRAIGHT:
        row["chamfer"] = round(edge_chamfer(document.control_points, mesh), 5)
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    document.save(folder / "sketch.json")
    write_views_png(document, folder / "views.png")
    return row


def markdown(rows: list[dict]) -> str:
    lines = [
        "| mesh | faces | seconds | iterations | strokes | precision | recall | chamfer |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        chamfer_text = f"{100 * r['chamfer']:.2f} %" if "chamfer" in r else "–"
        lines.append(
            f"| {r['mesh']} | {r['faces']} | {r['seconds']:.1f} | {r['iterations']} | {r['strokes']} "
            f"| {100 * r['precision']:.2f} % | {100 * r['recall']:.1f} % | {chamfer_text} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out/mesh_speed"))
    parser.add_argument("--meshes", default="", help="comma-separated names (default: all)")
    parser.add_argument("--mesh-folder", type=Path, default=SHARED_MESHES, help="folder of real .obj meshes")
    parser.add_argument("--mesh-iters", type=int, default=None, help="upper bound of iterations")
    parser.add_argument("--mesh-strokes", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=JSON",
        help="set a GenerateRequest field, e.g. mesh_sketch.reseed.every=0 (repeatable)",
    )
    args = parser.parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    paths = write_primitives(args.out / "primitives")
    paths.update({p.stem: p for p in sorted(args.mesh_folder.glob("*.obj"))})
    names = [n for n in args.meshes.split(",") if n] or list(paths)
    unknown = [n for n in names if n not in paths]
    if unknown:
        parser.error(f"unknown mesh {unknown[0]!r}; known: {', '.join(paths)}")
    values = {"seed": args.seed}
    if args.mesh_iters is not None:
        values["mesh_iterations"] = args.mesh_iters
    if args.mesh_strokes is not None:
        values["mesh_strokes"] = args.mesh_strokes
    changes = {}
    for item in args.set:
        dotted, _, text = item.partition("=")
        try:
            default_of("generate." + dotted)
        except (AttributeError, KeyError):
            parser.error(f"--set {item!r}: GenerateRequest has no field {dotted!r}")
        try:
            changes[dotted] = json.loads(text)
        except ValueError:
            parser.error(f"--set {item!r}: the value must be JSON, e.g. 0, 0.5, true or '\"y\"'")
    rows = []
    for name in names:
        rows.append(measure(name, paths[name], values, args.out, changes))
        print(json.dumps(rows[-1]), flush=True)
    (args.out / "mesh_speed.md").write_text(markdown(rows))
    means = {
        key: round(float(np.mean([r[key] for r in rows])), 5) for key in ("seconds", "precision", "recall")
    }
    print(
        json.dumps({"summary": means, "meshes": len(rows), "worst_seconds": max(r["seconds"] for r in rows)})
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
