"""Headless batch: text (or a mesh) → 3D sketch (Stage I) → motion (Stage II) → Blender files.

    .venv/bin/python doodle4d_addon/batch.py --prompt "a horse" --motion "a horse galloping" --out out
    .venv/bin/python doodle4d_addon/batch.py --prompts-file prompts.jsonl --out out
    .venv/bin/python doodle4d_addon/batch.py --mesh cube.obj --out out      # no model, no motion

It runs in-process and so needs a Python with torch *and* the ``bpy`` module (the project's
``.venv`` has both). Per prompt it writes, in ``OUT/<slug>/``: ``sketch.json`` (the document,
with frames when animated), ``views.png`` (the four views, depth-coloured), ``motion_front.gif``
and ``motion_side.gif`` (when animated) and ``scene.blend`` (a Curve object with the document
stored on it and the motion baked as keyframes). A failing prompt is reported in one line and the
batch goes on; the exit code is 0 only if every prompt succeeded.

A prompts file holds one prompt per line, or JSON lines such as
``{"prompt": "a horse", "motion": "a horse galloping", "seed": 3}``; ``#`` starts a comment.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

# The folder that holds core/: the repository (batch.py in doodle4d_addon/) or, inside the installed
# extension (``blender -c doodle4d``), the extension's own folder.
ROOT = next(p for p in Path(__file__).resolve().parents if (p / "core" / "__init__.py").is_file())
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SCENE_FPS = 24

from core.files import slug  # noqa: E402  (after sys.path)
from core.settings import OPTION, OPTIONS, Option, default_of, field_of  # noqa: E402


@dataclass
class PromptEntry:
    """One prompt of the batch (a line of a prompts file): what to draw, how it moves, its seed."""

    prompt: str
    motion: str
    seed: int


def positive(name: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a positive integer, not {text!r}") from None
        if value <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be a positive integer, not {value}")
        return value

    return parse


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="batch.py", description="4-Doodle headless batch: prompts → 4D sketches."
    )
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--prompt", help="what to draw, e.g. 'a horse'")
    source.add_argument("--prompts-file", type=Path, help="one prompt per line, or JSON lines")
    parser.add_argument("--motion", default="", help=field_of("animate.motion_prompt").metadata["doc"])
    parser.add_argument("--no-motion", action="store_true", help="Stage I only: a static sketch")
    parser.add_argument("--out", type=Path, default=Path("out"), help="output folder (default: out)")
    mesh_doc = field_of("generate.mesh").metadata["doc"]
    parser.add_argument("--mesh", default=default_of("generate.mesh"), help=mesh_doc)
    for option in OPTIONS:
        add_option(parser, option)
    parser.add_argument(
        "--output", default="curve", choices=["curve", "gpencil", "both"], help="objects (curve)"
    )
    parser.add_argument("--resume", action="store_true", help="skip prompts whose folder is complete")
    parser.add_argument("--backend-python", default="", help="a Python with torch, when this one has none")
    args = parser.parse_args(argv)
    if args.prompt is None and args.prompts_file is None and not args.mesh:
        parser.error("give --prompt TEXT, --prompts-file FILE or --mesh FILE")
    text_only = [OPTION["strokes"], OPTION["iterations"]]
    if args.prompt is None and args.prompts_file is None and args.mesh:
        given = [o.cli for o in text_only if getattr(args, o.name) != o.default]
        if given:  # a mesh alone runs the mesh's counts: say so rather than ignore the flag
            parser.error(
                f"{' and '.join(given)} set a prompt's sketch; for a mesh alone use "
                "--mesh-strokes and --mesh-iters"
            )
    for option in OPTIONS:
        low = option.meta.get("min")
        if low is not None and getattr(args, option.name) < low:
            parser.error(f"{option.cli} must be at least {low}, not {getattr(args, option.name)}")
    return args


def add_option(parser: argparse.ArgumentParser, option: Option) -> None:
    """``--flag`` for one of core.settings.OPTIONS: its default, help and choices from there."""
    default, help_text = option.default, f"{option.doc} (default: {option.default})"
    if isinstance(default, bool):  # --augment / --no-augment
        flag = argparse.BooleanOptionalAction
        parser.add_argument(option.cli, dest=option.name, action=flag, default=default, help=help_text)
    elif isinstance(default, int):
        kind = positive(option.cli) if option.meta.get("min", 0) >= 1 else int
        parser.add_argument(option.cli, dest=option.name, type=kind, default=default, help=help_text)
    elif isinstance(default, float):
        parser.add_argument(option.cli, dest=option.name, type=float, default=default, help=help_text)
    else:
        choices = option.meta.get("choices")
        parser.add_argument(option.cli, dest=option.name, default=default, choices=choices, help=help_text)


def read_entries(args: argparse.Namespace) -> list[PromptEntry]:
    if args.prompts_file is None:
        return [PromptEntry(args.prompt or "", args.motion, args.seed)]
    try:
        lines = args.prompts_file.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise SystemExit(f"batch.py: error: cannot read the prompts file {args.prompts_file}: {exc}") from exc
    entries = []
    for number, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if not line.startswith("{"):
            entries.append(PromptEntry(line, args.motion, args.seed))
            continue
        try:
            entry = json.loads(line)
            entries.append(
                PromptEntry(
                    str(entry["prompt"]),
                    str(entry.get("motion", args.motion)),
                    int(entry.get("seed", args.seed)),
                )
            )
        except (ValueError, KeyError, TypeError) as exc:
            raise SystemExit(
                f"batch.py: error: line {number} of {args.prompts_file} is not a prompt entry "
                f'({exc}); write {{"prompt": ..., "motion": ..., "seed": ...}}'
            ) from exc
    if not entries:
        raise SystemExit(f"batch.py: error: the prompts file {args.prompts_file} holds no prompts")
    return entries


def requests(entry: PromptEntry, args: argparse.Namespace) -> tuple[dict, dict | None]:
    """The entry's requests (core.settings, built from the options as the panel builds them), as
    the worker protocol's plain dicts."""
    from core.config import to_dict
    from core.settings import build_requests

    values = {option.name: getattr(args, option.name) for option in OPTIONS}
    values["seed"] = entry.seed
    motion = "" if args.no_motion else (entry.motion or entry.prompt)
    generate, animate = build_requests(values, prompt=entry.prompt, motion_prompt=motion, mesh=args.mesh)
    return to_dict(generate), (to_dict(animate) if motion else None)


class Bars:
    """One progress bar per stage, fed by progress events: tqdm where it is installed, else (a
    stock Blender's Python) a line at every tenth of the stage."""

    def __init__(self, name: str) -> None:
        self.name, self.bar, self.stage, self.shown = name, None, None, -1

    def __call__(self, event: dict) -> None:
        if event["stage"] != self.stage:
            self.close()
            self.stage = event["stage"]
            label = {"stage1": "Stage I ", "stage2": "Stage II"}.get(self.stage, self.stage)
            self.label = f"{label} {self.name}"
            try:
                from tqdm import tqdm
            except ImportError:
                self.bar = None
            else:
                self.bar = tqdm(total=event["total"], desc=self.label, unit="it", file=sys.stderr)
        if self.bar is not None:
            self.bar.update(event["iteration"] - self.bar.n)
            self.bar.set_postfix(loss=f"{event['loss']:.4g}")
            return
        tenth = 10 * event["iteration"] // event["total"]
        if tenth != self.shown:
            self.shown = tenth
            done, total, loss = event["iteration"], event["total"], event["loss"]
            print(f"{self.label}: {done}/{total} loss {loss:.4g}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.bar, self.shown = None, -1


class PromptFailed(Exception):
    """A prompt failed with a message for the user (the batch reports it and goes on)."""


def run_in_process(generate: dict, animate: dict | None, folder: Path, bars: Bars):
    from core.config import from_dict
    from core.errors import Doodle4DError
    from core.exports import write_outputs
    from core.pipeline import pipeline
    from core.settings import AnimateRequest, GenerateRequest

    try:
        document, _ = pipeline(
            from_dict(GenerateRequest, generate),
            None if animate is None else from_dict(AnimateRequest, animate),
            progress=lambda event: bars(event.to_dict()),
        )
        write_outputs(document, folder)
    except Doodle4DError as exc:
        raise PromptFailed(str(exc)) from exc
    return document


def run_in_worker(generate: dict, animate: dict | None, folder: Path, bars: Bars, python: str):
    """The same job in a worker process: how a stock Blender (no torch) runs the batch."""
    from core.sketch import SketchDocument
    from operators.worker_client import WorkerJob

    message = {"type": "pipeline", "generate": generate, "animate": animate, "outputs": str(folder)}
    try:
        job = WorkerJob(python, ROOT, message)
    except RuntimeError as exc:
        raise PromptFailed(str(exc)) from exc
    while True:
        job.finished.wait(0.1)
        for reply in job.poll():
            if reply["type"] == "progress":
                bars(reply)
            elif reply["type"] == "result":
                return SketchDocument.from_dict(reply["document"])
            elif reply["type"] == "error":
                raise PromptFailed(reply["message"])
            elif reply["type"] == "exit":
                raise PromptFailed(job.crash_message(reply["code"]))


def run_one(entry: PromptEntry, args: argparse.Namespace, folder: Path, backend: str | None) -> dict:
    """Generate (and animate) one sketch into ``folder``, written whole or not at all."""
    generate, animate = requests(entry, args)
    partial = folder.with_name(f".{folder.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    bars = Bars(folder.name)
    start = time.perf_counter()
    try:
        if backend is None:
            document = run_in_process(generate, animate, partial, bars)
        else:
            document = run_in_worker(generate, animate, partial, bars, backend)
        save_blend(document, partial / "scene.blend", folder.name, args.output)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    finally:
        bars.close()
    shutil.rmtree(folder, ignore_errors=True)
    partial.replace(folder)
    return {"seconds": round(time.perf_counter() - start, 2), "frames": document.num_frames}


def save_blend(document, path: Path, name: str, output: str) -> None:
    """scene.blend: the sketch as a Curve and/or Grease Pencil object with its motion baked."""
    import bpy

    from core.config import stroke_radius
    from operators import objects

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps = SCENE_FPS
    objects.build_sketch_objects(
        name,
        document.control_points,
        document.to_json(),
        output=output,
        frames=document.frames,
        start_frame=1,
        frame_step=max(1, round(SCENE_FPS / document.fps)),
        depth_colours=True,
        pencil_name=f"{name} (pencil)",
        select=False,
        radius=stroke_radius(document.settings),
    )
    partial = path.with_name(path.stem + ".partial.blend")
    bpy.ops.wm.save_as_mainfile(filepath=str(partial), check_existing=False, compress=True)
    partial.replace(path)


def find_backend(args: argparse.Namespace) -> str | None:
    """None: run in this process (it has torch). Else the Python that runs the worker."""
    import importlib.util
    import os

    if args.backend_python:
        return args.backend_python
    if importlib.util.find_spec("torch") is not None:
        return None
    if os.environ.get("DOODLE4D_BACKEND_PYTHON"):
        return os.environ["DOODLE4D_BACKEND_PYTHON"]
    raise SystemExit(
        "batch.py: error: torch is not importable in this Python (a stock Blender has none); pass "
        "--backend-python /path/to/python-with-torch (or set DOODLE4D_BACKEND_PYTHON), or run the batch "
        "with the project's Python: .venv/bin/python doodle4d_addon/batch.py ..."
    )


def finished(folder: Path) -> bool:
    return (folder / "sketch.json").is_file() and (folder / "scene.blend").is_file()


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]
    args = parse_args(argv)
    entries = read_entries(args)
    backend = find_backend(args)
    from core.hub import quiet_model_libraries

    quiet_model_libraries()
    summary: dict = {"settings": {k: str(v) for k, v in vars(args).items()}, "prompts": []}
    failures = 0
    for index, entry in enumerate(entries):
        folder = args.out / slug(entry.prompt or Path(args.mesh).stem, f"sketch-{index:03d}")
        record = {"prompt": entry.prompt, "motion": entry.motion, "seed": entry.seed, "folder": folder.name}
        if args.resume and finished(folder):
            print(f"batch.py: {folder.name}: already done, skipped (--resume)", file=sys.stderr)
            summary["prompts"].append({**record, "status": "skipped"})
            continue
        try:
            timings = run_one(entry, args, folder, backend)
        except PromptFailed as exc:
            failures += 1
            print(f"batch.py: {folder.name}: {exc}", file=sys.stderr)
            summary["prompts"].append({**record, "status": "failed", "error": str(exc)})
            continue
        summary["prompts"].append({**record, "status": "done", **timings})
        print(f"batch.py: {folder.name}: wrote {folder} ({json.dumps(timings)})", file=sys.stderr)
    if any(p["status"] != "failed" for p in summary["prompts"]):
        from core.files import write_atomic

        write_atomic(args.out / "summary.json", json.dumps(summary, indent=2))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
