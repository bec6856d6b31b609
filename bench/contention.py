"""Speed beside other work: the product's paths quiet and beside one and two busy processes (pure
Python loops this bench starts and ends itself), with another commit side by side.

Busy processes: Python loops (one core each, as Blender's own Python or a render), and torch jobs
on torch's default threads (``1t``: another batch of a version without the thread policy).

Paths, each run in a fresh process:

- ``toy_stage1``: the toy Stage I, ``--prompt "a cone" --no-motion --image-model toy --iters 40``;
- ``toy_job``: README command 1 (Stage I and II on the toy priors), at ``--iters 40 --motion-iters 10``;
- ``mesh``: the mesh path on a held-in shape (the toy world's cube) at its defaults;
- ``tiny``: a tiny Stable Diffusion's Stage I (``tests.tiny_models``), 20 iterations at 64 px;
- ``raster``: the rasterizer, 4 views × 512², 16 strokes, forward + backward, on the threads a job
  would use (the thread policy; a tree without one: torch's default), median of 20.

For the batch paths the time is the batch's own ``seconds`` for the prompt (models loaded, the
stages, every file written; not the interpreter's start), and the process's wall time beside it.
``--baseline REV`` runs the same paths on that commit's tree (a ``git worktree`` made here, its
package put first on ``PYTHONPATH``), interleaved with this tree's, one JSON line per run into
``--results``.

    .venv/bin/python -m bench.contention --baseline HEAD~1 --results bench/results/contention_cpu.jsonl
    .venv/bin/python -m bench.contention --paths raster,mesh --busy 0,1 --repeats 1
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
PATHS = ("toy_stage1", "toy_job", "mesh", "tiny", "raster")
# What keeps a core busy: a Python loop (one core, as Blender's own Python or a render's), or a torch
# job on torch's default threads (another batch of a version without the thread policy).
SPINNERS = {
    "python": "while True: pass",
    "torch": "import torch\na = torch.randn(384, 384)\nwhile True: a @ a",
}
RASTER = r"""
import json, statistics, time, torch
from doodle4d.core.geometry.cameras import CameraSettings, canonical_cameras
from doodle4d.core.render.raster import RasterSettings, render
try:
    from doodle4d.core.models.threads import PIXEL_WORK, apply_thread_policy
    apply_thread_policy(0, "cpu", PIXEL_WORK * 4 * 512 * 512)
except ImportError:  # a tree without the thread policy: torch's default threads
    pass
from bench.raster import sketch
cams = canonical_cameras(["front", "left", "right", "back"], CameraSettings(width=512, height=512))
points = sketch(16).requires_grad_()
target = torch.full((4, 512, 512), 0.5)
times = []
for repeat in range(25):
    points.grad = None
    start = time.perf_counter()
    ((render(points, cams, RasterSettings()).image - target) ** 2).mean().backward()
    if repeat >= 5:
        times.append(time.perf_counter() - start)
print(json.dumps({"seconds": statistics.median(times), "threads": torch.get_num_threads()}))
"""


def batch_args(path: str, out: Path, scratch: Path) -> list[str]:
    """The batch's arguments for a batch path."""
    if path == "toy_stage1":
        stage1 = ["--prompt", "a cone", "--no-motion", "--image-model", "toy", "--iters", "40"]
        return [*stage1, "--out", str(out)]
    if path == "toy_job":
        return [
            "--prompt", "a teapot", "--motion", "a teapot jumping", "--image-model", "toy",
            "--video-model", "toy", "--iters", "40", "--motion-iters", "10", "--out", str(out),
        ]  # fmt: skip
    if path == "mesh":
        return ["--mesh", str(held_in_mesh(scratch)), "--out", str(out)]
    if path == "tiny":
        return [
            "--prompt", "a horse", "--no-motion", "--image-model", str(tiny_model(scratch)),
            "--iters", "20", "--size", "64", "--sds-resolution", "64", "--strokes", "8", "--out", str(out),
        ]  # fmt: skip
    raise ValueError(path)


def held_in_mesh(scratch: Path) -> Path:
    """The toy world's cube as an STL (a shape the mesh path is measured on elsewhere too)."""
    from bench import toy_data

    return toy_data.mesh_paths(scratch / "meshes")["cube"]


def tiny_model(scratch: Path) -> Path:
    """A tiny Stable Diffusion folder in diffusers' layout, built once per run of this bench."""
    folder = scratch / "tiny-sd"
    if not folder.exists():
        from tests.tiny_models import save_tiny_sd

        save_tiny_sd(folder, "epsilon")
    return folder


@contextmanager
def busy(count: int, kind: str = "python"):
    """``count`` busy processes of ``kind`` (:data:`SPINNERS`) until the block ends."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    spinners = [subprocess.Popen([sys.executable, "-c", SPINNERS[kind]], env=env) for _ in range(count)]
    try:
        time.sleep((3.0 if kind == "torch" else 0.5) if count else 0)  # busy before the measured run
        yield
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.wait()


def run_path(path: str, tree: Path | None, scratch: Path, python: str) -> dict:
    """One run of ``path`` with this tree's package (``tree`` None) or ``tree``'s: its seconds."""
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    env.pop("OMP_NUM_THREADS", None)  # the product's own choice, not a test's
    env["PYTHONPATH"] = os.pathsep.join(
        [str(tree / "pkg"), str(tree)] if tree is not None else [str(REPOSITORY)]
    )
    cwd = tree if tree is not None else REPOSITORY
    start = time.perf_counter()
    if path == "raster":
        done = subprocess.run([python, "-c", RASTER], cwd=cwd, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - start
        if done.returncode:
            raise SystemExit(f"bench.contention: raster failed: {done.stderr[-2000:]}")
        found = json.loads(done.stdout.strip().splitlines()[-1])
        seconds, threads = round(found["seconds"], 4), found["threads"]
        return {"seconds": seconds, "wall_seconds": round(wall, 2), "threads": threads}
    out = Path(tempfile.mkdtemp(dir=scratch, prefix=f"{path}-"))
    command = [python, "-m", "doodle4d.batch", *batch_args(path, out, scratch)]
    done = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    found = re.search(r"wrote .* \((\{.*\})\)", done.stderr)
    if done.returncode or not found:
        raise SystemExit(f"bench.contention: {path} failed ({done.returncode}): {done.stderr[-2000:]}")
    timings = json.loads(found.group(1))
    shutil.rmtree(out, ignore_errors=True)
    return {"seconds": timings["seconds"], "wall_seconds": round(wall, 2), "threads": timings.get("threads")}


def baseline_tree(revision: str, scratch: Path) -> tuple[Path, str]:
    """A worktree of ``revision`` and beside it ``pkg/doodle4d``, its package laid out as the
    extension ships it (the entry's files, ``core/``, ``operators/`` and ``ui/`` under one name)."""
    commit = git("rev-parse", revision).strip()
    tree = scratch / f"baseline-{commit[:10]}"
    git("worktree", "add", "--detach", str(tree), commit)
    package = tree / "pkg" / "doodle4d"
    package.mkdir(parents=True)
    for entry in (tree / "doodle4d_addon").iterdir():
        (package / entry.name).symlink_to(entry)
    for room in ("core", "operators", "ui"):
        (package / room).symlink_to(tree / room)
    return tree, f"{revision} ({commit[:10]})"


def git(*args: str) -> str:
    done = subprocess.run(["git", "-C", str(REPOSITORY), *args], check=True, capture_output=True, text=True)
    return done.stdout


def load_average() -> float:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return 0.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.contention", description=__doc__.split("\n\n")[0])
    parser.add_argument("--paths", default=",".join(PATHS))
    parser.add_argument(
        "--busy", default="0,1,2,1t", help="busy processes beside each run: N Python loops, Nt torch jobs"
    )
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--baseline", default="", help="a git revision to run side by side")
    parser.add_argument("--results", type=Path, help="append the JSON lines here")
    args = parser.parse_args(argv)
    paths = args.paths.split(",")
    unknown = sorted(set(paths) - set(PATHS))
    if unknown:
        parser.error(f"unknown path {unknown[0]!r}; known: {', '.join(PATHS)}")
    scratch = Path(tempfile.mkdtemp(prefix="doodle4d-contention-"))
    head = git("rev-parse", "--short=10", "HEAD").strip()
    dirty = " + changes" if git("status", "--porcelain", "--untracked-files=no").strip() else ""
    trees: list[tuple[Path | None, str]] = [(None, f"this tree ({head}{dirty})")]
    try:
        if args.baseline:
            trees.append(baseline_tree(args.baseline, scratch))
        for path in paths:  # built once, before anything is timed
            if path in ("mesh", "tiny"):
                batch_args(path, scratch / "unused", scratch)
        for level in args.busy.split(","):
            count, kind = int(level.rstrip("t")), "torch" if level.endswith("t") else "python"
            for path in paths:
                for repeat in range(args.repeats):
                    order = trees if repeat % 2 == 0 else trees[::-1]
                    for tree, name in order:
                        with busy(count, kind):
                            load = load_average()
                            measured = run_path(path, tree, scratch, sys.executable)
                        line = {"bench": "contention", "path": path, "tree": name, "busy": count,
                                "busy_kind": kind, "cores": os.cpu_count(), "load_before": load,
                                **measured}  # fmt: skip
                        print(json.dumps(line), flush=True)
                        if args.results:
                            with args.results.open("a", encoding="utf-8") as handle:
                                handle.write(json.dumps(line) + "\n")
    finally:
        for tree, _ in trees:
            if tree is not None:
                git("worktree", "remove", "--force", str(tree))
        shutil.rmtree(scratch, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
