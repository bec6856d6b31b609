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
TURNS_DEG = (45.0, 90.0)  # a turn at a steady rate, over the clip
ROCKS_DEG = (15.0, 30.0)  # a rock out and back, sin(2πs)
HOPS = (0.25, 0.5)  # sketch radii, up and down, sin(πs)


@dataclass(frozen=True)
class Candidate:
    """A rigid motion of K frames: ``params`` (K, 7), rotation vector (radians), log scale and
    translation (metres), about the sketch's centre, as :func:`core.optim.stage2.rigid_displacement`
    reads them; ``name`` says what it is (``turn z +90``, ``rock y -15``, ``hop z +0.5``)."""

    name: str
    params: torch.Tensor


def candidate_motions(k: int, radius: float, loop: bool = False) -> list[Candidate]:
    """The still sketch, then per axis and direction the turns of :data:`TURNS_DEG` (angle ∝ s),
    the rocks of :data:`ROCKS_DEG` (angle ∝ sin 2πs) and the hops of :data:`HOPS` sketch radii
    ``radius`` (offset ∝ sin πs), over s = k / (K − 1), or k / K when the motion loops."""
    s = torch.arange(k, dtype=torch.float32) / (k if loop else max(k - 1, 1))
    profiles = {
        "turn": (TURNS_DEG, s, 0, math.radians(1.0)),
        "rock": (ROCKS_DEG, torch.sin(2 * math.pi * s), 0, math.radians(1.0)),
        "hop": (HOPS, torch.sin(math.pi * s), 4, radius),
    }
    candidates = [Candidate("still", torch.zeros(k, 7))]
    for kind, (amplitudes, profile, offset, unit) in profiles.items():
        for axis_index, axis in enumerate(AXES):
            for sign in (1.0, -1.0):
                for amplitude in amplitudes:
                    params = torch.zeros(k, 7)
                    params[:, offset + axis_index] = sign * amplitude * unit * profile
                    name = f"{kind} {axis} {'+' if sign > 0 else '-'}{amplitude:g}"
                    candidates.append(Candidate(name, params))
    return candidates


def search_motion(
    candidates: list[Candidate],
    render: Callable[[torch.Tensor], torch.Tensor],
    rank: Callable[[torch.Tensor], torch.Tensor],
) -> tuple[Candidate, dict]:
    """The candidate whose clips ``rank`` scores lowest, and a record of the search.

    ``render`` (K, 7) params → the clips (V, K, 3, H, W) Stage II would hand the prior;
    ``rank`` (C, V, K, 3, H, W) → (C,) scores. The record: the chosen name and every candidate's
    score (rounded), for the document."""
    with torch.no_grad():
        clips = torch.stack([render(candidate.params) for candidate in candidates])
        scores = rank(clips)
    best = int(torch.argmin(scores))
    record = {
        "chosen": candidates[best].name,
        "scores": {c.name: round(float(v), 7) for c, v in zip(candidates, scores, strict=True)},
    }
    return candidates[best], record
