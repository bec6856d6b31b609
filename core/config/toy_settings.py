"""The toy priors' settings: the model name ``toy`` for the image and the video model, and what
choosing it sets.

Choosing ``toy`` also chooses the settings that suit the priors for every option the user has not
set (:data:`IMAGE_DEFAULTS`, :data:`VIDEO_DEFAULTS`: the size they were trained at, their frames,
fewer iterations); :func:`apply_defaults` says which it set, and the requests record them in
``toy_defaults``. The real models' defaults are untouched. The priors' files are
:mod:`core.models.toy`'s. Standard library only.
"""

from __future__ import annotations

import re
from collections.abc import Collection
from typing import Any

from ..errors import Doodle4DError

TOY = "toy"
KINDS = ("image", "video")

# Option name -> value, applied when the image model is toy and the option was not given.
IMAGE_DEFAULTS: dict[str, Any] = {
    "size": 128,  # rendered at 128 px, handed to the model at its own 64 (bilinear)
    "sds_resolution": 64,
    "strokes": 16,
    "iterations": 200,
    "guidance_scale": 7.5,
}
# Settings with no option, which follow the toy image prior: a larger step and strokes that start
# 0.15 long rather than the paper's dots (its 4000 steps grow them; the toy's 200 must move faster).
# 200 steps of 0.015 draw the prompted object as often as 400 of 0.01 (30 runs: views named right
# 92.0 % and 91.3 %, nearest mesh 83 % and 87 %; bench/results/prompt_following/, docs/models.md).
# The CPU's memory and speed knobs for a real model (docs/performance.md) cost a model this small
# time and save it nothing: the VAE's gradient checkpointing (off: a third less time per iteration,
# the same bits), its slicing and channels-last weights (off: a Stage I iteration 49-52 ms, a
# Stage II one 208 ms on one thread; on: 79-94 and 381-402 ms; docs/models.md).
IMAGE_PATHS: dict[str, Any] = {
    "generate.stage1.lr": 0.015,
    "generate.stage1.init.max_displacement": 0.05,
    "generate.image.gradient_checkpointing": False,
    "generate.image.enable_vae_slicing": False,
    "generate.image.channels_last": False,
}
# Option name -> value for the video model; the dotted paths after it have no option and follow it.
VIDEO_DEFAULTS: dict[str, Any] = {
    "frames": 8,
    "motion_size": 128,
    "motion_iterations": 60,
    "motion_guidance_scale": 10.0,
}
# The model's own 64 px, a step ten times the paper's, and the frames it was trained on: strokes
# coloured by depth, which tell a turn's direction. A negative prompt (a turn's opposite,
# :func:`opposite_motion`) works through Perp-Neg, weight 1. The first frame is left free
# (``anchor_first`` off: held at rest, every motion jumps to its pose at frame 1;
# bench/results/prompt_following/stage2_anchored_cpu.jsonl, docs/models.md).
# The motion: from rest, video SDS on this prior stops at 6-22° of a 90° turn, because a turn of
# 20-45° denoises worse under the caption than the still sketch while 90° denoises best
# (docs/models.md, "The motion search"). So Stage II starts from the whole-sketch motion the prior
# ranks best (``motion_search``; from rest when it ranks standing still best) and refines it, the
# global part at a step of 1e-4 on a searched motion (it keeps what the search found), the scale
# within 10 %, the local deformation at a quarter weight (the toy world's motions are rigid). The
# search ranks on 8 noise draws (2 in its first round), not 16: it picks the prompted kind as often
# at half the cost (bench/results/search_cost_cpu.jsonl), and 60 iterations refine what it found.
VIDEO_PATHS: dict[str, Any] = {
    "animate.video.resolution": 64,
    "animate.stage2.depth_colour": True,
    "animate.stage2.lr": 1e-3,
    "animate.stage2.motion_search": True,
    "animate.stage2.search_draws": 8,
    "animate.stage2.global_lr": 1e-4,
    "animate.stage2.max_scale_change": 0.1,
    "animate.stage2.local_weight": 0.25,
    "animate.video.gradient_checkpointing": False,
    "animate.video.enable_vae_slicing": False,
    "animate.video.channels_last": False,
    "animate.video.perp_neg": 1.0,
}


# The toy world's motions that mirror each other. Under the usual classifier-free guidance a turn's
# caption pulls the sketch by its direction and by what both turn captions of the object share, and
# for suzanne's sketch the shared part turns it clockwise under either prompt; the opposite turn as
# the negative prompt, through Perp-Neg (``perp_neg``), takes that shared part out (docs/models.md).
OPPOSITE_MOTIONS = {"turning left": "turning right", "turning right": "turning left"}
_MOTION_WORDS = re.compile(r"\b(" + "|".join(OPPOSITE_MOTIONS) + r")\b", re.IGNORECASE)
# A prompt that names a direction but not as one plain turn: both ways ("turning left and right",
# "left, then right", "turning left or right?"), back and forth, a turn negated, or the other way
# round. Its opposite would oppose some of what it asks for, so it gets no negative prompt.
_AMBIGUOUS = re.compile(
    r"\b(?:left\b.*\bright|right\b.*\bleft|back\s+and\s+forth|(?:and|then)\s+back|return|again|to\s+and\s+fro|(?:not|no|never|without|"
    r"nor|stop(?:s|ped|ping)?|instead\s+of|rather\s+than)\b[\w\s,'-]*\bturn|clockwise|anticlockwise|"
    r"counter-?clockwise|around|round|spin|rotat|sideways|both|either|altern|wiggl|wobbl|sway|shak)",
    re.IGNORECASE,
)


def opposite_motion(prompt: str) -> str:
    """``prompt`` with the one turn of :data:`OPPOSITE_MOTIONS` it names swapped for its opposite
    (``a teapot turning left`` → ``a teapot turning right``); empty when it names none, or when
    it names its turn in a way an opposite would contradict (:data:`_AMBIGUOUS`: both directions,
    a negated turn, a spin, a back-and-forth)."""
    text = prompt.strip()
    named = {match.lower() for match in _MOTION_WORDS.findall(text)}
    if len(named) != 1 or _AMBIGUOUS.search(text):
        return ""
    return _MOTION_WORDS.sub(lambda match: OPPOSITE_MOTIONS[match.group(1).lower()], text)


# The toy priors were trained at 64 px (toy.json); the largest size they are run at is four times
# that: at 2048 one iteration of the toy image prior held a CPU for minutes, for nothing the
# model can see (it knows 64 px drawings).
TRAINED_SIZE = 64
MAX_SIZE = 4 * TRAINED_SIZE


def check_resolution(ref: str, resolution: int | None, path: str, flag: str = "") -> None:
    """Refuse a model ``resolution`` (the setting at ``path``, the batch's ``flag``) beyond
    :data:`MAX_SIZE` when ``ref`` names a toy prior."""
    if is_toy(ref) and resolution is not None and resolution > MAX_SIZE:
        raise Doodle4DError(
            f"The setting {path}{f' ({flag})' if flag else ''} must be at most {MAX_SIZE} with the "
            f"toy priors, which were trained at {TRAINED_SIZE} px, not {resolution}."
        )


def is_toy(ref: str | None) -> bool:
    """Whether a model reference names the toy priors (``toy``, any case, spaces around)."""
    return isinstance(ref, str) and ref.strip().lower() == TOY


def apply_defaults(
    set_option,
    models: dict[str, str],
    given: Collection[str],
    motion_prompt: str = "",
    motion_negative_prompt: str = "",
) -> list[tuple[str, Any]]:
    """Set the toy defaults of each toy model in ``models`` (``{"image_model": ref, ...}``) whose
    option is not in ``given``, through ``set_option(name_or_path, value)``; returns what was set
    as (name, value), option names first, then the dotted paths. With the toy video prior and an
    empty ``motion_negative_prompt``, a ``motion_prompt`` that names a turn gets the opposite turn
    as its negative prompt (:func:`opposite_motion`), last."""
    applied: list[tuple[str, Any]] = []
    chosen = []
    if is_toy(models.get("image_model")):
        chosen.append((IMAGE_DEFAULTS, IMAGE_PATHS))
    if is_toy(models.get("video_model")):
        chosen.append((VIDEO_DEFAULTS, VIDEO_PATHS))
    for options, paths in chosen:
        for name, value in options.items():
            if name not in given:
                set_option(name, value)
                applied.append((name, value))
        for path, value in paths.items():
            set_option(path, value)
            applied.append((path, value))
    if is_toy(models.get("video_model")) and not motion_negative_prompt.strip():
        opposite = opposite_motion(motion_prompt)
        if opposite:
            set_option("motion_negative_prompt", opposite)
            applied.append(("motion_negative_prompt", opposite))
    return applied
