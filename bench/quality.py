"""The quality harness: a prompt set run over setting variants, scored with the paper's metrics.

Every prompt of ``--prompts`` (default ``bench/quality_prompts.txt``: the paper's named subjects and
LiveSketch's captions, ``prompt | motion prompt`` per line) is run through Stage I and Stage II
(``core.optim.pipeline``) once per setting variant, and each run's outputs are written with
``core.document.exports.write_outputs`` into ``OUT/<variant>/<slug>/``, so each variant folder is a batch
folder: ``bench/evaluation.py`` scores it (CLIP T2I per view, CLIP I2I and X-CLIP per motion view,
the VLM rubric with ``--vlm``) and writes its per-view ``metrics.csv``/``metrics.md`` there. Then:

    OUT/quality.csv     one row per prompt × variant: the metrics (means over the views), timings
    OUT/quality.md      the per-variant means, then the same rows, for a person to read
    OUT/sheet.png       the contact sheet: one row per prompt, a group of columns per variant, one
                        cell per view (front, left, right, back as scored; with motion also
                        "front motion" and "side motion": every frame drawn over the others,
                        first light blue, last black)

and one JSON line on stdout: the per-variant means. A variant is data, dotted request paths (or
option names, e.g. ``strokes``) and their values applied over the requests the options build:

    {"name": "thin", "set": {"generate.stage1.raster.line_width": 0.004,
                             "animate.stage2.raster.line_width": 0.004}}

``--variants FILE`` reads a JSON list of them instead of the defaults (``DEFAULT_VARIANTS`` below:
the shipped defaults, the old thin strokes, no clip augmentation, a perspective Stage II, 32
strokes, the tiny SDS encoder); ``--only a,b`` picks some. Each model is loaded once and shared
by every run (a guidance per prompt is built on the loaded components; TAESD, a few MB, is loaded
by each guidance that asks for it); all Stage I runs come first, then the image model is released
and the video model loaded, so the run needs the larger model's memory, not the sum.
A variant whose Stage I request equals an earlier one's (it changes Stage II only) reuses that
static sketch, so the Stage II variants animate the very same sketch. Each static sketch is saved
as soon as its Stage I ends; ``--resume`` keeps what a folder already holds that was made with the
same requests: a finished run, or its Stage I alone (e.g. after a Stage II failure, or to try
other Stage II settings on the same sketches). Exit code 1 with a one-line error on a user error.

    python -m bench.quality --out out/quality                  # the real models, every prompt
    python -m bench.quality --limit 4 --only default,thin --iters 1000 --motion-iters 250
    python -m bench.quality --vlm Qwen/Qwen2-VL-7B-Instruct --variants my_variants.json
    python -m bench.quality --image-model /m/tiny-sd --video-model /m/tiny-t2v --clip /m/clip \\
        --xclip /m/xclip --size 64 --motion-size 64 --frames 4 --iters 3 --motion-iters 2 --limit 2
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench import evaluation
from doodle4d.core.config.fields import from_dict, to_dict
from doodle4d.core.config.requests import OPTION, AnimateRequest, GenerateRequest, build_requests, set_path
from doodle4d.core.config.settings import DEFAULT_IMAGE_MODEL, DEFAULT_VIDEO_MODEL
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.files import slug as folder_slug

HERE = Path(__file__).resolve().parent
DEFAULT_PROMPTS = HERE / "quality_prompts.txt"

# The setting variants compared, each against the shipped defaults.
DEFAULT_VARIANTS: list[dict[str, Any]] = [
    {
        "name": "default",
        "doc": "the shipped defaults",
        "set": {},
    },
    {
        "name": "thin",
        "doc": "the old strokes: 0.4 % of the height (σ = 2 px at 512²)",
        "set": {"generate.stage1.raster.line_width": 0.004, "animate.stage2.raster.line_width": 0.004},
    },
    {
        "name": "no-augment",
        "doc": "video SDS on the frames as rendered, without LiveSketch's clip augmentation",
        "set": {"animate.video.augment.enabled": False},
    },
    {
        "name": "perspective",
        "doc": "Stage II through a perspective camera instead of the paper's plane projections",
        "set": {"animate.stage2.camera.orthographic": False},
    },
    {
        "name": "strokes-32",
        "doc": "32 strokes instead of 16 (the supplement: 32 converge faster)",
        "set": {"generate.stage1.init.num_strokes": 32},
    },
    {
        "name": "tiny-encoder",
        "doc": "SDS through TAESD (madebyollin/taesd) instead of the VAE encoder, both stages: "
        "faster; whether the sketches hold up is what this variant is for",
        "set": {"generate.image.encoder": "tiny", "animate.video.encoder": "tiny"},
    },
]

# The per-run table: one row per prompt × variant; metrics are means over the views that have them.
COLUMNS: tuple[str, ...] = (
    "variant",
    "slug",
    "prompt",
    "motion_prompt",
    *evaluation.METRIC_COLUMNS,
    "stage1_s",
    "stage2_s",
    "stage1_from",
)

# The contact sheet's layout (pixels): a label column, a two-line header, a gap between variants.
LABEL_WIDTH = 200
HEADER_HEIGHT = 40
GROUP_GAP = 8
MOTION_CELLS: tuple[str, ...] = ("front motion", "side motion")  # core.geometry.cameras.MOTION_VIEWS' order
ONION_FIRST = (0.55, 0.75, 1.0)  # the first frame's colour in a motion cell; the last one is black


# ------------------------------------------------------------------------------------- prompts


@dataclass(frozen=True)
class Prompt:
    """One line of the prompt file: what Stage I draws, how Stage II moves it, its folder name."""

    prompt: str
    motion: str
    slug: str


def parse_prompts(text: str, source: str = "the prompt file") -> list[Prompt]:
    """``prompt`` or ``prompt | motion prompt`` per line; blank lines and ``#`` comments skipped.
    Without a motion prompt Stage II animates the prompt itself (as the batch does). Slugs are
    made unique with ``-2``, ``-3`` ..."""
    prompts: list[Prompt] = []
    seen: set[str] = set()
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = [part.strip() for part in line.split("|")]
        if len(parts) > 2 or not parts[0]:
            raise Doodle4DError(
                f"Line {number} of {source} is not 'prompt' or 'prompt | motion prompt': {line!r}."
            )
        prompt, motion = parts[0], (parts[1] if len(parts) == 2 else "")
        base = slug = folder_slug(prompt, f"prompt-{len(prompts) + 1:03d}")
        count = 1
        while slug in seen:
            count += 1
            slug = f"{base}-{count}"
        seen.add(slug)
        prompts.append(Prompt(prompt, motion or prompt, slug))
    if not prompts:
        raise Doodle4DError(f"{source} holds no prompts: write one per line, 'prompt | motion prompt'.")
    return prompts


def read_prompts(path: Path) -> list[Prompt]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise Doodle4DError(f"Cannot read the prompt file {path}: {err}.") from err
    return parse_prompts(text, str(path))


# ------------------------------------------------------------------------------------ variants

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_VARIANT_KEYS = {"name", "set", "doc"}


@dataclass(frozen=True)
class Variant:
    """A named set of overrides: dotted request paths (``animate.stage2.num_frames``) or option
    names (``strokes``, which set every path of the option) and their values."""

    name: str
    set: dict[str, Any] = field(default_factory=dict)
    doc: str = ""


def parse_variants(data: Any, source: str = "the variants") -> list[Variant]:
    """Variants from JSON data: a list of ``{"name": ..., "set": {...}, "doc": ...}`` (or an
    object with such a list under ``"variants"``). Names are folder names, unique."""
    if isinstance(data, dict) and "variants" in data:
        data = data["variants"]
    shape = '{"name": ..., "set": {"dotted.path": value}}'
    if not isinstance(data, list) or not data:
        raise Doodle4DError(f"{source} must be a JSON list of {shape}.")
    variants: list[Variant] = []
    for index, item in enumerate(data, 1):
        if not isinstance(item, dict) or not isinstance(item.get("name"), str):
            raise Doodle4DError(f"Variant {index} of {source} is not {shape}.")
        name, overrides = item["name"], item.get("set", {})
        extra = sorted(set(item) - _VARIANT_KEYS)
        if extra:
            raise Doodle4DError(
                f"Variant {name!r} has an unknown key {extra[0]!r}; a variant has name, set, doc."
            )
        if not _NAME.match(name):
            raise Doodle4DError(
                f"Variant name {name!r} must be a folder name: letters, digits, '.', '_' and '-'."
            )
        if not isinstance(overrides, dict):
            raise Doodle4DError(f'Variant {name!r}\'s "set" must be an object of dotted paths and values.')
        if any(v.name == name for v in variants):
            raise Doodle4DError(f"Two variants of {source} are named {name!r}.")
        variants.append(Variant(name, dict(overrides), str(item.get("doc", ""))))
    return variants


def read_variants(path: Path | None) -> list[Variant]:
    if path is None:
        return parse_variants(DEFAULT_VARIANTS, "DEFAULT_VARIANTS")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise Doodle4DError(f"Cannot read the variants file {path}: {err}.") from err
    return parse_variants(data, str(path))


def select_variants(variants: Sequence[Variant], only: str) -> list[Variant]:
    """The variants named in ``only`` (comma-separated, in that order); all of them when empty."""
    names = [name.strip() for name in only.split(",") if name.strip()]
    if not names:
        return list(variants)
    known = {v.name: v for v in variants}
    unknown = [name for name in names if name not in known]
    if unknown:
        raise Doodle4DError(f"There is no variant {unknown[0]!r}; the variants are {', '.join(known)}.")
    return [known[name] for name in dict.fromkeys(names)]


def _coerce(current: Any, value: Any, where: str) -> Any:
    """``value`` (from JSON) as the field at ``where`` holds it: a dict over a settings object
    changes only the keys it names, a list becomes a tuple, an int a float; a wrong kind is refused
    (a field that is None by default, i.e. "auto", takes any value)."""
    if current is None:
        return value
    if dataclasses.is_dataclass(current) and isinstance(value, dict):
        return from_dict(type(current), {**to_dict(current), **value})
    if isinstance(current, tuple) and isinstance(value, list):
        return tuple(value)
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, bool) != isinstance(current, bool) or not isinstance(value, type(current)):
        raise Doodle4DError(f"{where} takes a {type(current).__name__}, not {value!r}.")
    return value


def _field_parent(request: Any, root: str, path: str, variant: str) -> Any:
    """The settings object that holds the last name of ``path`` (``root.a.b.c``), after checking
    that every name is a field; a bad name is refused with the names it could have been."""
    target, walked = request, root
    names = path.split(".")[1:]
    for depth, name in enumerate(names):
        known = [f.name for f in dataclasses.fields(target)] if dataclasses.is_dataclass(target) else []
        if name not in known:
            has = (
                f"{walked} has {', '.join(known)}"
                if known
                else f"{walked} is a value, not a group of settings"
            )
            raise Doodle4DError(f"Variant {variant!r} sets {path!r}, which is not a setting: {has}.")
        if depth < len(names) - 1:
            target, walked = getattr(target, name), f"{walked}.{name}"
    return target


def apply_variant(generate: GenerateRequest, animate: AnimateRequest, variant: Variant) -> None:
    """Set each of the variant's paths on the requests (``core.config.requests.set_path``), then check
    the stages' settings as :func:`core.config.requests.build_requests` does."""
    requests = {"generate": generate, "animate": animate}
    for key, value in variant.set.items():
        paths = OPTION[key].paths if key in OPTION else (key,)
        for path in paths:
            root, _, rest = path.partition(".")
            if root not in requests or not rest:
                raise Doodle4DError(
                    f"Variant {variant.name!r} sets {key!r}, which is neither a dotted path starting "
                    f"with generate. or animate. nor an option ({', '.join(OPTION)})."
                )
            parent = _field_parent(requests[root], root, path, variant.name)
            current = getattr(parent, path.rsplit(".", 1)[-1])
            set_path(requests[root], rest, _coerce(current, value, f"Variant {variant.name!r}'s {path}"))
    try:
        generate.stage1.validate()
        animate.stage2.validate()
        generate.image.augment.validate()
        animate.video.augment.validate()
    except Doodle4DError as err:
        raise Doodle4DError(f"Variant {variant.name!r}: {err}") from err


# ----------------------------------------------------------------------------------------- runs


@dataclass
class Job:
    """One prompt under one variant: its requests, and what became of it."""

    variant: Variant
    prompt: Prompt
    generate: GenerateRequest
    animate: AnimateRequest | None
    folder: Path
    static: Any = None  # the Stage I core.document.sketch.SketchDocument once run (or resumed)
    document: Any = None  # the finished document (static, or animated with motion)
    stage1_s: float = math.nan
    stage2_s: float = math.nan
    stage1_from: str = ""  # the variant whose Stage I this run reused ("" its own; "resumed")

    @property
    def stage1_key(self) -> str:
        return json.dumps(to_dict(self.generate), sort_keys=True)

    @property
    def run_key(self) -> str:
        return json.dumps([to_dict(self.generate), self.animate and to_dict(self.animate)], sort_keys=True)


def option_values(args: argparse.Namespace) -> dict[str, Any]:
    """The options every run shares (``core.config.requests.OPTIONS`` names), from the command line."""
    values: dict[str, Any] = {
        "image_model": args.image_model,
        "video_model": args.video_model,
        "iterations": args.iters,
        "motion_iterations": args.motion_iters,
        "frames": args.frames,
        "seed": args.seed,
        "device": args.device,
        "precision": args.precision,
    }
    if args.size is not None:
        values["size"] = args.size
        values["sds_resolution"] = args.size  # the image model sees the views at their own size
    if args.sds_resolution is not None:
        values["sds_resolution"] = args.sds_resolution
    if args.motion_size is not None:
        values["motion_size"] = args.motion_size
    return {name: value for name, value in values.items() if value is not None}


def plan(
    prompts: Sequence[Prompt], variants: Sequence[Variant], values: dict[str, Any], out: Path, motion: bool
) -> list[Job]:
    """Every prompt × variant, its requests built and checked before anything runs."""
    jobs = []
    for variant in variants:
        for prompt in prompts:
            generate, animate = build_requests(
                values, prompt=prompt.prompt, motion_prompt=prompt.motion if motion else ""
            )
            apply_variant(generate, animate, variant)
            folder = out / variant.name / prompt.slug
            jobs.append(Job(variant, prompt, generate, animate if motion else None, folder))
    return jobs


def _same_request(recorded: Any, request: Any) -> bool:
    """Whether a document's record of a run (``core.optim.pipeline.pipeline.recorded_settings``: the request's
    fields, its ``device`` resolved) holds ``request``; the device may differ."""
    if not isinstance(recorded, dict):
        return False
    return all(recorded.get(k) == v for k, v in to_dict(request).items() if k != "device")


def resume(jobs: Sequence[Job]) -> tuple[int, int]:
    """Take what each job's folder already holds: a sketch made with both of its requests is the
    finished run; one made with its Stage I request only (an animation of other motion settings,
    or the static sketch a run saved before its Stage II) is its Stage I. Returns how many of
    each were taken."""
    from doodle4d.core.document.sketch import SketchDocument

    finished = statics = 0
    for job in jobs:
        path = job.folder / "sketch.json"
        if not path.is_file():
            continue
        try:
            document = SketchDocument.load(path)
        except Doodle4DError:
            continue
        if not _same_request(document.settings, job.generate):
            continue
        job.static, job.stage1_from = document, "resumed"
        if job.animate is None:
            done = document.frames is None
        else:
            done = document.frames is not None and _same_request(document.settings.get("motion"), job.animate)
        if done:
            job.document, finished = document, finished + 1
        else:
            statics += 1
    return finished, statics


class Priors:
    """The diffusion models, each loaded once and shared by every run that names it: a guidance
    is built per prompt on the loaded components (it encodes its own prompts), as
    ``core.guidance.registry`` builds it from a request. One model is held at a time."""

    def __init__(self) -> None:
        self.key: tuple | None = None
        self.components: Any = None

    def _load(self, key: tuple, load: Any) -> Any:
        if key != self.key:
            self.release()
            self.components, self.key = load(), key
        return self.components

    def image(self, request: GenerateRequest) -> Any:
        from doodle4d.core.guidance.registry import prior_knobs
        from doodle4d.core.guidance.sd import StableDiffusionGuidance
        from doodle4d.core.guidance.sd_loading import load_sd_components
        from doodle4d.core.models.devices import resolve_device, resolve_dtype

        device = resolve_device(request.device)
        settings = dataclasses.replace(request.image, **prior_knobs(request, device))
        dtype = resolve_dtype(settings.dtype, device)
        key = (
            "image",
            settings.model,
            settings.single_file_config,
            settings.allow_pickle,
            str(device),
            dtype,
        )
        config = settings.single_file_config or None
        components = self._load(
            key,
            lambda: load_sd_components(settings.model, device, dtype, settings.allow_pickle, config=config),
        )
        return StableDiffusionGuidance(settings, request.prompt, components=components)

    def video(self, request: AnimateRequest) -> Any:
        from doodle4d.core.guidance.registry import prior_knobs
        from doodle4d.core.guidance.video import VideoSDSGuidance, load_video_components
        from doodle4d.core.models.devices import resolve_device, resolve_dtype

        device = resolve_device(request.device)
        settings = dataclasses.replace(request.video, **prior_knobs(request, device))
        if request.low_memory:
            settings.batch_views = False
        dtype = resolve_dtype(settings.dtype, device)
        key = ("video", settings.model, settings.allow_pickle, str(device), dtype)
        components = self._load(
            key, lambda: load_video_components(settings.model, device, dtype, settings.allow_pickle)
        )
        return VideoSDSGuidance(settings, request.motion_prompt, components=components)

    def release(self) -> None:
        if self.key is None:
            return
        from doodle4d.core.models.devices import release_memory

        device = self.components.unet.device
        self.components = self.key = None
        release_memory(device)


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _progress(label: str):
    """A progress callback printing a line at every tenth of a stage."""

    def report(event: Any) -> None:
        step = max(1, event.total // 10)
        if event.iteration % step == 0 or event.iteration == event.total:
            _log(f"  {label} {event.stage} {event.iteration}/{event.total} loss {event.loss:.4g}")

    return report


def run_jobs(jobs: Sequence[Job], priors: Priors, verbose: bool = True) -> dict[str, int]:
    """Stage I of every job (one run per distinct Stage I request; each static sketch is saved
    into its folder at once, so ``--resume`` keeps it if Stage II fails), then Stage II of every
    job (one run per distinct pair of requests), each finished run's outputs into its folder."""
    from doodle4d.core.document.exports import write_outputs
    from doodle4d.core.guidance.video import check_video_model
    from doodle4d.core.optim.pipeline import animate, generate

    todo = [job for job in jobs if job.document is None]
    for model in dict.fromkeys(job.animate.video.model for job in todo if job.animate is not None):
        check_video_model(model)  # a wrong video model fails now, not after every Stage I
    statics: dict[str, Job] = {job.stage1_key: job for job in jobs if job.static is not None}
    stage1 = [job for job in todo if job.static is None]
    stage1.sort(key=lambda job: job.generate.image.model)  # one image model loaded at a time
    runs = 0
    for number, job in enumerate(stage1, 1):
        if job.stage1_key in statics:
            continue
        label = f"[{number}/{len(stage1)}] {job.variant.name}/{job.prompt.slug}"
        start = time.perf_counter()
        progress = _progress(label) if verbose else None
        job.static, _ = generate(job.generate, guidance=priors.image(job.generate), progress=progress)
        job.stage1_s, runs = time.perf_counter() - start, runs + 1
        statics[job.stage1_key] = job
        write_outputs(job.static, job.folder)
        _log(f"{label}: Stage I {job.stage1_s:.1f} s")
    for job in todo:
        if job.static is None:  # its Stage I time is counted once, on the run that made it
            source = statics[job.stage1_key]
            job.static, job.stage1_from = source.static, source.stage1_from or source.variant.name
        if job.animate is None:
            job.document = job.static
            write_outputs(job.document, job.folder)
    priors.release()
    animated: dict[str, Job] = {}
    stage2 = [job for job in todo if job.animate is not None]
    stage2.sort(key=lambda job: job.animate.video.model)  # one video model loaded at a time
    for number, job in enumerate(stage2, 1):
        first = animated.get(job.run_key)
        if first is not None:  # the same requests twice: run once
            job.document = first.document
        else:
            label = f"[{number}/{len(stage2)}] {job.variant.name}/{job.prompt.slug}"
            start = time.perf_counter()
            progress = _progress(label) if verbose else None
            guidance = priors.video(job.animate)
            job.document, _ = animate(job.static, job.animate, guidance=guidance, progress=progress)
            job.stage2_s = time.perf_counter() - start
            animated[job.run_key] = job
            _log(f"{label}: Stage II {job.stage2_s:.1f} s")
        write_outputs(job.document, job.folder)
    priors.release()
    return {"stage1_runs": runs, "stage2_runs": len(animated)}


# --------------------------------------------------------------------------------------- scores


def score(
    jobs: Sequence[Job], variants: Sequence[Variant], out: Path, args: argparse.Namespace, metrics: dict
) -> dict[str, list[dict[str, Any]]]:
    """``bench/evaluation.py`` on each variant folder (its own metrics.csv/.md written there),
    restricted to this run's prompts. ``metrics``: the loaded ``clip``, ``xclip`` and ``vlm``
    (``(model, processor)`` pairs or None). Returns the per-view rows of each variant."""
    rows: dict[str, list[dict[str, Any]]] = {}
    for variant in variants:
        slugs = {job.prompt.slug for job in jobs if job.variant.name == variant.name}
        found = evaluation.evaluate_folder(
            out / variant.name, **metrics, size=args.eval_size, text_template=args.text
        )
        rows[variant.name] = [row for row in found if row["slug"] in slugs]
        evaluation.write_tables(rows[variant.name], out / variant.name)
    return rows


def table_rows(jobs: Sequence[Job], rows: dict[str, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """One row per job: its metrics averaged over the views that have them (``evaluation.means``)."""
    table = []
    for job in jobs:
        views = [row for row in rows[job.variant.name] if row["slug"] == job.prompt.slug]
        table.append(
            {
                "variant": job.variant.name,
                "slug": job.prompt.slug,
                "prompt": job.prompt.prompt,
                "motion_prompt": job.animate.motion_prompt if job.animate is not None else "",
                **evaluation.means(views),
                "stage1_s": job.stage1_s,
                "stage2_s": job.stage2_s,
                "stage1_from": job.stage1_from,
            }
        )
    return table


def variant_means(
    table: Sequence[dict[str, Any]], variants: Sequence[Variant]
) -> dict[str, dict[str, float]]:
    return {v.name: evaluation.means(r for r in table if r["variant"] == v.name) for v in variants}


def _text(value: Any, blank: str, digits: int) -> str:
    if isinstance(value, float):
        return blank if not math.isfinite(value) else f"{value:.{digits}f}"
    return str(value)


def write_quality_tables(
    table: Sequence[dict[str, Any]], variants: Sequence[Variant], out: Path
) -> tuple[Path, Path]:
    """``quality.csv`` (every column; NaN as an empty cell) and ``quality.md`` (the per-variant
    means, then the rows; metric columns no row has are left out of the Markdown)."""
    csv_path, md_path = out / "quality.csv", out / "quality.md"
    with csv_path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(COLUMNS)
        for row in table:
            writer.writerow([_text(row[c], "", 6) for c in COLUMNS])
    metrics = [
        c
        for c in evaluation.METRIC_COLUMNS
        if any(isinstance(r[c], float) and math.isfinite(r[c]) for r in table)
    ]

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"

    means = variant_means(table, variants)
    lines = [
        "## Mean per variant",
        "",
        line(["variant", "what", "sets", *metrics]),
        "|" + "---|" * (3 + len(metrics)),
    ]
    for variant in variants:
        sets = ", ".join(f"{k} = {json.dumps(v)}" for k, v in variant.set.items()) or "(nothing)"
        cells = [variant.name, variant.doc, sets, *(_text(means[variant.name][c], "–", 4) for c in metrics)]
        lines.append(line(cells))
    columns = ["variant", "slug", *metrics, "stage1_s", "stage2_s", "stage1_from"]
    lines += ["", "## Every run", "", line(columns), "|" + "---|" * len(columns)]
    for row in table:
        cells = [_text(row[c], "–", 1 if c.endswith("_s") else 4) for c in columns]
        lines.append(line(cells))
    md_path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return csv_path, md_path


# --------------------------------------------------------------------------------- contact sheet


def sheet_views(motion: bool) -> list[str]:
    """The cells of one variant's group: the scored views, then the motion cells when animated."""
    return [*evaluation.EVAL_VIEWS, *(MOTION_CELLS if motion else ())]


def sheet_size(prompts: int, variants: int, views: int, cell: int) -> tuple[int, int]:
    """(width, height) of the contact sheet in pixels."""
    width = LABEL_WIDTH + variants * views * cell + (variants - 1) * GROUP_GAP
    return width, HEADER_HEIGHT + prompts * cell


def render_cells(document: Any, views: Sequence[str], cell: int) -> list[Any]:
    """The document's cells as (cell, cell, 3) uint8 arrays: each scored view rendered as
    ``bench/evaluation.py`` renders it (the document's Stage I camera and stroke width), and each
    motion cell all frames of that motion view, the first light blue and the last black."""
    import numpy as np
    import torch

    from doodle4d.core.document.exports import document_camera, document_raster
    from doodle4d.core.geometry.cameras import MOTION_VIEWS

    camera, raster = document_camera(document, cell), document_raster(document)
    static = [v for v in views if v not in MOTION_CELLS]
    pictures = {}
    if static:
        rendered = evaluation.render_views(document.control_points, static, camera, raster)
        pictures = dict(zip(static, rendered, strict=True))
    moving = [MOTION_VIEWS[MOTION_CELLS.index(v)] for v in views if v in MOTION_CELLS]
    if moving and document.frames is not None:
        videos = evaluation.render_views(document.frames, moving, camera, raster)  # (V, K, 3, H, W)
        k = videos.shape[1]
        ramp = torch.linspace(0, 1, k).view(k, 1, 1, 1)
        first = torch.tensor(ONION_FIRST).view(1, 3, 1, 1)
        colour = first * (1 - ramp)  # (K, 3, 1, 1): light blue → black
        for name, video in zip(moving, videos, strict=True):
            ink = 1 - video.mean(dim=1, keepdim=True)  # (K, 1, H, W)
            pictures[MOTION_CELLS[MOTION_VIEWS.index(name)]] = (1 - ink * (1 - colour)).amin(dim=0)
    blank = torch.ones(3, cell, cell)
    return [
        (pictures.get(view, blank).clamp(0, 1).permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        for view in views
    ]


def _font(size: int) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the bitmap font only
        return ImageFont.load_default()


def _wrap(draw: Any, text: str, font: Any, width: int, lines: int) -> list[str]:
    out: list[str] = []
    for word in text.split():
        if out and draw.textlength(f"{out[-1]} {word}", font=font) <= width:
            out[-1] = f"{out[-1]} {word}"
        else:
            out.append(word)
    if len(out) > lines:
        out = out[:lines]
        out[-1] = out[-1].rstrip(".,") + " …"
    return out


def write_contact_sheet(
    jobs: Sequence[Job], prompts: Sequence[Prompt], variants: Sequence[Variant], path: Path, cell: int
) -> tuple[Path, list[str]]:
    """One row per prompt, a group of columns per variant, one cell per view (:func:`sheet_views`),
    labelled with Pillow. Returns the path and the views of a group."""
    from PIL import Image, ImageDraw

    motion = any(job.document is not None and job.document.frames is not None for job in jobs)
    views = sheet_views(motion)
    width, height = sheet_size(len(prompts), len(variants), len(views), cell)
    sheet = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(sheet)
    title, small = _font(13), _font(10)
    by_key = {(job.variant.name, job.prompt.slug): job for job in jobs}
    group = len(views) * cell + GROUP_GAP
    for v, variant in enumerate(variants):
        x0 = LABEL_WIDTH + v * group
        draw.rectangle([x0, 0, x0 + len(views) * cell - 1, HEADER_HEIGHT // 2 - 2], fill=(228, 232, 240))
        draw.text((x0 + 4, 3), variant.name, fill="black", font=title)
        for i, view in enumerate(views):
            draw.text((x0 + i * cell + 4, HEADER_HEIGHT // 2 + 3), view, fill=(70, 70, 70), font=small)
    for p, prompt in enumerate(prompts):
        y0 = HEADER_HEIGHT + p * cell
        lines = _wrap(draw, prompt.prompt, title, LABEL_WIDTH - 12, 2)
        for i, text in enumerate(lines):
            draw.text((6, y0 + 4 + 16 * i), text, fill="black", font=title)
        top = y0 + 8 + 16 * len(lines)
        room = max(0, (cell - (top - y0) - 4) // 13)
        if prompt.motion != prompt.prompt and room:
            for i, text in enumerate(_wrap(draw, prompt.motion, small, LABEL_WIDTH - 12, room)):
                draw.text((6, top + 13 * i), text, fill=(90, 90, 90), font=small)
        for v, variant in enumerate(variants):
            job = by_key[(variant.name, prompt.slug)]
            x0 = LABEL_WIDTH + v * group
            for i, picture in enumerate(render_cells(job.document, views, cell)):
                sheet.paste(Image.fromarray(picture), (x0 + i * cell, y0))
                draw.rectangle(
                    [x0 + i * cell, y0, x0 + (i + 1) * cell - 1, y0 + cell - 1], outline=(215, 215, 215)
                )
    sheet.save(path, format="PNG")
    return path, views


# ------------------------------------------------------------------------------------------ main


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--prompts", type=Path, default=DEFAULT_PROMPTS, help="the prompt file")
    parser.add_argument("--limit", type=int, default=0, help="only the first N prompts (0: all)")
    parser.add_argument(
        "--variants", type=Path, default=None, help="a JSON list of variants (default: built in)"
    )
    parser.add_argument("--only", default="", help="comma-separated variant names to run, in that order")
    parser.add_argument(
        "--out", type=Path, default=Path("out/quality"), help="output folder (default out/quality)"
    )
    parser.add_argument("--iters", type=int, default=None, help="Stage I iterations (default: the setting's)")
    parser.add_argument("--motion-iters", type=int, default=None, help="Stage II iterations")
    parser.add_argument("--frames", type=int, default=None, help="animation frames")
    parser.add_argument("--size", type=int, default=None, help="Stage I render size (and image-model size)")
    parser.add_argument("--sds-resolution", type=int, default=None, help="image-model size, if not --size")
    parser.add_argument("--motion-size", type=int, default=None, help="Stage II video size")
    parser.add_argument("--seed", type=int, default=None, help="seed of every run (default 0)")
    parser.add_argument(
        "--image-model", default=None, help=f"Stable Diffusion (default {DEFAULT_IMAGE_MODEL})"
    )
    parser.add_argument(
        "--video-model", default=None, help=f"text-to-video model (default {DEFAULT_VIDEO_MODEL})"
    )
    parser.add_argument(
        "--device", default=None, help="device of the runs: auto, cpu, cuda, mps (default auto)"
    )
    parser.add_argument("--precision", default=None, help="auto, fp32, fp16, bf16 (default auto)")
    parser.add_argument("--no-motion", action="store_true", help="Stage I only")
    parser.add_argument(
        "--resume", action="store_true", help="keep runs already saved with the same requests"
    )
    parser.add_argument("--clip", default=evaluation.DEFAULT_CLIP, help="CLIP hub id or folder")
    parser.add_argument(
        "--xclip", default=evaluation.DEFAULT_XCLIP, help="X-CLIP hub id or folder ('' to skip X-CLIP)"
    )
    parser.add_argument("--vlm", default="", help=f"chat VLM for the rubric, e.g. {evaluation.DEFAULT_VLM}")
    parser.add_argument("--eval-size", type=int, default=224, help="metric render size (default 224)")
    parser.add_argument("--eval-device", default=None, help="device of the metric models (default: --device)")
    parser.add_argument("--text", default="{prompt}", help="CLIP text per view, with {prompt} and {view}")
    parser.add_argument("--sheet-cell", type=int, default=160, help="contact sheet cell size (default 160)")
    parser.add_argument("--quiet", action="store_true", help="no per-iteration progress on stderr")
    args = parser.parse_args(argv)
    if args.limit < 0 or args.sheet_cell < 16 or args.eval_size < 8:
        parser.error("--limit is 0 or more, --sheet-cell at least 16, --eval-size at least 8")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    start = time.perf_counter()
    try:
        import transformers

        transformers.logging.set_verbosity_error()
        from doodle4d.core.models.devices import resolve_device

        prompts = read_prompts(args.prompts)[: args.limit or None]
        variants = select_variants(read_variants(args.variants), args.only)
        jobs = plan(prompts, variants, option_values(args), args.out, motion=not args.no_motion)
        args.eval_device = args.eval_device or str(resolve_device(args.device or "auto"))
        # CLIP and X-CLIP are small: loaded first, so a wrong reference fails before hours of runs.
        metrics = {
            "clip": evaluation.load_clip(args.clip, args.eval_device),
            "xclip": evaluation.load_xclip(args.xclip, args.eval_device) if args.xclip else None,
        }
        resumed, resumed_static = resume(jobs) if args.resume else (0, 0)
        counts = run_jobs(jobs, Priors(), verbose=not args.quiet)
        metrics["vlm"] = evaluation.load_vlm(args.vlm, args.eval_device) if args.vlm else None
        rows = score(jobs, variants, args.out, args, metrics)
        table = table_rows(jobs, rows)
        csv_path, md_path = write_quality_tables(table, variants, args.out)
        sheet, views = write_contact_sheet(jobs, prompts, variants, args.out / "sheet.png", args.sheet_cell)
    except Doodle4DError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    summary = {
        "bench": "quality",
        "prompts": len(prompts),
        "variants": [v.name for v in variants],
        "runs": len(jobs),
        **counts,
        "resumed": resumed,
        "resumed_stage1": resumed_static,
        "motion": not args.no_motion,
        "mean": {name: evaluation.json_safe(m) for name, m in variant_means(table, variants).items()},
        "csv": str(csv_path),
        "md": str(md_path),
        "sheet": str(sheet),
        "sheet_views": views,
        "seconds": round(time.perf_counter() - start, 1),
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
