"""The worker's messages, one typed dataclass per kind: what the add-on, the batch and the Ray
relay send and read, as JSON lines (one object a line, its kind under ``"type"``).

Standard library only (Blender's own Python imports it). :func:`encode` writes one line,
:func:`decode` reads one back, checking every field and refusing an unknown kind, a missing
field or one of the wrong type in one sentence (:class:`Doodle4DError`). The wire format is that
of the bare dicts these classes replaced: the same keys and values, an optional field left out
while it is None where the dicts left it out.

Two conversations share the format, each with its own kinds (:data:`REQUESTS` / :data:`EVENTS`
for the worker, ``python -m doodle4d.core.worker``; :data:`RELAY_REQUESTS` / :data:`RELAY_EVENTS`
for the batch's Ray relay, ``python -m doodle4d.batch.relay``). A message is read by its typed
attributes (``message.iteration``, ``message.kind``); its dict is only the wire's
(:meth:`Message.wire` writes it, :func:`from_wire` reads it back).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar

from ..config.fields import shown
from ..config.stages import Stage
from ..errors import Doodle4DError
from ..files import parse_json


def _absent() -> Any:
    """A field that may be missing on the wire, and is left out of it while None."""
    return field(default=None, metadata={"absent": True})


class Message:
    """One protocol message; ``kind`` is its ``"type"`` on the wire. Read it by its attributes; two
    messages are equal when they are of one class with equal fields (the dataclasses' equality)."""

    kind: ClassVar[str]
    # What @dataclass gives every message class; declared so a type checker reads a Message as one.
    __dataclass_fields__: ClassVar[dict[str, dataclasses.Field[Any]]]

    def wire(self) -> dict[str, Any]:
        """The message as its JSON object, for the wire only (:func:`encode`; :func:`from_wire` is
        the way back): ``type`` first, then the fields, an absent one left out."""
        out: dict[str, Any] = {"type": self.kind}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is not None or not f.metadata.get("absent"):
                out[f.name] = value
        return out


# ------------------------------------------------------------------------- the worker's requests
@dataclass
class Probe(Message):
    """Ask the backend what it has (no job runs); answered by :class:`ProbeInfo`."""

    kind: ClassVar[str] = "probe"
    keep_alive: bool | None = _absent()
    """True: a worker started ahead of its job (Sketch Selected Mesh's, when the Mesh panel opens):
    after the answer it imports what a job runs and waits for the job's request line."""


@dataclass
class Generate(Message):
    """Stage I: a new sketch, from random strokes, the artist's strokes or a mesh."""

    kind: ClassVar[str] = "generate"
    request: dict[str, Any]
    """A ``GenerateRequest`` as its dict (``core.config.fields.to_dict``), checked by the worker."""
    checkpoint: str | None = _absent()
    """A file to resume from and save to, or None."""
    init_points: list[Any] | None = _absent()
    """The artist's strokes to start from, (N, 4, 3) as nested lists (*Refine*), or None."""
    locked: list[Any] | None = _absent()
    """Indices of ``init_points`` kept exactly as given while new strokes are added (*Complete*)."""
    mesh: dict[str, Any] | None = _absent()
    """Geometry to sketch instead of the request's mesh file: ``{"name", "vertices", "faces"}`` in
    world space, Blender's axes (Sketch Selected Mesh); the sketch comes back in those coordinates."""
    keep_alive: bool | None = _absent()
    """True: after its answer the worker waits for the next request line instead of exiting (EOF
    ends it), so what it keeps in memory (a mesh's lines, :mod:`core.mesh.cache`) serves the next."""


@dataclass
class Animate(Message):
    """Stage II: motion for an existing sketch."""

    kind: ClassVar[str] = "animate"
    document: Any
    """The static sketch as ``SketchDocument.to_dict()`` (checked by ``SketchDocument.from_dict``)."""
    request: dict[str, Any]
    """An ``AnimateRequest`` as its dict."""
    checkpoint: str | None = _absent()
    """A file to resume from and save to, or None."""
    outputs: str | None = _absent()
    """A folder to write the batch's files into (SVG, GIFs, ...), or None."""
    keep_alive: bool | None = _absent()
    """True: after its answer the worker waits for the next request line instead of exiting (EOF
    ends it), so what it keeps in memory (a mesh's lines, :mod:`core.mesh.cache`) serves the next."""


@dataclass
class Pipeline(Message):
    """Stage I, then (with ``animate``) Stage II, as one job: the batch's prompt."""

    kind: ClassVar[str] = "pipeline"
    generate: dict[str, Any]
    """A ``GenerateRequest`` as its dict."""
    animate: dict[str, Any] | None = None
    """An ``AnimateRequest`` as its dict, or None (written as null) for a static sketch."""
    outputs: str | None = _absent()
    """A folder to write the batch's files into, or None."""
    mesh: dict[str, Any] | None = _absent()
    """Geometry to sketch, as in :class:`Generate`."""
    init_points: list[Any] | None = _absent()
    """Strokes to start from, as in :class:`Generate`."""
    locked: list[Any] | None = _absent()
    """Indices of ``init_points`` kept as given, as in :class:`Generate`."""
    keep_alive: bool | None = _absent()
    """True: after its answer the worker waits for the next request line instead of exiting (EOF
    ends it), so what it keeps in memory (a mesh's lines, :mod:`core.mesh.cache`) serves the next."""


@dataclass
class Export(Message):
    """Write a document as a .glb, .usd, .usda or .usdc file (no torch); answered by :class:`Exported`."""

    kind: ClassVar[str] = "export"
    document: Any
    """The sketch as ``SketchDocument.to_dict()``."""
    path: str
    """The file to write; its suffix is its format."""


@dataclass
class Download(Message):
    """Fetch models into the models folder (no torch loaded); answered by :class:`Downloaded`."""

    kind: ClassVar[str] = "download"
    models: list[str] = field(default_factory=list)
    """Hub ids, local folders or files, fetched in this order."""


@dataclass
class Cancel(Message):
    """Stop after the current iteration; the worker still sends its :class:`Result`."""

    kind: ClassVar[str] = "cancel"


# --------------------------------------------------------------------------- the worker's events
@dataclass
class Ready(Message):
    """Torch is imported and the job starts."""

    kind: ClassVar[str] = "ready"
    torch: str
    """The backend's torch version."""
    device: str | None = _absent()
    """The device the job runs on, where the worker says it."""


@dataclass
class Progress(Message):
    """One step of a stage: an iteration of Stage I or II, or a model of a download."""

    kind: ClassVar[str] = "progress"
    stage: str
    """What is counted (:class:`Stage`'s values: ``stage1``, ``stage2``, ``download``)."""
    iteration: int
    """Iterations (models, for a download) done so far."""
    total: int
    """Iterations (models) in all; 0 while a job's model is fetched before it runs."""
    loss: float
    """The stage's loss at this iteration (0.0 for a download)."""
    terms: dict[str, Any] = field(default_factory=dict)
    """Each term of the loss by name (``sds``, ``geometric``, ...)."""
    control_points: list[Any] | None = None
    """Every few iterations and on the last one, the current control points for the live preview:
    (N, 4, 3), or (K, N, 4, 3) frames in Stage II; else None."""
    model: str | None = _absent()
    """Download: the model being fetched."""
    what: str | None = _absent()
    """Download before a job: which of its models it is ("Stable Diffusion", ...)."""
    status: str | None = _absent()
    """Download: ``local`` or ``cached`` when nothing had to be fetched."""
    bytes: int | None = _absent()
    """Download: bytes fetched so far, where the hub client reports them."""
    bytes_total: int | None = _absent()
    """Download: bytes to fetch in all."""
    files: int | None = _absent()
    """Download: files fetched so far."""
    files_total: int | None = _absent()
    """Download: files to fetch in all."""
    lines_cached: bool | None = _absent()
    """Stage I from a mesh's lines, at iteration 0 (the strokes on the lines, before the first
    iteration): whether the lines came from the worker's cache, their extraction skipped."""


@dataclass
class Result(Message):
    """The job's sketch: the last message of a generate, animate or pipeline job that succeeded."""

    kind: ClassVar[str] = "result"
    document: dict[str, Any]
    """The sketch as ``SketchDocument.to_dict()``."""
    cancelled: bool
    """Whether the job was cancelled (the document holds the sketch so far)."""


@dataclass
class Error(Message):
    """The job failed; the last message."""

    kind: ClassVar[str] = "error"
    message: str
    """One sentence for the user, saying what to do."""


@dataclass
class ProbeInfo(Message):
    """What the backend has: the answer to :class:`Probe`."""

    kind: ClassVar[str] = "probe"
    python: str
    """The backend's Python version."""
    torch: str
    """Its torch version."""
    cuda: bool
    """Whether torch sees a CUDA device."""
    devices: list[str]
    """The devices a job may name, the CPU last."""
    models: str | None
    """Where hub ids are cached (the models folder), or None without huggingface_hub."""
    diffusers: str | None
    """Its diffusers version, or None."""


@dataclass
class Exported(Message):
    """The file an :class:`Export` wrote."""

    kind: ClassVar[str] = "exported"
    path: str
    """The file written."""


@dataclass
class Downloaded(Message):
    """What a :class:`Download` left in place: per model ``{"model", "status", "path"}``, status
    ``local``, ``cached`` or ``downloaded``."""

    kind: ClassVar[str] = "downloaded"
    models: list[dict[str, Any]]
    """One entry per model asked for, in order."""


@dataclass
class Exit(Message):
    """Not sent by the worker: the add-on's note that the worker process ended."""

    kind: ClassVar[str] = "exit"
    code: int
    """The process's exit status."""


# ----------------------------------------------------------------------- the Ray relay's messages
@dataclass
class RayBatch(Message):
    """The relay's one request: run these jobs on this cluster."""

    kind: ClassVar[str] = "ray_batch"
    cluster: dict[str, Any]
    """The ``ClusterSettings`` as their dict."""
    jobs: list[dict[str, Any]]
    """One job per prompt (``batch.cluster.job_of``)."""


@dataclass
class RayReady(Message):
    """The workers were asked for."""

    kind: ClassVar[str] = "ready"
    workers: int
    """How many workers."""
    num_gpus: float | None = _absent()
    """GPUs each worker holds, when prompts run on GPUs."""
    num_cpus: float | None = _absent()
    """CPUs each worker holds."""


@dataclass
class Started(Message):
    """A worker took a prompt."""

    kind: ClassVar[str] = "started"
    worker: str
    """``node address:pid`` of the worker."""
    key: Any = _absent()
    """The prompt's job key."""
    attempts: int | None = _absent()
    """Which attempt of the prompt this is (1 the first)."""


@dataclass
class RayProgress(Message):
    """A prompt's progress, at every tenth of each stage."""

    kind: ClassVar[str] = "progress"
    stage: str
    """What is counted (:class:`Stage`'s values)."""
    iteration: int
    """Iterations done so far."""
    total: int
    """Iterations in all."""
    loss: float
    """The stage's loss at this iteration."""
    key: Any = _absent()
    """The prompt's job key."""
    attempts: int | None = _absent()
    """Which attempt of the prompt this is."""


@dataclass
class Retry(Message):
    """A prompt's worker died; the prompt runs again."""

    kind: ClassVar[str] = "retry"
    key: Any
    """The prompt's job key."""
    attempts: int
    """The attempt that failed."""
    reason: str
    """Ray's error, on one line."""


@dataclass
class RayResult(Message):
    """A prompt's sketch and every file it wrote."""

    kind: ClassVar[str] = "result"
    document: dict[str, Any]
    """The sketch as ``SketchDocument.to_dict()``."""
    files: dict[str, Any]
    """File name to its bytes (base64 text on the relay's wire)."""
    objects: Any
    """What the worker's ``.blend`` holds, when it built one; else None."""
    models_loaded: int
    """How many models the worker loaded for this prompt (0: all were kept from the last)."""
    seconds: float
    """The prompt's time on its worker."""
    worker: str | None = _absent()
    """``node address:pid`` of the worker."""
    key: Any = _absent()
    """The prompt's job key."""
    attempts: int | None = _absent()
    """Which attempt of the prompt this is."""


@dataclass
class RayError(Message):
    """A prompt failed."""

    kind: ClassVar[str] = "error"
    message: str
    """One sentence for the user."""
    traceback: str = ""
    """The traceback for ``errors.log`` ("" when Ray itself failed)."""
    key: Any = _absent()
    """The prompt's job key."""
    attempts: int | None = _absent()
    """Which attempt of the prompt this is."""


@dataclass
class End(Message):
    """Every prompt of the batch is done."""

    kind: ClassVar[str] = "end"


@dataclass
class Fatal(Message):
    """The batch cannot run at all (no ray, no cluster)."""

    kind: ClassVar[str] = "fatal"
    message: str
    """One sentence for the user."""


PromptEvent = Started | RayProgress | Retry | RayResult | RayError
"""What the cluster says of one prompt (its ``key`` names it); with :class:`RayReady` first, every
event a Ray batch's driver reads (``batch.cluster.RayCluster.run``)."""
ClusterEvent = RayReady | PromptEvent


class Family:
    """The kinds one side of a conversation sends: ``role`` ("request" or "event") names them in
    a refusal; requests are read strictly (:func:`decode`)."""

    def __init__(self, role: str, *classes: type[Message]) -> None:
        self.role = role
        self.kinds = {cls.kind: cls for cls in classes}


REQUESTS = Family("request", Probe, Generate, Animate, Pipeline, Export, Download, Cancel)
EVENTS = Family("event", Ready, Progress, Result, Error, ProbeInfo, Exported, Downloaded, Exit)
RELAY_REQUESTS = Family("request", RayBatch)
RELAY_EVENTS = Family("event", RayReady, Started, RayProgress, Retry, RayResult, RayError, End, Fatal)


# ----------------------------------------------------------------------------- encode and decode
def encode(message: Message) -> str:
    """``message`` as one JSON line (with its newline). A NaN loss is written as ``NaN``, as
    Python's JSON reader reads it back."""
    return json.dumps(message.wire(), allow_nan=True) + "\n"


def decode(line: str | bytes, family: Family = EVENTS) -> Message:
    """The message one line holds, of one of ``family``'s kinds (the worker's events unless told). A
    request is held to the project's JSON reader (``core.files.parse_json``: finite numbers, a
    bounded size and depth); an event may carry a NaN loss. Anything else is refused with
    :class:`Doodle4DError` in one sentence: not a JSON object, an unknown kind, a field missing or
    of the wrong type."""
    if family.role == "request":
        data = parse_json(line or "null", "The request to the worker")
    else:
        try:
            data = json.loads(line)
        except (ValueError, RecursionError) as exc:
            raise Doodle4DError(
                f"A line from the worker is not a protocol message ({type(exc).__name__})."
            ) from exc
    return from_wire(data, family)


def from_wire(data: Any, family: Family = EVENTS) -> Message:
    """The message of a parsed JSON object, checked as :func:`decode` checks it."""
    role = family.role
    if not isinstance(data, dict):
        raise Doodle4DError(f"The worker got no {role} object; update the extension.")
    kind = data.get("type")
    cls = family.kinds.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise Doodle4DError(
            f"4-Doodle's worker protocol does not know the {role} {shown(data.get('type'))}; "
            "update the extension."
        )
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise Doodle4DError(f"The {cls.kind!r} {role} has no {f.name!r}; update the extension.")
            continue
        values[f.name] = _checked(data[f.name], hints[f.name], cls.kind, role, f.name)
    if "stage" in values and values["stage"] in Stage._value2member_map_:
        values["stage"] = Stage(values["stage"])
    return cls(**values)


_NAMES = {
    str: "text",
    int: "an integer",
    float: "a number",
    bool: "true or false",
    list: "a list",
    dict: "an object",
}


def _checked(value: Any, hint: Any, kind: str, role: str, name: str) -> Any:
    """``value`` when it is of the type ``hint`` names (only the outer type of a list or dict)."""
    options = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
    if Any in options or (value is None and type(None) in options):
        return value
    wanted = [typing.get_origin(o) or o for o in options if o is not type(None)]
    for cls in wanted:
        if _is(value, cls):
            return value
    names = " or ".join(_NAMES[c] for c in wanted) + (" or null" if type(None) in options else "")
    raise Doodle4DError(f"The {kind!r} {role}'s {name!r} must be {names}, not {shown(value)}.")


def _is(value: Any, cls: type) -> bool:
    if isinstance(value, bool):
        return cls is bool
    if cls is float:
        return isinstance(value, (int, float)) and (not isinstance(value, int) or value.bit_length() <= 1024)
    return isinstance(value, cls)


def download_progress(model: str, k: int, n: int, **fields: Any) -> Progress:
    """A ``progress`` event of stage ``download`` (the same keys as every progress event, so any
    reader of the protocol can show it): ``iteration``/``total`` count models, ``bytes``/
    ``bytes_total`` and ``files``/``files_total`` are set where the hub client reports them."""
    return Progress(stage=Stage.DOWNLOAD, iteration=k, total=n, loss=0.0, model=model, **fields)
