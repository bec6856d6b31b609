"""Headless batch: text (or a mesh) → 3D sketch (Stage I) → motion (Stage II) → Blender files.

    .venv/bin/python -m doodle4d.batch --prompt "a horse" --motion "a horse galloping" --out out
    .venv/bin/python -m doodle4d.batch --prompts-file prompts.jsonl --out out
    .venv/bin/python -m doodle4d.batch --mesh cube.obj --out out      # no model, no motion
    blender -b --python doodle4d_addon/batch.py -- --prompt "a horse" --out out   # as a file

It runs in-process and so needs a Python with torch *and* the ``bpy`` module (the project's
``.venv`` has both). Per prompt it writes, in ``OUT/<folder>/``: ``sketch.json`` (the document,
with frames when animated), ``views.png`` (the four views, depth-coloured), ``motion_front.gif``
and ``motion_side.gif`` (when animated), ``sketch.glb`` and ``sketch.usda`` (animated when the
sketch moves), ``scene.blend`` (a Curve object with the document stored on it and the motion baked
as keyframes), ``scene.abc`` (Blender's Alembic export of that scene) and, last, ``done.json``:
the marker that says the folder is complete (every file was written and read back; their sizes,
the prompt, motion and seed).

Nothing lost, nothing corrupted, every bad input one sentence:

- everything is checked before anything runs (arguments and their bounds, every line of a prompts
  file, the output folder: made and written to); a refusal is one ``batch.py: error: ...`` line
  (argparse's usage line first for a bad argument) and exit status 2;
- a prompt is written into a fresh hidden ``OUT/.<folder>.partial/`` (links found there are removed,
  never followed), every file is verified (``scene.blend`` reopened), ``done.json`` is written last
  and the folder is renamed into place; ``--resume`` skips only folders whose ``done.json`` matches
  the entry and its files;
- any exception in one prompt is that prompt's one line, ``batch.py: <folder>: <message>``
  (unexpected ones with their traceback in ``OUT/errors.log``), and the batch goes on; the exit
  status is 1 if any prompt failed;
- SIGINT (Ctrl-C) and SIGTERM stop the batch in one line, leave no partial folder, write
  ``summary.json`` for what finished and exit with 130 and 143.

A prompts file holds one prompt per line, or JSON lines such as
``{"prompt": "a horse", "motion": "a horse galloping", "seed": 3}``; ``#`` starts a comment.
"""

from __future__ import annotations

if __name__ == "__main__" and not __package__:
    # Run as a file (``blender -b --python .../batch.py -- ARGS``, ``python .../batch.py ARGS``):
    # import the package this file belongs to from where it lies (the extension's folder, or the
    # repository's folders laid out as the zip lays them out), then run its batch.
    import importlib.util
    import sys
    from pathlib import Path

    _here = Path(__file__).resolve().parent
    _rooms = [_here] if (_here / "core").is_dir() else [_here, _here.parent]
    _spec = importlib.util.spec_from_file_location(
        "doodle4d", _here / "__init__.py", submodule_search_locations=[str(p) for p in _rooms]
    )
    sys.modules["doodle4d"] = _package = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(_package)
    from doodle4d import batch as _batch

    sys.exit(_batch.main())

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from .core import cluster  # the batch on Ray: --ray
from .core.config.estimate import RateTracker, format_duration  # standard library only
from .core.config.requests import OPTION, OPTIONS, Option, default_of, field_of
from .core.config.settings import MAX_SEED
from .core.errors import Doodle4DError
from .core.files import atomic_path, parse_json, slug, write_atomic

SCENE_FPS = 24
MARKER = "done.json"  # written last into a prompt's folder: the folder is complete
ERRORS_LOG = "errors.log"  # OUT/errors.log: the tracebacks of unexpected failures
EXIT_REFUSED = 2  # nothing ran: a bad argument, prompts file or output folder (argparse's status)
ENTRY_KEYS = ("prompt", "motion", "seed")



@dataclass
class PromptEntry:
    """One prompt of the batch (a line of a prompts file): what to draw, how it moves, its seed."""

    prompt: str
    motion: str
    seed: int


class Refused(Exception):
    """Input refused before anything ran: ``main`` prints ``batch.py: error: <message>``, exits 2."""


class PromptFailed(Exception):
    """A prompt failed with a message for the user (the batch reports it and goes on)."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived: the batch stops (a KeyboardInterrupt, so no ``except Exception``
    on the way up swallows it)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def short(text: object, limit: int = 60) -> str:
    text = str(text)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def one_line(text: object, limit: int = 1000) -> str:
    """``text`` as one line of at most ``limit`` characters (messages can hold newlines)."""
    return short(" ".join(str(text).split()), limit)


# ------------------------------------------------------------------------------------ arguments
def integer(option: Option):
    """argparse type of an integer option: an integer (``--strokes`` ≥ 1 as "a positive integer")."""
    low = option.meta.get("min", 0)
    kind = "a positive integer" if low >= 1 else "an integer"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:  # also an integer of more digits than Python reads
            raise argparse.ArgumentTypeError(f"{option.cli} must be {kind}, not {short(text)!r}") from None
        if value <= 0 and low >= 1:
            raise argparse.ArgumentTypeError(f"{option.cli} must be {kind}, not {value}")
        return value

    return parse


def number(option: Option):
    """argparse type of a float option: a finite number (``nan`` and ``inf`` are refused)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{option.cli} must be a number, not {short(text)!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{option.cli} must be a finite number, not {text!r}")
        return value

    return parse


def add_option(parser: argparse.ArgumentParser, option: Option) -> None:
    """``--flag`` for one of core.settings.OPTIONS: its default, help and choices from there."""
    default, help_text = option.default, f"{option.doc} (default: {option.default})"
    if "max" in option.meta:
        help_text = f"{option.doc} (default: {option.default}, at most {option.meta['max']})"
    if isinstance(default, bool):  # --augment / --no-augment
        flag = argparse.BooleanOptionalAction
        parser.add_argument(option.cli, dest=option.name, action=flag, default=default, help=help_text)
    elif isinstance(default, int):
        parser.add_argument(
            option.cli, dest=option.name, type=integer(option), default=default, help=help_text
        )
    elif isinstance(default, float):
        parser.add_argument(
            option.cli, dest=option.name, type=number(option), default=default, help=help_text
        )
    else:
        choices = option.meta.get("choices")
        parser.add_argument(option.cli, dest=option.name, default=default, choices=choices, help=help_text)


# Request fields that are not in OPTIONS but have a flag: a refusal names the flag.
OTHER_FLAGS = {"generate.prompt": "--prompt", "animate.motion_prompt": "--motion", "generate.mesh": "--mesh"}


def flag_of(message: str) -> str | None:
    """The flag a core.settings refusal is about (it names the setting by its dotted path)."""
    paths = {path: o.cli for o in OPTIONS for path in o.paths} | OTHER_FLAGS
    for path in sorted(paths, key=len, reverse=True):
        if f"setting {path} " in message or f"setting {path}." in message:
            return paths[path]
    return None


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="batch.py", description="4-Doodle headless batch: prompts → 4D sketches."
    )
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--prompt", help="what to draw, e.g. 'a horse'")
    source.add_argument("--prompts-file", type=Path, help="one prompt per line, or JSON lines")
    source.add_argument(
        "--document",
        type=Path,
        help="animate a sketch document (sketch.json) again (Stage II only), its pinned frames as they are",
    )
    parser.add_argument("--motion", default="", help=field_of("animate.motion_prompt").metadata["doc"])
    parser.add_argument("--no-motion", action="store_true", help="Stage I only: a static sketch")
    parser.add_argument("--out", type=Path, default=Path("out"), help="output folder (default: out)")
    mesh_doc = field_of("generate.mesh").metadata["doc"]
    parser.add_argument("--mesh", default=default_of("generate.mesh"), help=mesh_doc)
    parser.add_argument(
        "--init",
        type=Path,
        help="start from this sketch's strokes (sketch.json) instead of random ones: Refine them",
    )
    parser.add_argument(
        "--lock",
        default="",
        help="with --init: keep these strokes exactly (all, or indices like 0,2,5) and add --add new ones: "
        "Complete",
    )
    for option in OPTIONS:
        add_option(parser, option)
    parser.add_argument(
        "--output", default="curve", choices=["curve", "gpencil", "both"], help="objects (curve)"
    )
    parser.add_argument(
        "--resume", action="store_true", help="skip prompts whose folder holds a matching done.json"
    )
    parser.add_argument("--backend-python", default="", help="a Python with torch, when this one has none")
    cluster.add_arguments(parser)
    args = parser.parse_args(argv)
    cluster.check_arguments(parser, args)
    if args.lock and args.init is None:
        parser.error("--lock names strokes of the --init sketch; give --init sketch.json")
    if args.document is not None:
        if args.mesh or args.no_motion:
            parser.error("--document animates a sketch: it takes neither --mesh nor --no-motion")
        if args.init is not None:
            parser.error("--init starts a new sketch and --document animates one: give one of them")
        return args
    if args.prompt is None and args.prompts_file is None and not args.mesh:
        parser.error("give --prompt TEXT, --prompts-file FILE, --mesh FILE or --document FILE")
    if args.prompt is not None and not args.prompt.strip() and not args.mesh:
        parser.error("--prompt is empty; say what to draw, e.g. --prompt 'a horse' (or give --mesh FILE)")
    text_only = [OPTION["strokes"], OPTION["iterations"]]
    if args.prompt is None and args.prompts_file is None and args.mesh:
        given = [o.cli for o in text_only if getattr(args, o.name) != o.default]
        if given:  # a mesh alone runs the mesh's counts: say so rather than ignore the flag
            parser.error(
                f"{' and '.join(given)} set a prompt's sketch; for a mesh alone use "
                "--mesh-strokes and --mesh-iters"
            )
    for option in OPTIONS:  # the bounds of core.settings, named by the flag
        value, low, high = getattr(args, option.name), option.meta.get("min"), option.meta.get("max")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        if low is not None and value < low:
            parser.error(f"{option.cli} must be at least {low}, not {short(value)}")
        if high is not None and value > high:
            parser.error(f"{option.cli} must be at most {high}, not {short(value)}")
    try:  # every other check of the requests (core.settings), as a prompt would meet it
        requests(PromptEntry(args.prompt or "", args.motion, args.seed), args)
    except Doodle4DError as exc:
        flag = flag_of(str(exc))
        parser.error(f"{flag}: {exc}" if flag else str(exc))
    return args


# -------------------------------------------------------------------------------- prompts file
def read_entries(args: argparse.Namespace) -> list[PromptEntry]:
    """The batch's prompts; a prompts file is read and checked whole (every line, as its requests
    would be built) before anything runs, so a bad line refuses the file: :class:`Refused`."""
    if args.document is not None:
        from .core.document.sketch import SketchDocument

        try:
            args.static = SketchDocument.load(args.document)
        except Doodle4DError as exc:
            raise Refused(str(exc).rstrip(".")) from exc
        static = args.static
        entry = PromptEntry(static.prompt, args.motion or static.motion_prompt, args.seed)
        if not motion_of(entry, args).strip():
            raise Refused(f"{args.document} has no prompt or motion prompt; say how it moves with --motion")
        try:
            requests(entry, args)
        except Doodle4DError as exc:
            raise Refused(str(exc).rstrip(".")) from exc
        return [entry]
    if args.init is not None:
        args.start = start_of(args.init, args.lock, args.new_strokes)
    if args.prompts_file is None:
        return [PromptEntry(args.prompt or "", args.motion, args.seed)]
    name = args.prompts_file
    try:
        lines = name.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise Refused(f"cannot read the prompts file {name}: {reason}") from exc
    entries = []
    for number, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            entry = entry_of(line, f"Line {number} of {name}", args)
            requests(entry, args)  # its settings (a prompt too long, ...) refused now, not later
        except Doodle4DError as exc:
            message = str(exc)
            where = f"Line {number} of {name}"
            raise Refused(message if message.startswith(where) else f"{where}: {message}") from exc
        entries.append(entry)
    if not entries:
        raise Refused(f"the prompts file {name} holds no prompts")
    return entries


def start_of(path: Path, lock: str, add: int) -> dict:
    """The strokes ``--init`` starts from and those ``--lock`` keeps, as the worker's generate
    message carries them (``init_points``, ``locked``; ``add`` new strokes join locked ones);
    :class:`Refused` with why when the file or the lock is not right."""
    from .core.document.sketch import SketchDocument, check_start

    try:
        points = SketchDocument.load(path).control_points
        if lock.strip().lower() == "all":
            locked = list(range(len(points)))
        else:
            try:
                locked = [int(part) for part in lock.split(",") if part.strip()]
            except ValueError:
                raise Doodle4DError(
                    f"--lock takes 'all' or stroke indices like 0,2,5, not {short(lock)}."
                ) from None
        locked = check_start(len(points), locked, add)
    except Doodle4DError as exc:
        raise Refused(str(exc).rstrip(".")) from exc
    return {"init_points": points.tolist(), "locked": locked}


def entry_of(line: str, where: str, args: argparse.Namespace) -> PromptEntry:
    """One line of a prompts file: plain text is the prompt; a ``{`` starts a JSON object with
    "prompt" (text; may be empty with --mesh), and optionally "motion" (text) and "seed" (an integer
    in [0, MAX_SEED]), nothing else."""
    if not line.startswith("{"):
        return PromptEntry(line, args.motion, args.seed)
    entry = parse_json(line, where)
    example = '{"prompt": "a horse", "motion": "a horse galloping", "seed": 3}'
    if not isinstance(entry, dict):
        raise Doodle4DError(f"{where} is not a prompt entry; write {example}.")
    unknown = sorted(set(entry) - set(ENTRY_KEYS))
    if unknown:
        raise Doodle4DError(
            f"{where} has an unknown key {short(unknown[0])!r}; the keys are {', '.join(ENTRY_KEYS)}."
        )
    if "prompt" not in entry:
        raise Doodle4DError(f'{where} has no "prompt"; write {example}.')
    prompt, motion, seed = entry["prompt"], entry.get("motion", args.motion), entry.get("seed", args.seed)
    if not isinstance(prompt, str):
        raise Doodle4DError(f'{where}: "prompt" must be text, not {short(json.dumps(prompt))}.')
    if not prompt.strip() and not args.mesh:
        raise Doodle4DError(f'{where}: "prompt" is empty; say what to draw (or give --mesh FILE).')
    if not isinstance(motion, str):
        raise Doodle4DError(f'{where}: "motion" must be text, not {short(json.dumps(motion))}.')
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise Doodle4DError(f'{where}: "seed" must be an integer, not {short(json.dumps(seed))}.')
    if not 0 <= seed <= MAX_SEED:
        shown = short(seed) if seed.bit_length() < 128 else f"an integer of {seed.bit_length()} bits"
        raise Doodle4DError(f'{where}: "seed" must be between 0 and {MAX_SEED}, not {shown}.')
    return PromptEntry(prompt, motion, seed)


def requests(entry: PromptEntry, args: argparse.Namespace) -> tuple[dict, dict | None]:
    """The entry's requests (core.settings, built from the options as the panel builds them), as
    the worker protocol's plain dicts."""
    from .core.config.fields import to_dict
    from .core.config.requests import build_requests

    values = {option.name: getattr(args, option.name) for option in OPTIONS}
    values["seed"] = entry.seed
    motion = motion_of(entry, args)
    generate, animate = build_requests(values, prompt=entry.prompt, motion_prompt=motion, mesh=args.mesh)
    return to_dict(generate), (to_dict(animate) if motion else None)


def motion_of(entry: PromptEntry, args: argparse.Namespace) -> str:
    """Stage II's prompt: the entry's motion, else its prompt; empty (no Stage II) with --no-motion."""
    return "" if args.no_motion else (entry.motion or entry.prompt)


def folder_names(entries: list[PromptEntry], args: argparse.Namespace) -> list[str]:
    """One folder per entry, unique within the batch: the prompt's slug (the mesh's name for an
    empty prompt), then ``-2``, ``-3``, ... for later entries whose slug is taken. Depends only on
    the entries and their order, so ``--resume`` finds each entry's folder again."""
    names: list[str] = []
    taken: set[str] = set()
    for index, entry in enumerate(entries):
        stem = Path(args.document).stem if args.document else Path(args.mesh).stem
        base = slug(entry.prompt or stem, f"sketch-{index:03d}")
        name, n = base, 2
        while name in taken:
            name, n = f"{base}-{n}", n + 1
        taken.add(name)
        names.append(name)
    return names


# ------------------------------------------------------------------------------- output folder
def prepare_out(out: Path) -> list[Path]:
    """Check the output folder before anything runs: it is (or is made as) a folder a file can be
    written in. Returns the folders it made (removed again if the batch writes nothing)."""
    if out.exists() and not out.is_dir():
        raise Refused(f"--out {out} is a file, not a folder; name a folder")
    made = [p for p in (out, *out.parents) if not os.path.lexists(p)]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        remove_made(made)  # the parents it made before it failed
        raise Refused(f"cannot make the output folder {out}: {exc.strerror or exc}") from exc
    try:
        fd, probe = tempfile.mkstemp(prefix=".doodle4d-probe-", dir=out)
        try:
            os.write(fd, b"4-Doodle checks it can write here\n")
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        remove_made(made)
        raise Refused(f"cannot write in the output folder {out}: {exc.strerror or exc}") from exc
    return made  # deepest first


def remove_made(made: list[Path]) -> None:
    """Remove the folders :func:`prepare_out` made, deepest first, while they are empty."""
    for folder in made:
        try:
            os.rmdir(folder)
        except OSError:
            return


def clear(path: Path) -> None:
    """Remove whatever is at ``path`` without following links: a link or a file is unlinked, a real
    folder removed with what it holds (shutil.rmtree does not follow the links inside)."""
    if path.is_symlink() or (os.path.lexists(path) and not path.is_dir()):
        path.unlink()
    elif path.is_dir():
        shutil.rmtree(path)


# ---------------------------------------------------------------------------------- progress
class Bars:
    """One progress bar per stage, fed by progress events: tqdm where it is installed (its time
    left is from its own measured rate; ``initial`` keeps a resumed run's jump out of that rate),
    else (a stock Blender's Python) a line at every tenth of the stage with the time left from the
    measured rate (core.estimate.RateTracker, as the panel shows it)."""

    def __init__(self, name: str) -> None:
        self.name, self.bar, self.stage, self.shown = name, None, None, -1
        self.rate: RateTracker | None = None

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
                self.bar = tqdm(
                    total=event["total"],
                    initial=event["iteration"],
                    desc=self.label,
                    unit="it",
                    file=sys.stderr,
                )
            self.rate = RateTracker(event["total"])
        if self.bar is not None:
            self.bar.update(event["iteration"] - self.bar.n)
            self.bar.set_postfix(loss=f"{event['loss']:.4g}")
            return
        left = self.rate.update(event["iteration"])
        tenth = 10 * event["iteration"] // event["total"]
        if tenth != self.shown:
            self.shown = tenth
            done, total, loss = event["iteration"], event["total"], event["loss"]
            eta = "" if left is None else f", about {format_duration(left)} left"
            print(f"{self.label}: {done}/{total} loss {loss:.4g}{eta}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.bar, self.shown = None, -1


# ------------------------------------------------------------------------------------- signals
class Signals:
    """SIGINT and SIGTERM raise :class:`Interrupted` in the main thread, once: a second signal
    while the batch cleans up is ignored, and one that arrives while a prompt's folder is being
    renamed into place waits for the rename (:meth:`deferred`)."""

    def __init__(self) -> None:
        self.received: int | None = None
        self.deferring = False
        self.previous: dict[int, object] = {}

    def install(self) -> None:
        for signum in (signal.SIGINT, signal.SIGTERM):
            try:
                self.previous[signum] = signal.signal(signum, self.handle)
            except ValueError:  # not the main thread (an embedding host): leave its handlers
                return

    def restore(self) -> None:
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)
        self.previous.clear()

    def handle(self, signum: int, frame) -> None:
        if self.received is not None:
            return
        self.received = signum
        if not self.deferring:
            raise Interrupted(signum)

    @contextmanager
    def deferred(self):
        self.deferring = True
        try:
            yield
        finally:
            self.deferring = False

    def check(self) -> None:
        if self.received is not None:
            raise Interrupted(self.received)


# ------------------------------------------------------------------------------------- running
def run_in_process(
    generate: dict, animate: dict | None, folder: Path, bars: Bars, static=None, start: dict | None = None
):
    """Stage I then II (or, for ``static``, a document given with --document, Stage II alone);
    ``start``: the strokes to start from and those locked (:func:`start_of`)."""
    from .core.config.fields import from_dict
    from .core.config.requests import AnimateRequest, GenerateRequest
    from .core.document.exports import write_outputs
    from .core.optim.pipeline import animate as animate_document
    from .core.optim.pipeline import pipeline

    progress = lambda event: bars(event.to_dict())  # noqa: E731
    if static is not None:
        document, _ = animate_document(static, from_dict(AnimateRequest, animate), progress=progress)
    else:
        document, _ = pipeline(
            from_dict(GenerateRequest, generate),
            None if animate is None else from_dict(AnimateRequest, animate),
            progress=progress,
            **(start or {}),
        )
    write_outputs(document, folder)
    return document


def run_in_worker(
    generate: dict,
    animate: dict | None,
    folder: Path,
    bars: Bars,
    python: str,
    static=None,
    start: dict | None = None,
):
    """The same job in a worker process: how a stock Blender (no torch) runs the batch. Whatever
    ends the wait (an error, an interruption) kills the worker and waits for it, so it writes
    nothing more into ``folder``."""
    from .core.document.sketch import SketchDocument
    from .operators.worker_client import WorkerJob

    message = {
        "type": "pipeline",
        "generate": generate,
        "animate": animate,
        "outputs": str(folder),
        **(start or {}),
    }
    if static is not None:
        message = {
            "type": "animate",
            "document": static.to_dict(),
            "request": animate,
            "outputs": str(folder),
        }
    try:
        job = WorkerJob(python, message)
    except RuntimeError as exc:
        raise PromptFailed(str(exc)) from exc
    try:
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
    except BaseException:
        job.kill()
        try:
            job.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pass
        raise


def run_one(
    entry: PromptEntry, args: argparse.Namespace, folder: Path, backend: str | None, signals: Signals
) -> dict:
    """Generate (and animate) one sketch into ``folder``, written whole or not at all: into a
    fresh ``.<folder>.partial/``, every file verified, ``done.json`` last, then renamed into place."""
    generate, animate = requests(entry, args)
    partial = folder.with_name(f".{folder.name}.partial")
    bars = Bars(folder.name)
    start = time.perf_counter()
    with signals.deferred():
        clear(partial)  # a stale one (a killed run), or a link or file planted there: never followed
    try:
        try:
            os.mkdir(partial)  # exclusive: a fresh, real folder of our own
        except FileExistsError:
            raise PromptFailed(
                f"{partial} appeared while it was being made; is another batch writing to {folder.parent}?"
            ) from None
        if backend is None:
            document = run_in_process(
                generate, animate, partial, bars, getattr(args, "static", None), getattr(args, "start", None)
            )
        else:
            document = run_in_worker(
                generate,
                animate,
                partial,
                bars,
                backend,
                getattr(args, "static", None),
                getattr(args, "start", None),
            )
        bars.close()
        objects = save_blend(document, partial / "scene.blend", folder.name, args.output)
        verify_outputs(partial, objects)
        timings = {"seconds": round(time.perf_counter() - start, 2), "frames": document.num_frames}
        files = {p.name: p.stat().st_size for p in sorted(partial.iterdir())}
        marker = {**entry_record(entry, args), "files": files, **timings}
        write_atomic(partial / MARKER, json.dumps(marker, indent=2))
        with signals.deferred():
            commit(partial, folder)
    except BaseException:
        bars.close()
        with signals.deferred():  # a signal now waits until the partial folder is gone
            try:
                clear(partial)
            except OSError:
                pass
        raise
    return timings


def commit(partial: Path, folder: Path) -> None:
    """Rename the verified ``partial`` folder to ``folder``; whatever was at ``folder`` (an older
    run, a link, a file) is moved aside first and removed after, never followed."""
    if partial.is_symlink() or not partial.is_dir():
        raise PromptFailed(f"{partial} was replaced while the prompt ran; is another batch writing here?")
    old = folder.with_name(f".{folder.name}.old")
    clear(old)
    if os.path.lexists(folder):
        os.rename(folder, old)
    try:
        os.rename(partial, folder)
    except BaseException:
        if os.path.lexists(old) and not os.path.lexists(folder):
            os.rename(old, folder)
        raise
    try:
        clear(old)  # the prompt is done now: what cannot be removed is tried again by the next run
    except OSError:
        pass
    fsync_folder(folder.parent)


def fsync_folder(folder: Path) -> None:
    """Flush a folder's entries (the renames) to disk, where the system allows it."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def entry_record(entry: PromptEntry, args: argparse.Namespace) -> dict:
    """What identifies a prompt's result, in done.json and checked by ``--resume``."""
    return {
        "prompt": entry.prompt,
        "motion": motion_of(entry, args),
        "seed": entry.seed,
        "mesh": str(Path(args.mesh).resolve()) if args.mesh else "",
        **({"document": str(Path(args.document).resolve())} if args.document else {}),
        **({"init": str(Path(args.init).resolve()), "locked": args.start["locked"]} if args.init else {}),
    }


def completion(folder: Path, entry: PromptEntry, args: argparse.Namespace) -> str | None:
    """None when ``folder`` holds this entry's complete result (``--resume`` skips it), else why
    not: its ``done.json`` missing, unreadable or for another entry, or a file it lists missing or
    of another size. A link is never trusted."""
    if folder.is_symlink() or not folder.is_dir():
        return "it is a link, not a folder" if folder.is_symlink() else "no folder"
    try:
        marker = parse_json((folder / MARKER).read_bytes(), f"Its {MARKER}")
    except FileNotFoundError:
        return f"no {MARKER}: it was not finished"
    except (OSError, Doodle4DError) as exc:
        return one_line(exc)
    files = marker.get("files") if isinstance(marker, dict) else None
    if (
        not isinstance(files, dict)
        or not {"sketch.json", "scene.blend"} <= set(files)
        or any("/" in name or name.startswith(".") or not isinstance(n, int) for name, n in files.items())
    ):
        return f"its {MARKER} is not one this batch writes"
    for key, value in entry_record(entry, args).items():
        if marker.get(key) != value:
            found, wanted = short(json.dumps(marker.get(key))), short(json.dumps(value))
            return f"its {MARKER} is for {key} {found}, not {wanted}"
    for name, size in files.items():
        path = folder / str(name)
        if path.is_symlink() or not path.is_file():
            return f"{name} is missing"
        if path.stat().st_size != size:
            return f"{name} has {path.stat().st_size} bytes, not the {size} written"
    return None


# ---------------------------------------------------------------------------------- .blend file
@contextmanager
def quiet_stdout():
    """File descriptor 1 sent to the null device (Blender prints ``Info: Saved as ...`` there)."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):
        yield
        return
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def save_blend(document, path: Path, name: str, output: str) -> list[str]:
    """scene.blend: the sketch as a Curve and/or Grease Pencil object with its motion baked.
    Returns the names of the objects saved. Blender reports no error when the disk fills (it
    saves a truncated file), so the file is read back and checked: :class:`PromptFailed`."""
    import bpy

    from .core.config.recorded import stroke_radius
    from .operators import objects

    with quiet_stdout():
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        scene.render.fps = SCENE_FPS
        step = max(1, round(SCENE_FPS / document.fps))
        made = objects.build_sketch_objects(
            name,
            document.control_points,
            document.to_json(),
            output=output,
            frames=document.frames,
            start_frame=1,
            frame_step=step,
            depth_colours=True,
            pencil_name=f"{name} (pencil)",
            select=False,
            radius=stroke_radius(document.settings),
        )
        names = [obj.name for obj in made]
        partial = path.with_name(path.stem + ".partial.blend")
        try:  # copy: the file saved does not become Blender's current file (which it cannot reopen)
            bpy.ops.wm.save_as_mainfile(filepath=str(partial), check_existing=False, compress=True, copy=True)
        except RuntimeError as exc:  # Blender's report, e.g. "Cannot open file ... for writing"
            raise PromptFailed(f"scene.blend cannot be saved: {one_line(exc, 300)}") from exc
        defect = blend_defect(partial, names)
        if defect is None:
            save_alembic(document, path.with_name("scene.abc"), step, [o for o in made if o.type == "CURVE"])
    if defect is not None:
        free = shutil.disk_usage(path.parent).free
        raise PromptFailed(
            f"scene.blend was not written whole ({defect}; {free:,} bytes are free on its disk: is it full?)"
        )
    partial.replace(path)
    return names


def save_alembic(document, path: Path, step: int, curves: list) -> None:
    """scene.abc, through Blender's own Alembic exporter: the sketch's Curve with its motion (every
    frame of the scene from 1 to the last key), for tools that take curves as Alembic. Only the
    Curve (the Grease Pencil object is the same strokes again, as polylines), re-keyed with no key
    reduction once scene.blend is saved, so the file holds the frames themselves."""
    import bpy

    from .operators import objects, rig

    if not curves:
        return
    if document.frames is not None:  # keyed exactly (no key reduction): Alembic gets the frames as they are
        for curve in curves:
            objects.bake_curve_frames(
                curve,
                document.frames,
                start_frame=1,
                frame_step=step,
                rest=document.control_points,
                key_tolerance=0.0,
                loop=rig.motion_loops(document.settings),
            )
    for obj in bpy.context.scene.objects:
        obj.select_set(obj in curves)
    last = 1 + (max(document.num_frames, 1) - 1) * step
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, last
    with atomic_path(path) as tmp:
        try:
            bpy.ops.wm.alembic_export(filepath=str(tmp), start=1, end=last, selected=False)
        except RuntimeError as exc:
            raise PromptFailed(f"scene.abc cannot be written: {one_line(exc, 300)}") from exc
        if tmp.stat().st_size == 0:
            raise PromptFailed("scene.abc was written empty; is the disk full?")


ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
SEEK_TABLE_MAGIC = 0x184D2A5E  # zstd's seekable format: the skippable frame that ends the file
SEEKABLE_MAGIC = 0x8F92EAB1


def blend_defect(path: Path, objects: list[str]) -> str | None:
    """Why the .blend at ``path`` is not the whole file Blender meant to write, or None. A
    compressed .blend (zstd's seekable format) must end with its seek table and be exactly as long
    as the frames it lists; an uncompressed one must end with its ENDB block; then Blender must
    read it back and find ``objects`` in it. (A truncated file fails the first check, and all but
    its last bytes also fail ``bpy.data.libraries.load``.)"""
    import bpy

    try:
        size = path.stat().st_size
        with open(path, "rb") as handle:
            head = handle.read(16)
            if head.startswith(ZSTD_MAGIC):
                defect = seek_table_defect(handle, size)
            elif head.startswith(b"BLENDER"):
                handle.seek(max(0, size - 64))
                defect = None if b"ENDB" in handle.read() else "it does not end with its ENDB block"
            else:
                defect = f"it is {size} bytes without a .blend header"
    except OSError as exc:
        return f"it cannot be read back: {exc.strerror or exc}"
    if defect is not None:
        return defect
    try:
        with bpy.data.libraries.load(str(path)) as (source, _):
            found = set(source.objects)
    except (OSError, RuntimeError) as exc:
        return f"Blender cannot read it back: {one_line(exc, 200)}"
    missing = [name for name in objects if name not in found]
    return f"it lacks the object {missing[0]!r}" if missing else None


def seek_table_defect(handle, size: int) -> str | None:
    """Check a zstd seekable file's footer and seek table against its size."""
    if size < 4 + 17:
        return f"it is only {size} bytes"
    handle.seek(size - 9)
    footer = handle.read(9)
    frames, descriptor = int.from_bytes(footer[:4], "little"), footer[4]
    if int.from_bytes(footer[5:], "little") != SEEKABLE_MAGIC:
        return f"its {size} bytes end before the file's seek table"
    entry = 12 if descriptor & 0x80 else 8
    table = 8 + frames * entry + 9
    if table > size:
        return "its seek table is cut short"
    handle.seek(size - table)
    header = handle.read(8)
    if (
        int.from_bytes(header[:4], "little") != SEEK_TABLE_MAGIC
        or int.from_bytes(header[4:], "little") != table - 8
    ):
        return "its seek table is damaged"
    entries = handle.read(frames * entry)
    offsets, total = [], 0
    for i in range(frames):
        offsets.append(total)
        total += int.from_bytes(entries[i * entry : i * entry + 4], "little")
    if total + table != size:
        return f"it is {size} bytes, not the {total + table} its seek table lists"
    for offset in offsets:
        handle.seek(offset)
        if handle.read(4) != ZSTD_MAGIC:
            return "a compressed frame is damaged"
    return None


def verify_outputs(folder: Path, objects: list[str]) -> None:
    """The files of a prompt, read back before it counts as done: sketch.json parses and holds the
    strokes, no file is empty, the .blend was checked by :func:`save_blend`."""
    for name in ("sketch.json", "views.png", "scene.blend"):
        if not (folder / name).is_file():
            raise PromptFailed(f"{name} was not written")
    for path in folder.iterdir():
        if path.is_symlink() or not path.is_file():
            raise PromptFailed(f"{path.name} in the prompt's folder is not a plain file")
        if path.stat().st_size == 0:
            raise PromptFailed(f"{path.name} was written empty; is the disk full?")
    try:
        document = parse_json((folder / "sketch.json").read_bytes(), "The sketch.json just written")
    except Doodle4DError as exc:
        raise PromptFailed(str(exc)) from exc
    if not isinstance(document, dict) or "control_points" not in document:
        raise PromptFailed("The sketch.json just written holds no strokes.")
    if not objects:
        raise PromptFailed("scene.blend holds no sketch object.")


def find_backend(args: argparse.Namespace) -> str | None:
    """None: run in this process (it has torch). Else the Python that runs the worker."""
    import importlib.util

    if args.backend_python:
        return args.backend_python
    if importlib.util.find_spec("torch") is not None:
        return None
    if os.environ.get("DOODLE4D_BACKEND_PYTHON"):
        return os.environ["DOODLE4D_BACKEND_PYTHON"]
    raise Refused(
        "torch is not importable in this Python (a stock Blender has none); pass "
        "--backend-python /path/to/python-with-torch (or set DOODLE4D_BACKEND_PYTHON), or run the batch "
        "with the project's Python: .venv/bin/python doodle4d_addon/batch.py ..."
    )


def ray_backend(args: argparse.Namespace) -> str | None:
    """For --ray: None when this Python has ray, else the backend Python that drives the cluster."""
    try:
        return cluster.driver_python(args)
    except Doodle4DError as exc:
        raise Refused(str(exc).rstrip(".")) from exc


# -------------------------------------------------------------------------------------- estimate
def print_estimate(args: argparse.Namespace, entries: list[PromptEntry]) -> None:
    """Each stage's expected time and peak memory per prompt (core.estimate: the benchmarks'
    table, no torch), and a one-sentence warning when this machine's device has less memory free.
    The prompts share every setting, so the first one stands for all. Like the progress lines,
    these are not ``batch.py:`` lines (those report what happened)."""
    from .core.config.estimate import available_memory, estimate, resolve_device
    from .core.config.fields import from_dict
    from .core.config.requests import AnimateRequest, GenerateRequest

    generate, animate = requests(entries[0], args)
    runs = [] if args.document is not None else [from_dict(GenerateRequest, generate)]
    runs += [] if animate is None else [from_dict(AnimateRequest, animate)]
    device = resolve_device(args.device)
    free = available_memory(device)
    total = 0.0
    for request in runs:
        found = estimate(request, device=device, device_memory=free)
        if found is None:  # a mesh alone: no model
            continue
        print(f"Estimate per prompt, {found.summary()}", file=sys.stderr)
        if found.warning:
            print(f"Warning: {found.warning}", file=sys.stderr)
        total += found.total_seconds or 0.0
    if total and len(entries) > 1:
        print(
            f"Estimate: about {format_duration(total * len(entries))} for {len(entries)} prompts",
            file=sys.stderr,
        )


# -------------------------------------------------------------------------------------- failures
def failure_message(exc: BaseException, folder: Path, entry: PromptEntry, log: Path) -> str:
    """The one line a failed prompt gets. The project's own errors are their message; any other
    exception also appends its traceback to ``log`` (OUT/errors.log), and the line says so."""
    if isinstance(exc, (PromptFailed, Doodle4DError)):
        return one_line(exc)
    if isinstance(exc, OSError) and exc.strerror:
        where = f" ({exc.filename})" if exc.filename else ""
        message = f"{type(exc).__name__}: {exc.strerror}{where}"
    else:
        message = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    text = "".join(traceback.format_exception(exc))
    stamp = time.strftime("%Y-%m-%d %H:%M:%S")
    try:
        with open(log, "a", encoding="utf-8") as handle:
            handle.write(f"--- {stamp} {folder.name} (prompt {entry.prompt!r}, seed {entry.seed})\n{text}\n")
    except OSError as log_exc:
        return one_line(f"{message} (its traceback could not be written to {log}: {log_exc.strerror})")
    return one_line(f"{message} (traceback in {log})")


# ------------------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]
    signals = Signals()
    signals.install()
    try:
        args = parse_args(argv)  # argparse: usage line, one error line, SystemExit(2)
        try:
            entries = read_entries(args)
            backend = find_backend(args) if args.ray is None else ray_backend(args)
            made = prepare_out(args.out)
        except Refused as exc:
            print(f"batch.py: error: {exc}", file=sys.stderr)
            return EXIT_REFUSED
        except KeyboardInterrupt as exc:
            signum = getattr(exc, "signum", signal.SIGINT)
            print(
                f"batch.py: interrupted by {signal.Signals(signum).name} before any prompt ran",
                file=sys.stderr,
            )
            return 128 + signum
        print_estimate(args, entries)  # before any weights load
        if args.ray is not None:  # the prompts as Ray tasks; OUT/ written with this module's helpers
            return cluster.run_batch(sys.modules[__name__], args, entries, backend, signals, made)
        return run_batch(args, entries, backend, signals, made)
    finally:
        signals.restore()


def run_batch(
    args: argparse.Namespace, entries: list[PromptEntry], backend: str | None, signals: Signals, made: list
) -> int:
    from .core.models.hub import quiet_model_libraries

    summary: dict = {"settings": {k: str(v) for k, v in vars(args).items()}, "prompts": []}
    failures = 0
    log = args.out / ERRORS_LOG
    try:
        quiet_model_libraries()
        for entry, name in zip(entries, folder_names(entries, args), strict=True):
            signals.check()  # a signal that came while a prompt's folder was renamed or removed
            folder = args.out / name
            record = {"prompt": entry.prompt, "motion": entry.motion, "seed": entry.seed, "folder": name}
            if args.resume:
                why = completion(folder, entry, args)
                if why is None:
                    print(f"batch.py: {name}: already done, skipped (--resume)", file=sys.stderr)
                    summary["prompts"].append({**record, "status": "skipped"})
                    continue
                if os.path.lexists(folder):
                    print(f"batch.py: {name}: not done ({why}); running it again", file=sys.stderr)
            try:
                timings = run_one(entry, args, folder, backend, signals)
            except KeyboardInterrupt:
                raise
            except Exception as exc:  # noqa: BLE001  (any failure is this prompt's one line)
                failures += 1
                message = failure_message(exc, folder, entry, log)
                print(f"batch.py: {name}: {message}", file=sys.stderr)
                summary["prompts"].append({**record, "status": "failed", "error": message})
                continue
            summary["prompts"].append({**record, "status": "done", **timings})
            print(f"batch.py: {name}: wrote {folder} ({json.dumps(timings)})", file=sys.stderr)
        signals.check()
    except KeyboardInterrupt as exc:
        signum = getattr(exc, "signum", signal.SIGINT)
        summary["interrupted"] = signal.Signals(signum).name
        finished = len(summary["prompts"])
        print(
            f"batch.py: interrupted by {signal.Signals(signum).name} after {finished} of {len(entries)} "
            "prompts; rerun with --resume to finish",
            file=sys.stderr,
        )
        write_summary(args.out, summary, made)
        return 128 + signum
    if not write_summary(args.out, summary, made):
        return 1
    return 1 if failures else 0


def write_summary(out: Path, summary: dict, made: list) -> bool:
    """OUT/summary.json, when any prompt is done or skipped (else nothing is written and the
    folders the batch made are removed again). False, with one line, if it cannot be written."""
    if not any(p["status"] != "failed" for p in summary["prompts"]):
        remove_made(made)
        return True
    try:
        write_atomic(out / "summary.json", json.dumps(summary, indent=2))
    except OSError as exc:
        print(f"batch.py: error: cannot write {out / 'summary.json'}: {exc.strerror or exc}", file=sys.stderr)
        return False
    return True


if __name__ == "__main__":
    sys.exit(main())
