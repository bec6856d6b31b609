"""What the batch runs: its prompts (entries), their folders and requests, and the record that
says a folder holds an entry's complete result (``done.json``, checked by ``--resume``).

Standard library only at import, as the whole batch's command line is."""

from __future__ import annotations

import argparse
import codecs
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..core.config.limits import MAX_SEED
from ..core.config.requests import OPTIONS
from ..core.errors import Doodle4DError
from ..core.files import parse_json, slug
from .fingerprint import changes, file_hash, fingerprint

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


@dataclass
class Source:
    """What every prompt starts from: nothing (random strokes), the strokes of ``--init`` (and those
    ``--lock`` keeps), or the document ``--document`` animates again."""

    static: Any = None  # core.document.sketch.SketchDocument, for --document
    start: dict | None = None  # {"init_points": ..., "locked": [...]}, for --init


@dataclass
class Plan:
    """The batch, checked whole before anything runs: the parsed flags, the prompts, what they
    start from, the Python that runs them (None: this one) and the folders made for ``--out``."""

    args: argparse.Namespace
    entries: list[PromptEntry]
    source: Source = field(default_factory=Source)
    backend: str | None = None
    made: list[Path] = field(default_factory=list)

    @property
    def out(self) -> Path:
        return self.args.out

    def folders(self) -> list[tuple[PromptEntry, str, Path]]:
        """Each entry with its folder's name and path under ``--out``."""
        names = folder_names(self.entries, self.args)
        return [(entry, name, self.out / name) for entry, name in zip(self.entries, names, strict=True)]

    def settings(self) -> dict[str, str]:
        """summary.json's "settings": every flag, then what the prompts start from, and which toy
        priors ran (core.models.toy: their shipped folders)."""
        from ..core.config import toy_settings
        from ..core.models import toy

        values = {key: value for key, value in vars(self.args).items() if key != "given_options"}
        kinds = [kind for kind in toy_settings.KINDS if toy_settings.is_toy(values.get(f"{kind}_model"))]
        if kinds:
            values["toy_priors"] = "; ".join(f"{kind}: {toy.folder(kind)}" for kind in kinds)
        if self.source.static is not None:
            values["static"] = self.source.static
        if self.source.start is not None:
            values["start"] = self.source.start
        return {key: str(value) for key, value in values.items()}


class Refused(Exception):
    """Input refused before anything ran: ``main`` prints ``doodle4d.batch: error: <message>``, exits 2."""


class PromptFailed(Exception):
    """A prompt failed with a message for the user (the batch reports it and goes on)."""


def short(text: object, limit: int = 60) -> str:
    text = str(text)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def one_line(text: object, limit: int = 1000) -> str:
    """``text`` as one line of at most ``limit`` characters (messages can hold newlines)."""
    return short(" ".join(str(text).split()), limit)


# -------------------------------------------------------------------------------- prompts file
def read_source(args: argparse.Namespace) -> Source:
    """What the prompts start from (:class:`Source`), read and checked: :class:`Refused` with why."""
    if args.document is not None:
        from ..core.document.sketch import SketchDocument

        try:
            return Source(static=SketchDocument.load(args.document))
        except Doodle4DError as exc:
            raise Refused(str(exc).rstrip(".")) from exc
    if args.init is not None:
        return Source(start=start_of(args.init, args.lock, args.new_strokes))
    return Source()


def read_entries(args: argparse.Namespace, source: Source | None = None) -> list[PromptEntry]:
    """The batch's prompts; a prompts file is read and checked whole (every line, as its requests
    would be built) before anything runs, so a bad line refuses the file: :class:`Refused`."""
    if args.document is not None:
        return [document_entry(args, (source or read_source(args)).static)]
    if args.prompts_file is None:
        return [PromptEntry(args.prompt or "", args.motion, args.seed)]
    entries = [
        entry for number, line in prompt_lines(args.prompts_file) if (entry := line_entry(number, line, args))
    ]
    if not entries:
        raise Refused(f"the prompts file {args.prompts_file} holds no prompts")
    return entries


def document_entry(args: argparse.Namespace, static) -> PromptEntry:
    """The one entry of ``--document``: its prompt, and its motion prompt unless ``--motion``."""
    entry = PromptEntry(static.prompt, args.motion or static.motion_prompt, args.seed)
    if not motion_of(entry, args).strip():
        raise Refused(f"{args.document} has no prompt or motion prompt; say how it moves with --motion")
    try:
        requests(entry, args)
    except Doodle4DError as exc:
        raise Refused(str(exc).rstrip(".")) from exc
    return entry


def prompt_lines(name: Path) -> list[tuple[int, str]]:
    """The numbered lines of a prompts file that hold something (no blank line, no ``#`` comment),
    stripped and without a byte-order mark; :class:`Refused` when it cannot be read as text."""
    try:
        lines = decoded(name.read_bytes()).split("\n")  # JSON lines end at \n only, not at U+2028
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise Refused(f"cannot read the prompts file {name}: {reason}") from exc
    found = []
    for number, line in enumerate(lines, 1):
        line = line.lstrip(BOM).strip()  # a BOM inside: files joined with cat
        if line and not line.startswith("#"):
            found.append((number, line))
    return found


def line_entry(number: int, line: str, args: argparse.Namespace) -> PromptEntry:
    """The entry of line ``number`` of the prompts file, its requests checked as a run builds them."""
    where = f"Line {number} of {args.prompts_file}"
    if "\0" in line:
        raise Refused(
            f"{where} holds a NUL character (UTF-16 without its byte-order mark?): save the file as UTF-8."
        )
    try:
        entry = entry_of(line, where, args)
        requests(entry, args)  # its settings (a prompt too long, ...) refused now, not later
    except Doodle4DError as exc:
        message = str(exc)
        raise Refused(message if message.startswith(where) else f"{where}: {message}") from exc
    return entry


BOM = "\ufeff"
ENCODINGS = (  # by byte-order mark; UTF-32's LE mark starts with UTF-16's, so it comes first
    (codecs.BOM_UTF32_LE, "utf-32"),
    (codecs.BOM_UTF32_BE, "utf-32"),
    (codecs.BOM_UTF8, "utf-8-sig"),
    (codecs.BOM_UTF16_LE, "utf-16"),
    (codecs.BOM_UTF16_BE, "utf-16"),
)


def decoded(data: bytes) -> str:
    """A prompts file's text: UTF-8, or what its byte-order mark says (Notepad writes UTF-8 with
    one, and UTF-16 as "Unicode"); the mark itself is not text."""
    for mark, encoding in ENCODINGS:
        if data.startswith(mark):
            return data.decode(encoding)
    return data.decode("utf-8")


def start_of(path: Path, lock: str, add: int) -> dict:
    """The strokes ``--init`` starts from and those ``--lock`` keeps, as the worker's generate
    message carries them (``init_points``, ``locked``; ``add`` new strokes join locked ones);
    :class:`Refused` with why when the file or the lock is not right."""
    from ..core.config.limits import check_start
    from ..core.document.sketch import SketchDocument

    try:
        points = SketchDocument.load(path).control_points
        if lock.strip().lower() == "all":
            locked = list(range(len(points)))
        else:
            try:  # every part an index: "," or "0,,2" is a mistake, not "no lock"
                locked = [int(part) for part in lock.split(",")] if lock else []
            except ValueError:
                raise Doodle4DError(
                    f"--lock takes 'all' or stroke indices like 0,2,5, not {short(lock)!r}."
                ) from None
        locked = check_start(len(points), locked, add)
    except Doodle4DError as exc:
        raise Refused(str(exc).rstrip(".")) from exc
    return {"init_points": points.tolist(), "locked": locked}


def entry_of(line: str, where: str, args: argparse.Namespace) -> PromptEntry:
    """One line of a prompts file: plain text is the prompt; a ``{`` (or a ``[``: JSON, but not an
    entry) starts a JSON object with "prompt" (text; may be empty with --mesh), and optionally
    "motion" (text) and "seed" (an integer in [0, MAX_SEED]), nothing else."""
    if not line.startswith(("{", "[")):
        return PromptEntry(line, args.motion, args.seed)
    example = '{"prompt": "a horse", "motion": "a horse galloping", "seed": 3}'
    entry = parse_json(line, where)
    if not isinstance(entry, dict):
        raise Doodle4DError(
            f"{where} is not a prompt entry; write {example} (a prompt that starts with [ too)."
        )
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
    """The entry's requests (core.config.settings, built from the options as the panel builds them), as
    the worker protocol's plain dicts."""
    from ..core.config.fields import to_dict
    from ..core.config.requests import build_requests

    values = {option.name: getattr(args, option.name) for option in OPTIONS}
    values["seed"] = entry.seed
    motion = motion_of(entry, args)
    generate, animate = build_requests(
        values,
        prompt=entry.prompt,
        motion_prompt=motion,
        mesh=args.mesh,
        given=getattr(args, "given_options", None),
    )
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


def entry_record(entry: PromptEntry, plan: Plan) -> dict:
    """What identifies a prompt's result, in done.json and checked by ``--resume``: the entry, its
    input files, and the fingerprint of everything that decides the result (the inputs' contents,
    the resolved settings of both stages, the models: :mod:`.fingerprint`)."""
    args, start = plan.args, plan.source.start
    generate, animate = requests(entry, args)
    inputs = {name: Path(path) if path else None for name, path in
              (("init", args.init), ("document", args.document), ("mesh", args.mesh))}  # fmt: skip
    return {
        "prompt": entry.prompt,
        "motion": motion_of(entry, args),
        "seed": entry.seed,
        "mesh": str(Path(args.mesh).resolve()) if args.mesh else "",
        **({"document": str(Path(args.document).resolve())} if args.document else {}),
        **(
            {"init": str(Path(args.init).resolve()), "locked": start["locked"]}
            if args.init and start is not None
            else {}
        ),
        "fingerprint": fingerprint({"generate": generate, "animate": animate}, inputs),
    }


def kept_settings(folder: Path) -> dict | None:
    """The settings a kept result was made with (its done.json's fingerprint), for summary.json."""
    try:
        marker = parse_json((folder / MARKER).read_bytes(), f"Its {MARKER}")
        return marker["fingerprint"]["settings"]
    except (OSError, Doodle4DError, KeyError, TypeError):
        return None


def completion(folder: Path, entry: PromptEntry, plan: Plan) -> str | None:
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
    record = entry_record(entry, plan)
    for key, value in record.items():
        if key == "fingerprint":
            continue
        if marker.get(key) != value:
            found, wanted = short(json.dumps(marker.get(key))), short(json.dumps(value))
            return f"its {MARKER} is for {key} {found}, not {wanted}"
    hashes = marker.get("sha256")
    if not isinstance(hashes, dict) or set(hashes) != set(files):
        return f"its {MARKER} records no content hash of each file (an older batch made it)"
    for name, size in files.items():
        path = folder / str(name)
        if path.is_symlink() or not path.is_file():
            return f"{name} is missing"
        if path.stat().st_size != size:
            return f"{name} has {path.stat().st_size} bytes, not the {size} written"
        if file_hash(path) != hashes[name]:
            return f"{name} is not the file written (its content changed)"
    changed = changes(marker.get("fingerprint"), record["fingerprint"])
    if changed:
        return f"what decides it changed: {'; '.join(changed)}"
    return None
