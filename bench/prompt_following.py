"""Does the text decide the sketch and the motion? The whole method on the toy priors
(``--image-model toy --video-model toy``, :mod:`core.models.toy`), measured against the closed
world they were trained on.

- **Stage I**: every object × seeds from random strokes (``a teapot``). Each result's five views
  (rendered as the product renders them, reduced to the model's 64 px) go to the recogniser
  (:mod:`bench.toy_recognizer`, trained on other drawings); the share of views it names the prompted
  object, and whether the mesh nearest the sketch by chamfer (:func:`bench.toy_recognizer.nearest_mesh`)
  is the prompted one.
- **Stage II**: every motion × a few objects × seeds, from the mesh path's sketch of the object
  (seeds the priors never saw), animated with ``a teapot turning left`` etc. A rigid fit to the
  frames: the turn about z (counter-clockwise from above is positive), the sway about y, the lift
  along z in sketch radii.
- **Ablations**: the same Stage I runs with the plain prompt for every view (no "A front view of
  ..."), with 1, 2 and 4 views, guidance 7.5 against 100, 8 / 16 / 32 strokes, and t schedules.
- **Orientation**: the five meshes with the view prompts and with the plain prompt, judged by the
  view recogniser's front/back margin (does the sketch face the way its prompts said?).
- **Prior**: the video prior alone, no optimisation: each motion's clips scored under every
  motion's caption (:func:`motion_losses`).

Writes ``OUT/prompt_following.jsonl`` (one line per run), ``OUT/prompt_following.md`` (the tables),
``OUT/stage1_sheet.png`` (prompt × seed × view) and ``OUT/motion_sheet.png`` (motion × object,
the front view's frames overlaid, light to dark), and with ``--results`` appends the summary lines
to a results file. ``--breaks`` runs the tests' short checks (:func:`short_checks`) with the method
broken one way at a time (:data:`BREAKS`) and says which breaks they catch.

    .venv/bin/python -m bench.prompt_following --out /tmp/pf
    .venv/bin/python -m bench.prompt_following --out /tmp/pf --only stage1 --seeds 1 --objects teapot,cube
    .venv/bin/python -m bench.prompt_following --out /tmp/pf --breaks
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from bench import toy_data
from bench.motion_fit import fit_motion, motion_goals, motion_ok
from bench.toy_recognizer import Recognizer, nearest_mesh
from doodle4d.core.config import toy_settings
from doodle4d.core.config.requests import build_requests, set_path
from doodle4d.core.config.settings import CameraSettings, RasterSettings, Schedule
from doodle4d.core.document.sketch import SketchDocument
from doodle4d.core.geometry.cameras import canonical_cameras
from doodle4d.core.mesh.loading import load_mesh, normalized
from doodle4d.core.mesh.metrics import bezier_points
from doodle4d.core.models import toy
from doodle4d.core.optim.pipeline import animate, generate
from doodle4d.core.render.raster import render

# On the toy priors, one CPU thread unless --threads says otherwise: runs repeat bit for bit.
TOY = {"image_model": toy_settings.TOY, "video_model": toy_settings.TOY, "threads": 1}
MESH_FOLDER = Path(tempfile.gettempdir()) / f"doodle4d-toy-meshes-{os.getpid()}"  # the five shapes' STL files
MOTION_OBJECTS = ("teapot", "suzanne", "beetle", *toy_data.UNSEEN)  # two the priors never saw


# --------------------------------------------------------------------------- measuring a sketch


@torch.no_grad()
def views_of(points: np.ndarray) -> torch.Tensor:
    """The five views of a sketch (N, 4, 3) in Stage I's frame, as the toy prior sees them: (5, 64, 64)."""
    cameras = canonical_cameras(
        toy_data.IMAGE_VIEWS, CameraSettings(width=toy_data.RENDER, height=toy_data.RENDER)
    )
    return toy_data.reduce(
        render(torch.as_tensor(points, dtype=torch.float32), cameras, RasterSettings()).rgb()
    )


_SURFACES: dict[str, np.ndarray] = {}


def surfaces() -> dict[str, np.ndarray]:
    """Each object's surface, 3000 points in its unit frame (the axes ``--mesh`` reads it with)."""
    import trimesh

    if not _SURFACES:
        paths = toy_data.mesh_paths(MESH_FOLDER)
        for name in toy_data.OBJECTS:
            mesh = normalized(load_mesh(paths[name]))
            _SURFACES[name] = trimesh.sample.sample_surface(mesh, 3000, seed=0)[0]
    return _SURFACES


def judge_sketch(
    points: np.ndarray,
    prompted: str,
    recogniser: Recognizer,
    objects: list[str],
    chamfer: bool = True,
    view_model: Recognizer | None = None,
) -> dict:
    """The recogniser's name for each view, with ``view_model`` the view each image looks like,
    and (``chamfer``: it needs ``../shared/meshes``) the nearest mesh by chamfer."""
    views = views_of(points)
    names = [objects[i] for i in recogniser.predict(views).tolist()]
    judged = {"recognised": names, "view_accuracy": sum(name == prompted for name in names) / len(names)}
    if view_model is not None:  # which view each image looks like (toy_data.IMAGE_VIEWS' order)
        logits = view_model.logits(views)
        judged["views_named"] = [toy_data.IMAGE_VIEWS[i] for i in logits.argmax(1).tolist()]
        front, back = toy_data.IMAGE_VIEWS.index("front"), toy_data.IMAGE_VIEWS.index("back")
        # How much more the front image looks like a front than a back, plus the same of the back
        # image: positive when the sketch faces the way its view prompts said, negative turned round.
        margin = logits[front, front] - logits[front, back] + logits[back, back] - logits[back, front]
        judged["front_back_margin"] = round(float(margin), 3)
    if chamfer:
        nearest, distances = nearest_mesh(bezier_points(np.asarray(points), 32).reshape(-1, 3), surfaces())
        judged |= {
            "nearest": nearest,
            "nearest_ok": nearest == prompted,
            "chamfer": round(distances[prompted], 4),
        }
    return judged


# --------------------------------------------------------------------------- measuring a motion


# --------------------------------------------------------------------------- runs


@dataclass
class Variant:
    """A Stage I setting to compare: option values and dotted request paths."""

    name: str
    options: dict = field(default_factory=dict)
    paths: dict = field(default_factory=dict)


STAGE1_VARIANTS = {
    "default": Variant("default"),
    "plain_prompt": Variant("plain_prompt", paths={"generate.image.view_prompt": "{prompt}"}),
    "views_1": Variant(
        "views_1", paths={"generate.stage1.views": ("front",), "generate.stage1.top_view_probability": 0.0}
    ),
    "views_2": Variant(
        "views_2",
        paths={"generate.stage1.views": ("front", "right"), "generate.stage1.top_view_probability": 0.0},
    ),
    "views_4": Variant("views_4", paths={"generate.stage1.top_view_probability": 0.0}),
    "guidance_100": Variant("guidance_100", options={"guidance_scale": 100.0}),
    "strokes_8": Variant("strokes_8", options={"strokes": 8}),
    "strokes_32": Variant("strokes_32", options={"strokes": 32}),
    "t_constant_0.98": Variant("t_constant_0.98", paths={"generate.image.t_max": Schedule(0.98, 0.98)}),
    "t_anneal_0.98_0.2": Variant("t_anneal_0.98_0.2", paths={"generate.image.t_max": Schedule(0.98, 0.2)}),
}


def stage1_request(name: str, seed: int, variant: Variant, iterations: int | None = None):
    values = {**TOY, "seed": seed, **variant.options}
    if iterations is not None:
        values["iterations"] = iterations
    request, _ = build_requests(values, prompt=f"a {name}", given=set(values))
    for path, value in variant.paths.items():
        set_path(request, path.split(".", 1)[1], value)
    request.validate()
    return request


def run_stage1(
    name: str,
    seed: int,
    variant: Variant,
    recogniser: Recognizer,
    objects: list[str],
    iterations=None,
    chamfer: bool = True,
    view_model: Recognizer | None = None,
) -> tuple[dict, SketchDocument]:
    start = time.perf_counter()
    document, _ = generate(stage1_request(name, seed, variant, iterations))
    row = {"stage": "stage1", "variant": variant.name, "object": name, "seed": seed}
    row |= judge_sketch(document.control_points, name, recogniser, objects, chamfer, view_model)
    if "views_named" in row and name in toy_data.SHARED:  # a view recogniser knows these objects' views
        row["front_back_ok"] = row["front_back_margin"] > 0
    row["seconds"] = round(time.perf_counter() - start, 2)
    return row, document


def motion_prompt(name: str, motion: str) -> str:
    """What a user types for the motion: ``a teapot turning left`` for an object of the toy world,
    the motion alone (``turning left``) for a mesh of one's own, whose name the priors never read
    (the Mesh panel's offline workflow, ``--mesh FILE --motion "jumping"``)."""
    if name in toy_data.UNSEEN:
        return motion
    return toy_data.MOTION_PROMPT.format(name=name, motion=motion)


def motion_sketch(name: str, seed: int) -> SketchDocument:
    """The mesh path's sketch of the object, kept in the unit frame (a seed the priors never saw)."""
    paths = {**toy_data.mesh_paths(MESH_FOLDER), **toy_data.unseen_meshes(MESH_FOLDER)}
    points = toy_data.sketch_mesh(paths[name], 16, 100 + seed)
    return SketchDocument(control_points=points, prompt=f"a {name}", seed=seed)


def run_stage2(
    name: str, motion: str, seed: int, static: SketchDocument, iterations=None
) -> tuple[dict, SketchDocument]:
    values = {**TOY, "seed": seed}
    if iterations is not None:
        values["motion_iterations"] = iterations
    _, request = build_requests(values, motion_prompt=motion_prompt(name, motion), given=set(values))
    start = time.perf_counter()
    document, _ = animate(static, request)
    row = motion_row(name, motion, seed, document.frames, time.perf_counter() - start)
    search = document.settings.get("motion", {}).get("motion_search_result")
    if search:
        row["search_chose"] = search["chosen"]
    return row, document


def motion_row(name: str, motion: str, seed: int, frames: np.ndarray, seconds: float, tree: str = "") -> dict:
    """A Stage II run's line: its fit (:func:`fit_motion`), the prompted kind (``ok``), the goals
    (:func:`motion_goals`) and the time; ``tree`` names the commit it ran on (empty: this one)."""
    fit = fit_motion(frames)
    return {
        "stage": "stage2",
        "tree": tree or "this tree",
        "object": name,
        "motion": motion,
        "seed": seed,
        **fit,
        "ok": motion_ok(motion, fit),
        **motion_goals(motion, fit),
        "seconds": round(seconds, 2),
    }


Run = tuple[str, str, int, SketchDocument]  # object, motion, seed, static sketch


def baseline_rows(revision: str, runs: list[Run], scratch: Path) -> list[dict]:
    """The same Stage II runs (object, motion, seed, static sketch) on another commit: its tree
    as a worktree (:func:`bench.contention.baseline_tree`), :mod:`bench.motion_driver` run there
    with one thread, its frames read with this tree's :func:`motion_row`."""
    import subprocess
    import sys

    from bench.contention import baseline_tree, git

    tree, name = baseline_tree(revision, scratch)
    try:
        jobs = []
        for index, (obj, motion, seed, static) in enumerate(runs):
            points = scratch / f"static-{index}.npy"
            np.save(points, np.asarray(static.control_points, dtype=np.float32))
            prompt = motion_prompt(obj, motion)
            jobs.append(
                {"points": str(points), "motion_prompt": prompt, "seed": seed, "name": f"run-{index}"}
            )
        (scratch / "jobs.json").write_text(json.dumps(jobs), encoding="utf-8")
        env = {**os.environ, "PYTHONPATH": str(tree / "pkg"), "OMP_NUM_THREADS": "1"}
        driver = Path(__file__).resolve().parent / "motion_driver.py"
        subprocess.run(
            [sys.executable, str(driver), str(scratch / "jobs.json"), str(scratch / "frames")],
            cwd=tree, env=env, check=True,
        )  # fmt: skip
        rows = []
        for index, (obj, motion, seed, _) in enumerate(runs):
            frames = np.load(scratch / "frames" / f"run-{index}.npy")
            timing = json.loads((scratch / "frames" / f"run-{index}.json").read_text(encoding="utf-8"))
            rows.append(motion_row(obj, motion, seed, frames, timing["seconds"], name))
        return rows
    finally:
        git("worktree", "remove", "--force", str(tree))


@torch.no_grad()
def caption_losses(
    c, clip: torch.Tensor, states: torch.Tensor, draws: int, generator, t_range=(0.02, 0.98)
) -> torch.Tensor:
    """The video prior's ε-prediction loss on one clip (2, K, 3, S, S) (front and side, in [0, 1])
    under each caption's text states (M, L, D), at ``draws`` (t, ε) shared by all, t ~ U[t_range]
    as fractions of the 1000 training steps: (M,)."""
    rgb = clip.reshape(-1, *clip.shape[-3:]) * 2 - 1
    latents = c.vae.encode(rgb).latent_dist.mean * c.vae.config.scaling_factor
    videos = latents.reshape(2, -1, *latents.shape[1:]).permute(0, 2, 1, 3, 4)  # (2, 4, K, h, w)
    losses = torch.zeros(len(states))
    for _ in range(draws):
        low, high = round(t_range[0] * 1000), round(t_range[1] * 1000)
        t = torch.randint(low, high, (1,), generator=generator).expand(2)
        noise = torch.randn(videos.shape, generator=generator)
        noisy = c.scheduler.add_noise(videos, noise, t)
        for i in range(len(states)):
            text = states[i : i + 1].expand(2, -1, -1)
            predicted = c.unet(noisy, t, encoder_hidden_states=text).sample
            losses[i] += torch.mean((predicted - noise) ** 2) / draws
    return losses


def motion_losses(
    names: list[str], seeds: int, draws: int = 24, motions: list[str] | None = None
) -> list[dict]:
    """Does the video prior itself tell the motions apart? For each object × seed × motion of
    ``motions`` (default: all), the clips of the mesh path's sketch (a seed the priors never saw,
    :func:`motion_sketch`) under that motion, front and side, scored by :func:`caption_losses`
    under each of those motions' captions ("a teapot turning left", ...): whether the clip's own
    caption has the lowest loss. No optimisation: the prior's opinion alone."""
    from doodle4d.core.guidance.sd import encode_prompt
    from doodle4d.core.guidance.video import load_video_components

    cpu = torch.device("cpu")
    c = load_video_components(str(toy.folder("video")), cpu, torch.float32)
    motions = motions or [m.name for m in toy_data.MOTIONS]
    rows = []
    for name in names:
        captions = [toy_data.MOTION_PROMPT.format(name=name, motion=m) for m in motions]
        # as Stage II encodes its prompt: (M, L, D)
        states = torch.cat([encode_prompt(c.tokenizer, c.text_encoder, text, cpu) for text in captions])
        for seed in range(seeds):
            points = np.asarray(motion_sketch(name, seed).control_points, dtype=np.float32)
            clips = toy_data.motion_clips(points)
            generator = torch.Generator().manual_seed(seed)
            for motion in motions:
                losses = caption_losses(c, clips[motion], states, draws, generator)
                lowest = motions[int(losses.argmin())]
                rows.append(
                    {
                        "stage": "prior",
                        "object": name,
                        "seed": seed,
                        "motion": motion,
                        "losses": {m: round(float(v), 6) for m, v in zip(motions, losses, strict=True)},
                        "lowest": lowest,
                        "ok": lowest == motion,
                    }
                )
    return rows


def turn_landscape(
    name: str = "teapot", amplitudes=(0, 15, 30, 45, 60, 90, 120), draws: int = 32, t_range=(0.02, 0.3)
) -> list[dict]:
    """Why video SDS from rest stops short: the toy video prior's ε-prediction error on the clips
    of the mesh path's sketch of ``name`` (seed 0) turning left by each amplitude (degrees, at a
    steady rate over the clip), under *a NAME turning left*, the empty prompt and *a NAME turning
    right*, on ``draws`` (t, ε) shared by all, t ~ U[t_range]. No optimisation."""
    from doodle4d.core.geometry.cameras import motion_cameras
    from doodle4d.core.guidance.sd import encode_prompt
    from doodle4d.core.guidance.video import load_video_components
    from doodle4d.core.render.raster import render_depth_colour

    cpu = torch.device("cpu")
    c = load_video_components(str(toy.folder("video")), cpu, torch.float32)
    captions = {"left": f"a {name} turning left", "empty": "", "right": f"a {name} turning right"}
    states = torch.cat([encode_prompt(c.tokenizer, c.text_encoder, text, cpu) for text in captions.values()])
    static = torch.as_tensor(np.asarray(motion_sketch(name, 0).control_points, dtype=np.float32))
    k = toy_data.FRAMES
    cameras = motion_cameras(static, toy_data.stage2_settings(k))
    centre = static.reshape(-1, 3).mean(0)
    rows = []
    for amplitude in amplitudes:
        turns = [toy_data.rotation("z", amplitude * i / (k - 1)) for i in range(k)]
        frames = torch.stack([(static - centre) @ r.T + centre for r in turns])
        with torch.no_grad():
            images = render_depth_colour(frames, cameras, static, RasterSettings())
            clip = toy_data.reduce_rgb(images).reshape(2, k, 3, toy_data.SIZE, toy_data.SIZE)
        generator = torch.Generator().manual_seed(0)
        losses = caption_losses(c, clip, states, draws, generator, t_range)
        errors = dict(zip(captions, (float(v) for v in losses), strict=True))
        rows.append(
            {
                "stage": "landscape",
                "object": name,
                "turn_deg": amplitude,
                "t": list(t_range),
                **{f"error_{key}": round(value, 6) for key, value in errors.items()},
                "left_minus_empty": round(errors["left"] - errors["empty"], 6),
                "left_minus_right": round(errors["left"] - errors["right"], 6),
            }
        )
    return rows


def recogniser() -> Recognizer:
    return Recognizer.load(toy.FOLDER / "recognizer.safetensors")


def view_recogniser(path: Path | None = None) -> Recognizer:
    """Which of the five views an image shows, for the five meshes of ../shared (whose front and
    back differ: a cube's do not)."""
    return Recognizer.load(path or toy.FOLDER / "views.safetensors")


# --------------------------------------------------------------------------- the short checks


def short_checks(stage1_iterations: int = 200) -> dict:
    """What the tests check of the sketch, on the shipped priors: two objects through Stage I
    from random strokes, each of which the recogniser must name in at least 3 of its 5 views, and
    the teapot's front and back views, which the view recogniser must find more front-like and
    more back-like than the other way round (``front_back_margin`` > 0: its front is its back
    mirrored, and a method that swaps the two view prompts draws it turned round)."""
    model, views = recogniser(), view_recogniser()
    objects = [item["name"] for item in toy.world()["objects"]]
    results = {}
    for name in ("cube", "teapot"):
        row, _ = run_stage1(
            name, 0, STAGE1_VARIANTS["default"], model, objects, stage1_iterations, False, views
        )
        results[name] = row["view_accuracy"]
        results[f"{name}_views"] = row["views_named"]
        results[f"{name}_front_back_margin"] = row["front_back_margin"]
    results["teapot_front_back"] = results["teapot_front_back_margin"] > 0
    named = all(results[name] >= 0.6 for name in ("cube", "teapot"))
    results["passed"] = named and results["teapot_front_back"]
    return results


MAX_JUMP = 1.5  # sketch radii: the short motion check's highest jump
MIN_JUMP = 0.15  # and its lowest: a quarter of the clips' jump
MIN_TURN_SHARE = 0.5  # of the clips' 90°: the short check's turn reaches 45° at the last frame


TEAPOT_SKETCH = Path(__file__).resolve().parents[1] / "tests" / "data" / "teapot_sketch.json"


def short_motion_checks(iterations: int | None = None, name: str = "teapot") -> dict:
    """The motion's short check, on the shipped video prior with the toy defaults: the mesh
    path's sketch of ``name`` (seed 0: one the priors never saw; the teapot's is kept in
    ``tests/data/teapot_sketch.json``, so a fresh clone needs no ../shared/meshes; a turn needs an
    object that is not round about the vertical, which the shapes made here all are) through
    Stage II under "jumping" and under "turning left".

    - The jumping run must lift the sketch more than it turns or rocks it (:func:`motion_ok`), by
      more than twice what the turning run lifts it (the same sketch, two prompts, two motions)
      and by at least :data:`MIN_JUMP` and at most :data:`MAX_JUMP` sketch radii: the clips jump
      0.2 of a sketch 0.7 across, about half a radius, and neither a sketch lifted a quarter of
      that nor one thrown three times as high is a jump the prior was shown.
    - The turning run must turn the sketch left by at least :data:`MIN_TURN_SHARE` of the clips'
      90° at its last frame.
    - In both, every frame's scale stays within :data:`bench.motion_fit.SCALE_BOUNDS`."""
    static = (
        SketchDocument.from_json(TEAPOT_SKETCH.read_text()) if name == "teapot" else motion_sketch(name, 0)
    )
    results = {}
    keys = ("lift_range", "turn_deg", "turn_max_deg", "sway_max_deg", "scale_min", "scale_max", "ok")
    for motion in ("jumping", "turning left"):
        row, _ = run_stage2(name, motion, 0, static, iterations)
        results[motion] = {key: row[key] for key in keys} | {"scale_ok": row["scale_ok"]}
    jumping, turning = results["jumping"], results["turning left"]
    lift = jumping["lift_range"]
    jumps = jumping["ok"] and 2 * turning["lift_range"] < lift and MIN_JUMP <= lift <= MAX_JUMP
    turns = turning["turn_deg"] >= MIN_TURN_SHARE * 90
    results["passed"] = bool(jumps and turns and jumping["scale_ok"] and turning["scale_ok"])
    return results


def both_checks() -> dict:
    """The tests' two short checks (:func:`short_checks`, :func:`short_motion_checks`): passed
    when both pass."""
    sketch, motion = short_checks(), short_motion_checks()
    return {"sketch": sketch, "motion": motion, "passed": sketch["passed"] and motion["passed"]}


@contextlib.contextmanager
def _patched(owner, name: str, value) -> Iterator[None]:
    old = getattr(owner, name)
    setattr(owner, name, value)
    try:
        yield
    finally:
        setattr(owner, name, old)


def _break_guidance_sign():
    from doodle4d.core.guidance import sd

    original = sd.FrozenPrior.distill

    def distill(self, latents, t, noise, predict):
        grad, eps = original(self, latents, t, noise, predict)
        return -grad, eps

    return _patched(sd.FrozenPrior, "distill", distill)


def _break_latent_scale():
    from doodle4d.core.guidance import sd

    original = sd.FrozenPrior.encode_pixels

    def encode_pixels(self, x):
        return original(self, x) / self.vae.config.scaling_factor  # the VAE's raw latents

    return _patched(sd.FrozenPrior, "encode_pixels", encode_pixels)


def _break_view_prompt():
    from doodle4d.core.guidance import sd

    original = sd.StableDiffusionGuidance.view_embeddings
    swap = {"front": "back", "back": "front"}

    def view_embeddings(self, views):
        return original(self, [swap.get(view, view) for view in views])

    return _patched(sd.StableDiffusionGuidance, "view_embeddings", view_embeddings)


def _break_timestep_weight():
    from doodle4d.core.guidance import sd

    original = sd.FrozenPrior.distill

    def distill(self, latents, t, noise, predict):
        grad, eps = original(self, latents, t, noise, predict)
        alpha_bar = self.alphas_cumprod[t.to(self.device)].view(-1, *([1] * (latents.ndim - 1)))
        return grad / (1 - alpha_bar) * alpha_bar, eps  # w(t) = ᾱ_t instead of 1 − ᾱ_t

    return _patched(sd.FrozenPrior, "distill", distill)


def _break_global_part():
    """The global part frozen: every whole-sketch rotation, scale and translation (the motion
    search's base included) does nothing; only the local deformation moves the sketch."""
    from doodle4d.core.optim import stage2

    def nothing(static, params, settings):
        return static.new_zeros(params.shape[0], *static.shape) + 0 * params.sum()

    return _patched(stage2, "rigid_displacement", nothing)


BREAKS = {
    "global_part_frozen": _break_global_part,
    "guidance_sign": _break_guidance_sign,
    "latent_scale": _break_latent_scale,
    "view_prompt_swapped": _break_view_prompt,
    "timestep_weight": _break_timestep_weight,
}


# --------------------------------------------------------------------------- reports


def sheet(rows: list[list[torch.Tensor]], path: Path, scale: int = 1) -> None:
    """Images (each (H, W) in [0, 1]) in rows, one row per list, padded white."""
    from PIL import Image

    width = max(sum(im.shape[1] for im in row) for row in rows)
    height = sum(max(im.shape[0] for im in row) for row in rows)
    canvas = np.ones((height, width), dtype=np.float32)
    y = 0
    for row in rows:
        x = 0
        for im in row:
            canvas[y : y + im.shape[0], x : x + im.shape[1]] = im.numpy()
            x += im.shape[1]
        y += max(im.shape[0] for im in row)
    image = Image.fromarray((canvas * 255).astype(np.uint8))
    image.resize((width * scale, height * scale), Image.NEAREST).save(path)


@torch.no_grad()
def overlay(document: SketchDocument) -> torch.Tensor:
    """The front view of the frames framed on the motion (every frame in view), each darker than
    the one before: (64, 64)."""
    from doodle4d.core.document.exports import motion_framing
    from doodle4d.core.geometry.cameras import PLANE_AXES

    settings = toy_data.stage2_settings(len(document.frames))
    camera = motion_framing(document.frames, settings.camera, PLANE_AXES["front"])
    cameras = canonical_cameras(["front"], camera)
    frames = torch.as_tensor(np.asarray(document.frames, dtype=np.float32))
    ink = 1 - toy_data.reduce(render(frames, cameras, RasterSettings()).rgb())  # front
    weights = torch.linspace(0.25, 1.0, len(frames))[:, None, None]
    return 1 - (ink * weights).amax(0)


def _mean(rows: list[dict], key: str, digits: int) -> float:
    """The runs' mean of ``key`` (of |sway|, whose sign is the rock's first way), or for the scale
    the lowest and the highest of all their frames."""
    if key == "scale_min":
        return round(min(r[key] for r in rows), digits)
    if key == "scale_max":
        return round(max(r[key] for r in rows), digits)
    return round(float(np.mean([abs(r[key]) if key == "sway_max_deg" else r[key] for r in rows])), digits)


# What a summary line averages, per stage: (its key, digits), read from the rows' key of that name
# (or ROW_KEYS' where they differ).
MEANS = {
    "stage1": (
        ("view_accuracy", 3),
        ("nearest_accuracy", 3),
        ("seconds", 1),
    ),
    "prior": (("ok", 3),),
    "orientation": (
        ("front_back_ok", 3),
        ("front_back_margin", 2),
        ("view_accuracy", 3),
    ),
    "stage2": (
        ("ok", 3),
        ("reaches", 3),
        ("scale_ok", 3),
        ("rigid_ok", 3),
        ("turn_deg", 2),
        ("turn_max_deg", 2),
        ("lift_range", 4),
        ("sway_max_deg", 2),
        ("scale_min", 3),
        ("scale_max", 3),
        ("unexplained", 3),
        ("first_step", 2),
        ("seconds", 1),
    ),
}
ROW_KEYS = {"nearest_accuracy": "nearest_ok"}


def summarise(rows: list[dict]) -> list[dict]:
    """One line per Stage I variant and per Stage II motion: the runs' means."""
    out = []
    for stage, by in (
        ("stage1", "variant"),
        ("stage2", "motion"),
        ("prior", "motion"),
        ("orientation", "variant"),
    ):
        for tree, value in dict.fromkeys((r.get("tree", ""), r[by]) for r in rows if r["stage"] == stage):
            mine = [r for r in rows if r["stage"] == stage and r[by] == value and r.get("tree", "") == tree]
            line = {"summary": stage, **({"tree": tree} if tree else {}), by: value, "runs": len(mine)}
            out.append(
                line | {name: _mean(mine, ROW_KEYS.get(name, name), digits) for name, digits in MEANS[stage]}
            )
    return out


def table(title: str, header: list[str], rows: list[list]) -> list[str]:
    """A Markdown section: ``## title`` and a table of ``rows`` under ``header``."""
    lines = [f"## {title}", "", "| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    return lines + ["| " + " | ".join(map(str, row)) + " |" for row in rows]


def markdown(summary: list[dict], differs: list[dict], breaks: dict | None) -> str:
    stage1 = [
        [s["variant"], s["runs"], f"{s['view_accuracy']:.0%}", f"{s['nearest_accuracy']:.0%}", s["seconds"]]
        for s in summary
        if s["summary"] == "stage1"
    ]
    stage2 = [
        [
            s.get("tree", ""),
            s["motion"],
            s["runs"],
            f"{s['ok']:.0%}",
            f"{s['reaches']:.0%}",
            s["turn_deg"],
            s["sway_max_deg"],
            s["lift_range"],
            f"{s['scale_min']:.2f}–{s['scale_max']:.2f}",
            f"{s['scale_ok']:.0%}",
            s["unexplained"],
            s["first_step"],
            s["seconds"],
        ]
        for s in summary
        if s["summary"] == "stage2"
    ]
    lines = table(
        "Stage I on the toy image prior",
        ["variant", "runs", "views named right (recogniser)", "nearest mesh right (chamfer)", "s / run"],
        stage1,
    )
    lines += [""] + table(
        "Stage II on the toy video prior",
        [
            "tree",
            "motion",
            "runs",
            "the prompted kind",
            "reaches its goal",
            "mean turn at the last frame (°)",
            "mean peak sway (°)",
            "mean lift (radii)",
            "scale, every frame",
            "scale within 0.85–1.15",
            "unexplained share",
            "first step / mean step",
            "s / run",
        ],
        stage2,
    )
    facing = [
        [
            s["variant"],
            s["runs"],
            f"{s['front_back_ok']:.0%}",
            s["front_back_margin"],
            f"{s['view_accuracy']:.0%}",
        ]
        for s in summary
        if s["summary"] == "orientation"
    ]
    if facing:
        header = ["variant", "runs", "faces the prompted way", "front/back margin", "views of the object"]
        lines += [""] + table(
            "Which way the sketch faces (the five meshes, the view recogniser)", header, facing
        )
    prior = [[s["motion"], s["runs"], f"{s['ok']:.0%}"] for s in summary if s["summary"] == "prior"]
    if prior:
        header = ["clip's motion", "clips", "its own caption denoises best"]
        lines += [""] + table("The toy video prior alone (no optimisation)", header, prior)
    if differs:
        lines += [
            "",
            "Same sketch, two motion prompts: mean distance between their frames (sketch radii): "
            + ", ".join(f"{d['object']}/{d['seed']}: {d['left_vs_jumping']:.3f}" for d in differs),
        ]
    if breaks:
        fails = {True: "no", False: "yes"}
        rows = [
            [name, fails[r["sketch"]["passed"]], fails[r["motion"]["passed"]], fails[r["passed"]]]
            for name, r in breaks.items()
        ]
        header = ["break", "sketch check fails", "motion check fails", "the tests fail"]
        lines += [""] + table("The short checks with the method broken", header, rows)
    return "\n".join(lines) + "\n"


def parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m bench.prompt_following", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--objects", default=",".join(toy_data.OBJECTS))
    parser.add_argument("--motion-objects", default=",".join(MOTION_OBJECTS))
    parser.add_argument(
        "--only",
        default="stage1,stage2,ablations",
        help="which parts to run: stage1, stage2, ablations, orientation, prior, landscape (or none)",
    )
    parser.add_argument("--ablation-seeds", type=int, default=1)
    parser.add_argument("--ablation-objects", default="cube,teapot,torus", help="the ablations' objects")
    parser.add_argument(
        "--iterations", type=int, default=None, help="Stage I iterations (default: the toy's)"
    )
    parser.add_argument("--motion-iterations", type=int, default=None)
    parser.add_argument(
        "--motion-first-seed", type=int, default=1, help="Stage II's seeds start here (the tests use 0)"
    )
    parser.add_argument(
        "--baseline", default="", help="a git revision whose Stage II runs beside this tree's"
    )
    parser.add_argument(
        "--rows",
        type=Path,
        nargs="*",
        default=[],
        help="prompt_following.jsonl files whose rows join this run's tables (their goals read again)",
    )
    parser.add_argument("--breaks", action="store_true", help="run the short checks under each break")
    parser.add_argument("--results", type=Path, help="append the summary lines here (JSON lines)")
    parser.add_argument("--threads", type=int, default=1, help="CPU threads per run (0: the thread policy)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    TOY["threads"] = args.threads
    args.out.mkdir(parents=True, exist_ok=True)
    parts = set(args.only.split(","))
    model, objects = recogniser(), [item["name"] for item in toy.world()["objects"]]
    rows: list[dict] = []
    log = (args.out / "prompt_following.jsonl").open("w")

    def keep(row: dict) -> None:
        rows.append(row)
        log.write(json.dumps(row) + "\n")
        log.flush()
        print(json.dumps({k: v for k, v in row.items() if not k.endswith("_curve")}), flush=True)

    names = args.objects.split(",")
    stage1_rows = []
    if "stage1" in parts:
        for name in names:
            row_images = []
            for seed in range(args.seeds):
                row, document = run_stage1(
                    name, seed, STAGE1_VARIANTS["default"], model, objects, args.iterations
                )
                keep(row)
                row_images += list(views_of(document.control_points))
            stage1_rows.append(row_images)
        sheet(stage1_rows, args.out / "stage1_sheet.png", 2)
    if "ablations" in parts:
        for variant in STAGE1_VARIANTS.values():
            if variant.name == "default":
                continue
            for name in args.ablation_objects.split(","):
                for seed in range(args.ablation_seeds):
                    keep(run_stage1(name, seed, variant, model, objects, args.iterations)[0])
    if "orientation" in parts:  # does the sketch face the way the view prompts say?
        views = view_recogniser()
        for variant in (STAGE1_VARIANTS["default"], STAGE1_VARIANTS["plain_prompt"]):
            for name in toy_data.SHARED:
                for seed in range(args.ablation_seeds):
                    row, _ = run_stage1(name, seed, variant, model, objects, args.iterations, False, views)
                    keep(row | {"stage": "orientation"})
    differs = []
    runs: list[Run] = []
    if "stage2" in parts or args.baseline:
        seeds = range(args.motion_first_seed, args.motion_first_seed + args.seeds)
        for name in args.motion_objects.split(","):
            for seed in seeds:
                static = motion_sketch(name, seed)
                runs += [(name, motion.name, seed, static) for motion in toy_data.MOTIONS]
    if "stage2" in parts:
        motion_rows, documents = [], {}
        for name, motion, seed, static in runs:
            row, documents[motion] = run_stage2(name, motion, seed, static, args.motion_iterations)
            keep(row)
            if len(documents) < len(toy_data.MOTIONS):
                continue
            a, b = documents["turning left"].frames, documents["jumping"].frames
            radius = float(np.linalg.norm(a[0].reshape(-1, 3) - a[0].reshape(-1, 3).mean(0), axis=1).max())
            differs.append(
                {
                    "object": name,
                    "seed": seed,
                    "left_vs_jumping": float(np.linalg.norm(a - b, axis=-1).mean() / radius),
                }
            )
            motion_rows.append([overlay(documents[m.name]) for m in toy_data.MOTIONS])
            documents = {}
        sheet(motion_rows, args.out / "motion_sheet.png", 2)
    if args.baseline:
        scratch = Path(tempfile.mkdtemp(prefix="doodle4d-pf-baseline-"))
        for row in baseline_rows(args.baseline, runs, scratch):
            keep(row)
    for path in args.rows:  # runs made elsewhere (in parallel, or on another commit)
        for line in path.read_text(encoding="utf-8").splitlines():
            row = json.loads(line)
            if row.get("stage") == "stage2" and "scale_min" in row:
                row |= {"ok": motion_ok(row["motion"], row), **motion_goals(row["motion"], row)}
            keep(row)
    if "landscape" in parts:
        for row in turn_landscape():
            keep(row)
    if "prior" in parts:
        for row in motion_losses(args.motion_objects.split(","), args.seeds):
            keep(row)
    breaks = None
    if args.breaks:
        breaks = {"none": both_checks()}
        for name, make in BREAKS.items():
            with make():
                breaks[name] = both_checks()
            print(json.dumps({"break": name, **breaks[name]}), flush=True)
    summary = summarise(rows)
    for line in summary:
        print(json.dumps(line), flush=True)
    (args.out / "prompt_following.md").write_text(markdown(summary, differs, breaks))
    if args.results:
        with args.results.open("a") as handle:
            for line in summary:
                handle.write(json.dumps(line) + "\n")
            if breaks:
                handle.write(
                    json.dumps({"summary": "breaks", **{k: not v["passed"] for k, v in breaks.items()}})
                    + "\n"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
