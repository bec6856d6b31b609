"""The limits of a run, declared once, and the checks of a run's start against them. The largest
sizes a request may ask for are named in the message that refuses more: beyond them a run does not
fail, it runs away (memory, hours, files of gigabytes). A document's own bounds (what is read) are
:mod:`core.document.sketch`'s. Standard library only.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence

from ..errors import Doodle4DError

MAX_RUN_STROKES = 1024
MAX_ITERATIONS = 100_000
MAX_RUN_FRAMES = 240
MAX_IMAGE_SIZE = 4096
MAX_VIDEO_SIZE = 1024
MAX_THREADS = 1024  # torch's CPU threads for a job
MAX_SEED = 2**31 - 1  # what Blender's integer properties hold
MAX_PROMPT_CHARS = 1000
MAX_MODEL_REF_CHARS = 4096  # a hub id, a folder or a file: the longest path the system opens
MAX_COORDINATE = 1e6  # metres (or a mesh's units) from the origin: what a document holds
MIN_FPS, MAX_FPS = 0.01, 1000.0  # a motion's frames per second, as a document holds them
# The largest classifier-free guidance scale (either stage): DreamFusion's SDS runs at 100, the
# paper's Stage II at 30; far beyond, ε̂ overflows and a run ends in NaN strokes.
MAX_GUIDANCE_SCALE = 200.0
# Perp-Neg's weight: its paper's runs stay within 1 to 3; beyond 10 the push away from the
# negative prompt outweighs the prompt itself many times over.
MAX_PERP_NEG = 10.0
MAX_LEARNING_RATE = 1.0  # Adam's step, metres per iteration at most: the sketch is 0.35 across
MAX_WEIGHT = 1e4  # a loss term's weight (λ): four decades over the defaults' largest (100)


def locked_strokes(locked: Sequence[int], count: int) -> list[int]:
    """``locked`` checked against ``count`` given strokes: distinct stroke indices, sorted."""
    keep: list[int] = []
    for index in locked:
        if isinstance(index, bool) or not isinstance(index, numbers.Integral):
            raise Doodle4DError(f"A locked stroke is named by its index (0, 1, …), not {index!r}.")
        if not 0 <= index < count:
            raise Doodle4DError(
                f"Stroke {index} cannot be locked: the sketch has {count} strokes (0 to {count - 1})."
            )
        keep.append(int(index))
    if len(set(keep)) != len(keep):
        raise Doodle4DError("A stroke is named twice among the locked strokes.")
    return sorted(keep)


def check_start(count: int, locked: Sequence[int], add: int) -> list[int]:
    """The locked strokes of a run from ``count`` given strokes that adds ``add`` new ones when
    any is locked (*Complete*), checked as the batch and the panel check them before a run."""
    keep = locked_strokes(locked, count)
    added = add if keep else 0
    if count + added > MAX_RUN_STROKES:
        raise Doodle4DError(
            f"{count} given and {added} new strokes are more than the {MAX_RUN_STROKES} a run may optimise."
        )
    if len(keep) == count + added:
        raise Doodle4DError(
            "Every stroke is locked and none is added, so there is nothing to optimise: unlock some "
            "strokes or add new ones."
        )
    return keep
