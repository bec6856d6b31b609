"""The batch's command line: its flags (every option's default, help and bounds from
core.config.requests.OPTIONS), the rules across flags, and the plan they make (:class:`.plan.Plan`),
checked whole before anything runs; then the driver runs it."""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import signal
import sys
from pathlib import Path

from ..core.config.estimate import format_duration  # standard library only
from ..core.config.requests import OPTION, OPTIONS, Option, default_of, field_of
from ..core.errors import Doodle4DError
from . import cluster  # the Ray flags (ray itself is imported only where a batch runs on it)
from .blend import path_problem
from .driver import Signals, run_batch, run_ray
from .inputs import overwritten_input, overwritten_model
from .lock import FolderBusy, FolderLock, NoteBlocked
from .outputs import prepare_out, remove_made
from .plan import (
    EXIT_REFUSED,
    Plan,
    PromptEntry,
    Refused,
    folder_names,
    read_entries,
    read_source,
    requests,
    short,
)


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
    """``--flag`` for one of core.config.requests.OPTIONS: its default, help and choices from there."""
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
    """The flag a core.config.settings refusal is about (it names the setting by its dotted path)."""
    paths = {path: o.cli for o in OPTIONS for path in o.paths} | OTHER_FLAGS
    for path in sorted(paths, key=len, reverse=True):
        if f"setting {path} " in message or f"setting {path}." in message:
            return paths[path]
    return None


def given_options(parser: argparse.ArgumentParser, argv: list[str]) -> frozenset[str]:
    """The options of OPTIONS that ``argv`` sets (a flag given with its default value counts):
    the toy priors' defaults (core.config.toy_settings) fill only the others."""
    unset = object()
    parser.set_defaults(**{option.name: unset for option in OPTIONS})
    try:
        again = parser.parse_args(argv)
    finally:
        parser.set_defaults(**{option.name: option.default for option in OPTIONS})
    return frozenset(option.name for option in OPTIONS if getattr(again, option.name) is not unset)


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="doodle4d.batch", description="4-Doodle headless batch: prompts → 4D sketches."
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
        "--resume",
        action="store_true",
        help="skip prompts whose folder holds a done.json with the same fingerprint (inputs' contents, "
        "settings, models); redo the others, saying what changed",
    )
    parser.add_argument(
        "--wait",
        type=_seconds,
        default=0.0,
        metavar="SECONDS",
        help="wait up to SECONDS for another batch that holds --out to finish (default: 0, refuse at once)",
    )
    parser.add_argument("--backend-python", default="", help="a Python with torch, when this one has none")
    cluster.add_arguments(parser)
    args = parser.parse_args(argv)
    args.given_options = given_options(parser, argv)
    cluster.check_arguments(parser, args)
    if args.lock and args.init is None:
        parser.error("--lock names strokes of the --init sketch; give --init sketch.json")
    if "new_strokes" in args.given_options and not args.lock:  # it would be dropped without a word
        parser.error("--add adds new strokes beside the locked ones; give --init sketch.json and --lock too")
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
    for option in OPTIONS:  # the bounds of core.config.settings, named by the flag
        value, low, high = getattr(args, option.name), option.meta.get("min"), option.meta.get("max")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        if low is not None and value < low:
            parser.error(f"{option.cli} must be at least {low}, not {short(value)}")
        if high is not None and value > high:
            parser.error(f"{option.cli} must be at most {high}, not {short(value)}")
    try:  # every other check of the requests (core.config.settings), as a prompt would meet it
        requests(PromptEntry(args.prompt or "", args.motion, args.seed), args)
    except Doodle4DError as exc:
        flag = flag_of(str(exc))
        parser.error(f"{flag}: {exc}" if flag else str(exc))
    return args


# ---------------------------------------------------------------------------------- the backend
def backend_python(args: argparse.Namespace, module: str, refusal: str) -> str | None:
    """None: this Python runs the batch (it can import ``module``: torch, or ray for --ray). Else
    the backend Python that does: ``--backend-python``, then ``$DOODLE4D_BACKEND_PYTHON``;
    :class:`Refused` with ``refusal`` when neither is given."""
    if args.backend_python:
        return args.backend_python
    if importlib.util.find_spec(module) is not None:
        return None
    if os.environ.get("DOODLE4D_BACKEND_PYTHON"):
        return os.environ["DOODLE4D_BACKEND_PYTHON"]
    raise Refused(refusal)


NO_TORCH = (
    "torch is not importable in this Python (a stock Blender has none); pass "
    "--backend-python /path/to/python-with-torch (or set DOODLE4D_BACKEND_PYTHON), or run the batch "
    "with the project's Python: .venv/bin/python -m doodle4d.batch ..."
)
NO_RAY = (
    "ray is not importable in this Python (a stock Blender has none): pass --backend-python "
    "/path/to/python-with-ray (or set DOODLE4D_BACKEND_PYTHON), or install the cluster extra "
    "(pip install -e '.[cluster]')"
)


def find_backend(args: argparse.Namespace) -> str | None:
    """The Python that runs the prompts (None: this one): torch for a local batch; for --ray, ray
    (the backend then drives the cluster through the relay)."""
    if args.ray is None:
        return backend_python(args, "torch", NO_TORCH)
    return backend_python(args, "ray", NO_RAY)


# -------------------------------------------------------------------------------------- estimate
def print_estimate(args: argparse.Namespace, entries: list[PromptEntry]) -> None:
    """Each stage's expected time and peak memory per prompt (core.config.estimate: the benchmarks'
    table, no torch), and a one-sentence warning when this machine's device has less memory free.
    The prompts share every setting, so the first one stands for all. Like the progress lines,
    these are not ``doodle4d.batch:`` lines (those report what happened)."""
    from ..core.config.estimate import available_memory, device_name, estimate
    from ..core.config.fields import from_dict
    from ..core.config.requests import AnimateRequest, GenerateRequest

    generate, animate = requests(entries[0], args)
    say_toy(args, generate, animate)
    runs: list[GenerateRequest | AnimateRequest] = []
    runs += [] if args.document is not None else [from_dict(GenerateRequest, generate)]
    runs += [] if animate is None else [from_dict(AnimateRequest, animate)]
    device = device_name(args.device)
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


def say_toy(args: argparse.Namespace, generate: dict, animate: dict | None) -> None:
    """One ``doodle4d.batch:`` line when a toy prior runs: what it knows and what it set (core.models.toy)."""
    from ..core.config import toy_settings
    from ..core.models import toy

    stage1 = args.document is None and bool(generate["prompt"].strip())  # a mesh alone loads no model
    models = {"image_model": args.image_model if stage1 else ""}
    models["video_model"] = args.video_model if animate else ""
    if not any(toy_settings.is_toy(ref) for ref in models.values()):
        return
    applied = [*(generate["toy_defaults"] if stage1 else []), *(animate or {}).get("toy_defaults", [])]
    pairs = [tuple(item.split("=", 1)) for item in applied]
    print(f"doodle4d.batch: {toy.announcement(models, pairs)}", file=sys.stderr)


# ------------------------------------------------------------------------------------------ main
MAX_WAIT_SECONDS = 7 * 24 * 3600  # a week: longer is a mistake, not a wait


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of seconds, not {text!r}") from None
    if not 0 <= value <= MAX_WAIT_SECONDS:
        raise argparse.ArgumentTypeError(f"must be 0 to {MAX_WAIT_SECONDS:g} seconds, not {text}")
    return value


MODEL_OPTIONS = ("image_model", "video_model", "tiny_encoder_model")  # a local folder or file is an input


def plan_of(args: argparse.Namespace) -> Plan:
    """The batch the flags ask for, checked whole: its prompts, what they start from, the Python
    that runs them, ``--out`` made and written to; :class:`Refused` with why not."""
    source = read_source(args)
    entries = read_entries(args, source)
    backend = find_backend(args)
    inputs = {"init": args.init, "document": args.document, "mesh": args.mesh}
    inputs["prompts-file"] = args.prompts_file
    models = {OPTION[name].cli[2:]: getattr(args, name) for name in MODEL_OPTIONS}
    folders = folder_names(entries, args)
    problem = overwritten_input(inputs, args.out, folders) or overwritten_model(models, args.out, folders)
    problem = problem or path_problem(args.out, folders)
    if problem:
        raise Refused(problem)
    return Plan(args, entries, source, backend, prepare_out(args.out))


def interrupted_before(exc: KeyboardInterrupt) -> int:
    """SIGINT or SIGTERM before any prompt ran (while the plan was checked, or while ``--wait``
    waited for the folder): one line, and 130 or 143."""
    signum = getattr(exc, "signum", signal.SIGINT)
    print(
        f"doodle4d.batch: interrupted by {signal.Signals(signum).name} before any prompt ran", file=sys.stderr
    )
    return 128 + signum


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]
    signals = Signals()
    signals.install()
    try:
        args = parse_args(argv)  # argparse: usage line, one error line, SystemExit(2)
        try:
            plan = plan_of(args)
        except Refused as exc:
            print(f"doodle4d.batch: error: {exc}", file=sys.stderr)
            return EXIT_REFUSED
        except KeyboardInterrupt as exc:
            return interrupted_before(exc)
        try:
            lock = FolderLock(plan.out, wait=args.wait)
            lock.acquire()  # for the whole batch: nothing another batch writes here can mix with ours
        except (FolderBusy, NoteBlocked) as exc:
            print(f"doodle4d.batch: error: {exc}", file=sys.stderr)
            remove_made(plan.made)
            return EXIT_REFUSED
        except KeyboardInterrupt as exc:  # a signal while --wait waits for the folder
            remove_made(plan.made)
            return interrupted_before(exc)
        try:
            print_estimate(args, plan.entries)  # before any weights load
            return (run_batch if args.ray is None else run_ray)(plan, signals)
        finally:
            lock.release()
    finally:
        signals.restore()
