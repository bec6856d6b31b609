"""A start for Stage II chosen by the video prior: the whole-sketch motion it finds most like the
prompt, among a fixed set of rigid motions (``Stage2Settings.motion_search``).

Video SDS from a sketch at rest grows a motion by small steps, and a prior can prefer a still clip
to a slightly moved one while it prefers the whole motion to both: on the toy video prior the
turning caption lowers the denoising error of a 90° turn more than of any smaller one, but a turn
of 20° to 45° denoises worse than the still sketch (bench/results/prompt_following/), so the steps
stop short. The search asks the prior first. Every candidate of :func:`candidate_motions` (turns
about each axis, rocking about each axis, hops along each axis, and standing still) is rendered
as Stage II renders its videos and ranked by how much the motion prompt helps the model denoise
it (:meth:`core.guidance.video.VideoSDSGuidance.rank`, a diffusion model as a zero-shot
classifier); the best becomes the global part's base motion, and Stage II's optimisation refines
it (the global part on top of the base, the local deformation) as it would refine a motion from
rest.

The candidates are generic: what they are does not depend on the prompt, and the prompt reaches
the choice only through the prior. They are the motions a whole sketch can make in one clip, at
two amplitudes each; the toy world's four motions (a 90° turn either way, a 25° sway, a hop of
about half a radius) lie among or between them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

AXES = ("x", "y", "z")
STILL = "still"
TURNS_DEG = (45.0, 90.0)  # a turn in place about the vertical at a steady rate, over the clip
TUMBLES_DEG = (90.0,)  # a turn about a horizontal axis (a flip), over the clip
ROCKS_DEG = (15.0, 30.0)  # a rock out and back about any axis, sin(2πs)
HOPS = (0.25, 0.5)  # sketch radii up and down again, sin(πs)
SHIFTS = (0.25,)  # sketch radii along a horizontal axis and back, sin(πs)


@dataclass(frozen=True)
class Candidate:
    """A rigid motion of K frames: ``params`` (K, 7), rotation vector (radians), log scale and
    translation (metres), about the sketch's centre, as :func:`core.optim.stage2.rigid_displacement`
    reads them; ``name`` says what it is (``turn z +90``, ``rock y -15``, ``hop z +0.5``)."""

    name: str
    params: torch.Tensor


def candidate_motions(k: int, radius: float, loop: bool = False) -> list[Candidate]:
    """The motions a standing sketch can make in one clip, over s = k / (K − 1) (k / K when the
    motion loops): standing still; turning in place about the vertical z either way by
    :data:`TURNS_DEG` (angle ∝ s); flipping about x or y either way by :data:`TUMBLES_DEG`;
    rocking about any axis either way by :data:`ROCKS_DEG` (angle ∝ sin 2πs); hopping up by
    :data:`HOPS` sketch radii ``radius`` (lift ∝ sin πs); shifting along x or y either way by
    :data:`SHIFTS` radii (∝ sin πs). Not sinking down: a standing sketch has the ground below."""
    s = torch.arange(k, dtype=torch.float32) / (k if loop else max(k - 1, 1))
    once, wave, arc = s, torch.sin(2 * math.pi * s), torch.sin(math.pi * s)
    degree = math.radians(1.0)
    # (kind, axes, signs, amplitudes, profile, first parameter of the axis block, unit)
    families = (
        ("turn", "z", (1.0, -1.0), TURNS_DEG, once, 0, degree),
        ("turn", "xy", (1.0, -1.0), TUMBLES_DEG, once, 0, degree),
        ("rock", "xyz", (1.0, -1.0), ROCKS_DEG, wave, 0, degree),
        ("hop", "z", (1.0,), HOPS, arc, 4, radius),
        ("shift", "xy", (1.0, -1.0), SHIFTS, arc, 4, radius),
    )
    candidates = [Candidate(STILL, torch.zeros(k, 7))]
    for kind, axes, signs, amplitudes, profile, first, unit in families:
        for axis in axes:
            for sign in signs:
                for amplitude in amplitudes:
                    params = torch.zeros(k, 7)
                    params[:, first + AXES.index(axis)] = sign * amplitude * unit * profile
                    name = f"{kind} {axis} {'+' if sign > 0 else '-'}{amplitude:g}"
                    candidates.append(Candidate(name, params))
    return candidates


def search_motion(
    candidates: list[Candidate],
    render: Callable[[torch.Tensor], torch.Tensor],
    rank: Callable[[torch.Tensor, int, str], torch.Tensor],
    draws: int,
    finalists: int = 8,
) -> tuple[Candidate, dict]:
    """The candidate the prior ranks best, found in two rounds, and a record of the search.

    ``render`` (K, 7) params → the clips (V, K, 3, H, W) Stage II would hand the prior;
    ``rank`` (C, V, K, 3, H, W) clips, a number of draws and what the prompt is scored against →
    (C,) scores, lower is better (:meth:`core.guidance.video.VideoSDSGuidance.rank`).

    Round one scores every candidate on a quarter of ``draws`` by how much the prompt helps
    against the empty prompt (which motions it asks for at all); round two scores the best
    ``finalists`` on ``draws`` fresh ones against the negative prompt, where there is one (which
    of them it asks for rather than what the negative prompt names: a turn's direction when the
    negative prompt is the opposite turn), and chooses among them. Standing still is always a
    finalist: a motion is chosen only when the prior ranks it above no motion at all (Stage II
    then starts from rest, as without the search). The clear losers cost a few draws only. The
    record: the chosen name, the finalists' round-two scores and every
    candidate's round-one score (rounded), for the document."""
    with torch.no_grad():
        clips = torch.stack([render(candidate.params) for candidate in candidates])
        first = rank(clips, max(1, draws // 4), "empty")
        order = torch.argsort(first)[: max(1, min(finalists, len(candidates)))]
        still = [i for i, c in enumerate(candidates) if c.name == STILL]
        if still and still[0] not in order.tolist():  # standing still is always among the finalists
            order = torch.cat([order, torch.tensor(still)])
        second = rank(clips[order], draws, "negative")
    best = int(order[int(torch.argmin(second))])
    scores = {c.name: round(float(v), 7) for c, v in zip(candidates, first, strict=True)}
    finals = {candidates[int(i)].name: round(float(v), 7) for i, v in zip(order, second, strict=True)}
    record = {"chosen": candidates[best].name, "finalists": finals, "first_round": scores}
    return candidates[best], record
