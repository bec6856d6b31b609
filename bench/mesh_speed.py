"""The mesh path's speed and fidelity, before and after a change: seconds to a finished sketch, at
the defaults, per mesh.

For each mesh (the generated cube, octahedron, tetrahedron and torus, written as OBJ files, and the
real Y-up OBJ meshes in ``../shared/meshes/``) it runs what ``python -m doodle4d.batch --mesh FILE
--no-motion`` runs (``core.optim.pipeline.generate`` on a request built from the options, defaults
unless given) with two code trees, each in a process of its own: *before* (``--before``, a
checkout such as ``git worktree add /tmp/mesh-base HEAD``, its modules imported by file location
under another package name) and *after* (the installed ``doodle4d``, or ``--after`` another
checkout). The two processes take the meshes in turn (before, after; then after, before), so a
machine whose load changes slows both alike. Both are measured by this file's metrics, in the
mesh's own coordinates (Blender's axes, as the sketch lands):

- ``seconds``: wall time from the file to the finished sketch (loading, lines, targets,
  optimisation), after a warm-up that imports what a first run would (trimesh, torch's optimizer);
  ``guidance_seconds``: its loading, lines and targets part;
- ``iterations``: how many ran (the plateau stop ends a run before the upper bound);
- ``precision``: mean distance of the sketch's curve points to the mesh surface, as a share of the
  bounding-box diagonal (:func:`core.mesh.metrics.sketch_precision`);
- ``recall``: per view, the share of the mesh's silhouette outline within 2 % of the image height
  of some stroke (:func:`core.mesh.metrics.sketch_recall`, at Stage I's cameras), and their mean;
- ``chamfer`` (straight-edged shapes only): symmetric mean closest-point distance between the
  sketch's curve points and points along the mesh's feature edges, as a share of the diagonal;
- ``lines``: the after tree's loading, lines and targets on the first run and on a second run of
  the same mesh in the same process (``cache_hit``: the second found them in
  :mod:`core.mesh.cache`).

A row holds the after tree's numbers where the table of ``docs/generate.py`` reads them, and the
before tree's under ``before``. It writes ``OUT/<before|after>/<mesh>/views.png`` (and
sketch.json) for a person to look at, ``OUT/mesh_speed.md``, prints one JSON line per mesh, then
one with the means, and with ``--results`` writes those lines there too:

    git worktree add /tmp/mesh-base HEAD
    .venv/bin/python -m bench.mesh_speed --before /tmp/mesh-base --results bench/results/mesh_speed_cpu.jsonl
    .venv/bin/python -m bench.mesh_speed --meshes cube,teapot --mesh-iters 400 --threads 1 --before none
    .venv/bin/python -m bench.mesh_speed --set mesh_sketch.reseed.every=0 --set mesh_sketch.feature_lines=8
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from doodle4d.core.config.requests import build_requests, default_of
from doodle4d.core.mesh.lines import feature_edges
from doodle4d.core.mesh.loading import load_mesh
from doodle4d.core.mesh.metrics import bezier_points, sketch_precision, sketch_recall

SHARED_MESHES = Path(__file__).resolve().parents[2] / "shared" / "meshes"
PRIMITIVES = ("cube", "octahedron", "tetrahedron", "torus")
STRAIGHT = {"cube", "octahedron", "tetrahedron"}
INSTALLED = "installed"
# The top package and the subpackages whose folders setuptools' package-dir maps (pyproject.toml).
TREE_FOLDERS = {"": "doodle4d_addon", "core": "core"}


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


# --------------------------------------------------------------- a tree's process (``--serve``)


def import_tree(root: Path, name: str) -> str:
    """Import the package ``doodle4d`` of the checkout at ``root`` as ``name`` (its folders by file
    location, as package-dir maps them), so two versions of the code can be told apart."""
    for sub, folder in TREE_FOLDERS.items():
        full = f"{name}.{sub}" if sub else name
        init = root / folder / "__init__.py"
        spec = importlib.util.spec_from_file_location(
            full, init, submodule_search_locations=[str(init.parent)]
        )
        if spec is None or spec.loader is None:
            raise SystemExit(f"{root} is not a checkout of this repository (no {folder}/__init__.py)")
        module = importlib.util.module_from_spec(spec)
        sys.modules[full] = module
        spec.loader.exec_module(module)
    return name


def warm_up() -> None:
    """What the first run of a process imports (trimesh, torch's optimizer machinery), so that the
    first mesh is not charged for it."""
    import torch
    import trimesh  # noqa: F401

    torch.optim.Adam([torch.zeros(1, requires_grad=True)])


def serve(tree: str, options: dict) -> int:
    """Answer jobs from stdin with ``tree``'s code, one JSON line each: ``{"mesh", "path", "kind",
    "out"}`` → ``{"seconds", "guidance_seconds", "iterations", "cache_hit", "control_points"}``
    (``kind`` ``lines``: only the loading, lines and targets, timed)."""
    package = "doodle4d" if tree == INSTALLED else import_tree(Path(tree), "doodle4d_tree")
    requests = importlib.import_module(f"{package}.core.config.requests")
    registry = importlib.import_module(f"{package}.core.guidance.registry")
    pipeline = importlib.import_module(f"{package}.core.optim.pipeline")
    devices = importlib.import_module(f"{package}.core.models.devices")
    exports = importlib.import_module(f"{package}.core.document.exports")
    if options["threads"]:
        import torch

        torch.set_num_threads(options["threads"])
    warm_up()
    for line in sys.stdin:
        job = json.loads(line)
        request, _ = requests.build_requests(options["values"], mesh=job["path"])
        for dotted, value in options["changes"].items():
            requests.set_path(request, dotted, value)
        start = time.perf_counter()
        guidance = registry.build_guidance(request, devices.resolve_device(request.device))
        built = time.perf_counter()
        reply = {"guidance_seconds": built - start, "cache_hit": getattr(guidance, "cache_hit", None)}
        if job["kind"] == "sketch":
            document, _ = pipeline.generate(request, guidance=guidance)
            reply["seconds"] = time.perf_counter() - start
            reply["iterations"] = len(document.history["stage1"]["loss"])
            reply["control_points"] = document.control_points.tolist()
            folder = Path(job["out"])
            folder.mkdir(parents=True, exist_ok=True)
            document.save(folder / "sketch.json")
            exports.write_views_png(document, folder / "views.png")
        print(json.dumps(reply), flush=True)
    return 0


class TreeProcess:
    """A ``--serve`` process of one tree, asked one job at a time."""

    def __init__(self, tree: str, argv: list[str]) -> None:
        command = [sys.executable, str(Path(__file__).resolve()), "--serve", tree, *argv]
        self.process = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def ask(self, **job) -> dict:
        assert self.process.stdin is not None and self.process.stdout is not None
        self.process.stdin.write(json.dumps(job) + "\n")
        self.process.stdin.flush()
        answer = self.process.stdout.readline()
        if not answer:
            raise SystemExit(f"the {job['mesh']} job's process ended without an answer")
        return json.loads(answer)

    def close(self) -> None:
        assert self.process.stdin is not None
        self.process.stdin.close()
        self.process.wait()


# ------------------------------------------------------------------------------------ the runs


def fidelity(name: str, control_points: np.ndarray, mesh, camera) -> dict:
    recall = sketch_recall(control_points, mesh, camera)
    row = {
        "precision": round(sketch_precision(control_points, mesh), 5),
        "recall": round(float(np.mean(list(recall.values()))), 4),
        "recall_views": {view: round(value, 4) for view, value in recall.items()},
    }
    if name in STRAIGHT:
        row["chamfer"] = round(edge_chamfer(control_points, mesh), 5)
    return row


def measure(name: str, path: Path, trees: dict[str, TreeProcess], out: Path, turn: int) -> dict:
    """One mesh with each tree (in turn order ``turn``), then the after tree's second lines run."""
    generate_request, _ = build_requests({}, mesh=str(path))
    mesh = load_mesh(path, generate_request.mesh_sketch.up)
    order = list(trees) if turn % 2 == 0 else list(trees)[::-1]
    runs = {
        side: trees[side].ask(kind="sketch", mesh=name, path=str(path), out=str(out / side / name))
        for side in order
    }
    second = trees["after"].ask(kind="lines", mesh=name, path=str(path))
    results = {}
    for side, run in runs.items():
        points = np.asarray(run["control_points"], dtype=np.float32)
        results[side] = {
            "seconds": round(run["seconds"], 2),
            "guidance_seconds": round(run["guidance_seconds"], 2),
            "iterations": run["iterations"],
            "strokes": len(points),
            **fidelity(name, points, mesh, generate_request.stage1.camera),
        }
    row = {"mesh": name, "faces": len(mesh.faces), **results["after"]}
    row["lines"] = {
        "first_seconds": results["after"]["guidance_seconds"],
        "second_seconds": round(second["guidance_seconds"], 2),
        "first_cache_hit": runs["after"]["cache_hit"],
        "second_cache_hit": second["cache_hit"],
    }
    if "before" in results:
        row["before"] = results["before"]
    return row


def _pair(row: dict, key: str, form: str, scale: float = 1.0) -> str:
    """``after (before)``, or ``after`` alone without a before."""
    now, before = form.format(scale * row[key]), row.get("before", {})
    return f"{now} ({form.format(scale * before[key])})" if key in before else now


def markdown(rows: list[dict]) -> str:
    lines = [
        "| mesh | faces | seconds (before) | iterations (before) | precision (before) | recall (before) "
        "| lines s, 2nd run |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(
            f"| {r['mesh']} | {r['faces']} | {_pair(r, 'seconds', '{:.1f}')} "
            f"| {_pair(r, 'iterations', '{}')} "
            f"| {_pair(r, 'precision', '{:.2f} %', 100)} | {_pair(r, 'recall', '{:.1f} %', 100)} "
            f"| {r['lines']['first_seconds']:.2f} → {r['lines']['second_seconds']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def summary(rows: list[dict]) -> dict:
    def means(side: list[dict]) -> dict:
        return {
            key: round(float(np.mean([r[key] for r in side])), 5)
            for key in ("seconds", "precision", "recall")
        }

    seconds = [r["seconds"] for r in rows]
    line = {
        "summary": means(rows),
        "meshes": len(rows),
        "median_seconds": round(statistics.median(seconds), 2),
        "worst_seconds": max(seconds),
    }
    before = [r["before"] for r in rows if "before" in r]
    if len(before) == len(rows):
        line["before"] = {
            **means(before),
            "median_seconds": round(statistics.median(r["seconds"] for r in before), 2),
            "worst_seconds": max(r["seconds"] for r in before),
        }
    return line


def tree_label(tree: str) -> str:
    """A tree as the results name it: its path and commit (``+`` where its files differ from it)."""
    if tree in ("none", INSTALLED):
        return tree
    git = ["git", "-C", tree]
    commit = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout
    changed = subprocess.run([*git, "status", "--porcelain"], capture_output=True, text=True).stdout
    return f"{tree} {commit.strip()}{' +' if changed.strip() else ''}"


def parse(argv: list[str] | None) -> tuple[argparse.Namespace, list[str]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out/mesh_speed"))
    parser.add_argument("--meshes", default="", help="comma-separated names (default: all)")
    parser.add_argument("--mesh-folder", type=Path, default=SHARED_MESHES, help="folder of real .obj meshes")
    parser.add_argument(
        "--before", default="/tmp/mesh-base", help="checkout of the code before ('none': skip)"
    )
    parser.add_argument("--after", default=INSTALLED, help="checkout of the code after (default: installed)")
    parser.add_argument("--results", type=Path, default=None, help="also write the JSON lines to this file")
    parser.add_argument("--serve", default="", help=argparse.SUPPRESS)
    tree_options = parser.add_argument_group("passed to both trees")
    tree_options.add_argument("--mesh-iters", type=int, default=None, help="upper bound of iterations")
    tree_options.add_argument("--mesh-strokes", type=int, default=None)
    tree_options.add_argument("--seed", type=int, default=0)
    tree_options.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    tree_options.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=JSON",
        help="set a GenerateRequest field, e.g. mesh_sketch.reseed.every=0 (repeatable)",
    )
    args = parser.parse_args(argv)
    passed = ["--seed", str(args.seed), "--threads", str(args.threads)]
    for flag, value in (("--mesh-iters", args.mesh_iters), ("--mesh-strokes", args.mesh_strokes)):
        if value is not None:
            passed += [flag, str(value)]
    for item in args.set:
        dotted, _, text = item.partition("=")
        try:
            default_of("generate." + dotted)
        except (AttributeError, KeyError):
            parser.error(f"--set {item!r}: GenerateRequest has no field {dotted!r}")
        try:
            json.loads(text)
        except ValueError:
            parser.error(f"--set {item!r}: the value must be JSON, e.g. 0, 0.5, true or '\"y\"'")
        passed += ["--set", item]
    for side in (args.before, args.after):
        if side not in ("none", INSTALLED) and not (Path(side) / "core").is_dir():
            parser.error(f"{side} is not a checkout; make one with: git worktree add {side} HEAD")
    return args, passed


def tree_options(args: argparse.Namespace) -> dict:
    values = {"seed": args.seed}
    if args.mesh_iters is not None:
        values["mesh_iterations"] = args.mesh_iters
    if args.mesh_strokes is not None:
        values["mesh_strokes"] = args.mesh_strokes
    changes = {dotted: json.loads(text) for dotted, _, text in (item.partition("=") for item in args.set)}
    return {"values": values, "changes": changes, "threads": args.threads}


def main(argv: list[str] | None = None) -> int:
    args, passed = parse(argv)
    if args.serve:
        return serve(args.serve, tree_options(args))
    paths = write_primitives(args.out / "primitives")
    paths.update({p.stem: p for p in sorted(args.mesh_folder.glob("*.obj"))})
    names = [n for n in args.meshes.split(",") if n] or list(paths)
    unknown = [n for n in names if n not in paths]
    if unknown:
        raise SystemExit(f"unknown mesh {unknown[0]!r}; known: {', '.join(paths)}")
    sides = {"before": args.before, "after": args.after}
    trees = {side: TreeProcess(tree, passed) for side, tree in sides.items() if tree != "none"}
    lines = []
    try:
        for turn, name in enumerate(names):
            lines.append(measure(name, paths[name], trees, args.out, turn))
            print(json.dumps(lines[-1]), flush=True)
    finally:
        for tree in trees.values():
            tree.close()
    (args.out / "mesh_speed.md").write_text(markdown(lines))
    lines.append({**summary(lines), "trees": {side: tree_label(tree) for side, tree in sides.items()}})
    lines[-1]["threads"] = args.threads
    print(json.dumps(lines[-1]))
    if args.results is not None:
        args.results.write_text("".join(json.dumps(line) + "\n" for line in lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
